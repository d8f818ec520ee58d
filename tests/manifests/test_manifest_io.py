"""Manifests: schema validation on write, refusal of malformed / truncated / foreign / newer files."""

from __future__ import annotations

import multiprocessing
import os
import signal
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import manifests
from manifests import ManifestError, column_to_matrices, matrices_to_column, read_manifest, write_manifest
from manifests.io import KIND_KEY, VERSION_KEY


def _poses_rows(n: int = 3) -> list[dict]:
    rng = np.random.default_rng(0)
    mats = np.tile(np.eye(4), (n, 1, 1))
    mats[:, :3, 3] = rng.normal(size=(n, 3))
    return [
        {"sequence": "s", "frame_index": i, "timestamp": float(i), "world_from_cam": col,
         "method": "gt", "pass": 0, "confidence": None}
        for i, col in enumerate(matrices_to_column(mats))
    ]


def test_round_trip_keeps_values_types_and_metadata(tmp_path: Path) -> None:
    path = write_manifest("poses", _poses_rows(), tmp_path / "p.parquet", {"fingerprint": "abc"})
    table = read_manifest(path, "poses")
    assert table.schema.equals(manifests.schema_for("poses"))
    assert manifests.read_metadata(path)["fingerprint"] == "abc"
    mats, valid = column_to_matrices(table["world_from_cam"])
    assert valid.all() and mats.shape == (3, 4, 4)
    assert table["confidence"].null_count == 3


def test_write_rejects_missing_required_unknown_columns_and_nulls(tmp_path: Path) -> None:
    rows = _poses_rows()
    with pytest.raises(ValueError, match="unknown columns"):
        write_manifest("poses", [dict(rows[0], bogus=1)], tmp_path / "a.parquet")
    with pytest.raises(ValueError, match="missing required column 'method'"):
        write_manifest("poses", {k: [v] for k, v in rows[0].items() if k != "method"}, tmp_path / "b.parquet")
    with pytest.raises(ValueError, match="'sequence' has 1 nulls"):
        write_manifest("poses", [dict(rows[0], sequence=None)], tmp_path / "c.parquet")
    assert not any(tmp_path.iterdir()), "a rejected write must leave no file behind"


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "truncated or corrupt"),
        (lambda p: p.write_bytes(b""), "file is empty"),
        (lambda p: p.unlink(), "does not exist"),
        (lambda p: p.write_text("sequence,frame\n"), "not a readable Parquet file"),
    ],
)
def test_damaged_files_raise_errors_naming_the_file(tmp_path: Path, damage, message: str) -> None:
    path = write_manifest("poses", _poses_rows(), tmp_path / "p.parquet")
    damage(path)
    with pytest.raises(ManifestError, match=message) as info:
        read_manifest(path, "poses")
    assert str(path) in str(info.value)


def _write_raw(path: Path, table: pa.Table, kind: bytes | None, version: bytes | None) -> None:
    meta = {}
    if kind is not None:
        meta[KIND_KEY] = kind
    if version is not None:
        meta[VERSION_KEY] = version
    pq.write_table(table.replace_schema_metadata(meta), path)


def test_newer_version_wrong_kind_foreign_file_and_type_mismatch(tmp_path: Path) -> None:
    table = manifests.to_table("poses", _poses_rows())
    newer = tmp_path / "newer.parquet"
    _write_raw(newer, table, b"poses", str(manifests.SCHEMA_VERSION + 1).encode())
    with pytest.raises(ManifestError, match="newer than this syncpose supports"):
        read_manifest(newer, "poses")
    with pytest.raises(ManifestError, match="holds a 'poses' manifest, expected 'frames'"):
        write_manifest("poses", table, tmp_path / "p.parquet")
        read_manifest(tmp_path / "p.parquet", "frames")
    foreign = tmp_path / "foreign.parquet"
    _write_raw(foreign, table, None, None)
    with pytest.raises(ManifestError, match="not written by syncpose"):
        read_manifest(foreign, "poses")
    retyped = table.set_column(2, "timestamp", pa.array(["x"] * 3))
    bad_types = tmp_path / "types.parquet"
    _write_raw(bad_types, retyped, b"poses", str(manifests.SCHEMA_VERSION).encode())
    with pytest.raises(ManifestError, match="column 'timestamp' is string, expected double"):
        read_manifest(bad_types, "poses")


def _killed_mid_write(path: str) -> None:
    """Child process: starts overwriting ``path`` and is SIGKILLed halfway through the Parquet write."""
    import pyarrow.parquet as child_pq

    real_write = child_pq.write_table

    def write_then_die(table, where, **kwargs):  # noqa: ANN001, ANN202
        real_write(table.slice(0, 1), where, **kwargs)  # some bytes reach the temporary file
        where.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    child_pq.write_table = write_then_die
    write_manifest("poses", _poses_rows(5), path)


def test_sigkill_during_write_leaves_the_previous_file_intact(tmp_path: Path) -> None:
    path = tmp_path / "p.parquet"
    write_manifest("poses", _poses_rows(3), path)
    before = path.read_bytes()
    child = multiprocessing.get_context("fork").Process(target=_killed_mid_write, args=(str(path),))
    child.start()
    child.join(30)
    assert child.exitcode == -signal.SIGKILL
    assert path.read_bytes() == before
    assert read_manifest(path, "poses").num_rows == 3
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "p.parquet"]
    assert all(name.startswith(".p.parquet.") and name.endswith(".tmp") for name in leftovers)


def test_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        path = write_manifest("poses", _poses_rows(), tmp_path / "p.parquet")
        text = manifests.atomic_write_text(tmp_path / "t.txt", "x")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644
    assert text.stat().st_mode & 0o777 == 0o644
