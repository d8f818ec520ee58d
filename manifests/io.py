"""Atomic, validated Parquet IO for manifests.

Every file is written to a temporary name in its target folder, flushed to disk, then moved over the
target with ``os.replace``: a reader sees the old file or the new one, never half of one. Every read
checks the manifest kind, the schema version stored in the file metadata and the column types, and
raises :class:`ManifestError` naming the file and the problem instead of returning a misread table.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq

from .schemas import SCHEMA_VERSION, schema_for

KIND_KEY = b"syncpose.manifest"
VERSION_KEY = b"syncpose.schema_version"


class ManifestError(Exception):
    """A manifest file that is missing, unreadable, of the wrong kind, too new or malformed."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a folder be opened for fsync
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _new_file_mode() -> int:
    """The mode open() would give a new file under the current umask (0644 under umask 022)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path``; on clean exit fsync it and move it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    if mode not in ("wb", "w"):
        raise ValueError("atomic_open writes only: mode must be 'wb' or 'w'")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, _new_file_mode())  # mkstemp makes 0600 files; outputs are meant to be shared
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as handle:
            yield handle  # type: ignore[misc]
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
        _fsync_dir(target.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically; returns the path."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def to_table(kind: str, data: pa.Table | Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]]) -> pa.Table:
    """Build a table of manifest ``kind`` from a table, a dict of columns or a list of row dicts.

    Columns are reordered and cast to the schema; a missing non-nullable column, an extra column or a
    null in a non-nullable column raises ValueError.
    """
    schema = schema_for(kind)
    if isinstance(data, pa.Table):
        columns = {name: data.column(name) for name in data.column_names}
    elif isinstance(data, Mapping):
        columns = dict(data)
    else:
        rows = list(data)
        columns = {f.name: [row.get(f.name) for row in rows] for f in schema}
        extra = {key for row in rows for key in row} - set(schema.names)
        if extra:
            raise ValueError(f"{kind} manifest: unknown columns {sorted(extra)}")
    extra = set(columns) - set(schema.names)
    if extra:
        raise ValueError(f"{kind} manifest: unknown columns {sorted(extra)}")
    num_rows = max((len(col) for col in columns.values()), default=0)
    arrays = []
    for field in schema:
        if field.name in columns:
            values = columns[field.name]
            arr = values if isinstance(values, (pa.Array, pa.ChunkedArray)) else pa.array(values, type=field.type)
            arr = arr.cast(field.type)
        elif field.nullable:
            arr = pa.nulls(num_rows, type=field.type)
        else:
            raise ValueError(f"{kind} manifest: missing required column {field.name!r}")
        if not field.nullable and arr.null_count:
            raise ValueError(f"{kind} manifest: column {field.name!r} has {arr.null_count} nulls")
        arrays.append(arr)
    return pa.Table.from_arrays(arrays, schema=schema)


def write_manifest(
    kind: str,
    data: pa.Table | Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    extra_metadata: Mapping[str, str] | None = None,
) -> Path:
    """Validate ``data`` against the ``kind`` schema and write it atomically to ``path``.

    ``extra_metadata`` (str -> str) is stored beside the kind and schema version, e.g. a fingerprint.
    """
    table = to_table(kind, data)
    metadata = {KIND_KEY: kind.encode(), VERSION_KEY: str(SCHEMA_VERSION).encode()}
    for key, value in (extra_metadata or {}).items():
        metadata[f"syncpose.{key}".encode()] = str(value).encode()
    table = table.replace_schema_metadata(metadata)
    with atomic_open(path, "wb") as handle:
        pq.write_table(table, handle)
    return Path(path)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``syncpose.*`` key/value metadata of a manifest file, without the prefix."""
    meta = _open_parquet(Path(path)).schema_arrow.metadata or {}
    return {
        k.decode()[len("syncpose.") :]: v.decode()
        for k, v in meta.items()
        if k.startswith(b"syncpose.")
    }


def _open_parquet(path: Path) -> pq.ParquetFile:
    if not path.exists():
        raise ManifestError(path, "file does not exist")
    if path.stat().st_size == 0:
        raise ManifestError(path, "file is empty")
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise ManifestError(path, f"not a readable Parquet file (truncated or corrupt?): {exc}") from exc


def read_manifest(path: str | os.PathLike[str], kind: str) -> pa.Table:
    """Read and validate a manifest of ``kind``.

    Raises:
        ManifestError: the file is missing, truncated or corrupt, holds another kind of manifest, was
            written by a newer schema version, or its columns do not match the schema.
    """
    path = Path(path)
    expected = schema_for(kind)
    parquet = _open_parquet(path)
    meta = parquet.schema_arrow.metadata or {}
    found_kind = meta.get(KIND_KEY)
    if found_kind is None:
        raise ManifestError(path, "no syncpose manifest metadata: not written by syncpose")
    if found_kind.decode() != kind:
        raise ManifestError(path, f"holds a {found_kind.decode()!r} manifest, expected {kind!r}")
    try:
        version = int(meta.get(VERSION_KEY, b"").decode())
    except ValueError:
        raise ManifestError(path, f"unreadable schema version {meta.get(VERSION_KEY)!r}") from None
    if version > SCHEMA_VERSION:
        raise ManifestError(
            path, f"schema version {version} is newer than this syncpose supports ({SCHEMA_VERSION}); upgrade syncpose"
        )
    if version < SCHEMA_VERSION:
        raise ManifestError(path, f"schema version {version} is older than {SCHEMA_VERSION}; re-run the stage that wrote it")
    try:
        table = parquet.read()
    except (pa.ArrowException, OSError) as exc:
        raise ManifestError(path, f"could not read the data (truncated or corrupt?): {exc}") from exc
    problems = []
    for field in expected:
        if field.name not in table.column_names:
            problems.append(f"missing column {field.name!r}")
        elif not table.schema.field(field.name).type.equals(field.type):
            problems.append(f"column {field.name!r} is {table.schema.field(field.name).type}, expected {field.type}")
        elif not field.nullable and table.column(field.name).null_count:
            problems.append(f"column {field.name!r} has nulls")
    extra = set(table.column_names) - set(expected.names)
    if extra:
        problems.append(f"unexpected columns {sorted(extra)}")
    if problems:
        raise ManifestError(path, "schema mismatch: " + "; ".join(problems))
    return table.select(expected.names).replace_schema_metadata(meta)
