"""Every output file of a run directory in a comparable form, for "same result as an uninterrupted run"."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pyarrow.parquet as pq

#: What a run produces. Not compared: logs/, state/ (records hold finish times), config.json, .lock.
OUTPUT_FOLDERS = ("manifests", "artifacts", "exports", "reports")
#: Parquet metadata keys and columns that legitimately hold times (an estimator's measured runtime, a
#: finish time); not "timestamp", which is data.
TIME_FIELDS = re.compile(r"runtime|elapsed|duration|seconds|_at$")
#: Exported files whose whole content is a measured time (the ETH3D submission's runtime file).
TIME_FILES = re.compile(r"_runtime\.txt$")
RUN = "<run-dir>"


def _parquet(path: Path, run_dir: str) -> str:
    """Schema, non-time metadata and every row of a Parquet file, as text with the run directory masked."""
    table = pq.read_table(path)
    meta = {k.decode(): v.decode(errors="replace") for k, v in (table.schema.metadata or {}).items()}
    kept = {k: v for k, v in sorted(meta.items()) if not TIME_FIELDS.search(k.removeprefix("syncpose."))
            and not k.startswith(("ARROW:", "pandas"))}
    table = table.drop_columns([name for name in table.column_names if TIME_FIELDS.search(name)])
    text = f"{table.schema.remove_metadata()}\n{kept}\n{table.to_pylist()!r}"
    return text.replace(run_dir, RUN)


def _without_times(value: object) -> object:
    """A parsed JSON value with every key that holds a measured time dropped (at any depth)."""
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if not TIME_FIELDS.search(k)}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def snapshot(run_dir: Path, folders: tuple[str, ...] = OUTPUT_FOLDERS) -> dict[str, str | bytes]:
    """Relative path -> content of every file below ``folders`` of ``run_dir``.

    Parquet files are compared by schema, metadata and rows (time fields dropped), not bytes; JSON files by
    their parsed content with time keys dropped (the report's cached sections carry each unit's runtime); text files with
    the run directory's own path masked (so two run directories at the same depth compare equal);
    runtime files only by existence; anything else byte for byte.
    """
    run_dir = Path(run_dir)
    masks = sorted({str(run_dir), str(run_dir.resolve())}, key=len, reverse=True)
    out: dict[str, str | bytes] = {}
    for folder in folders:
        base = run_dir / folder
        for path in sorted(base.rglob("*")) if base.is_dir() else []:
            if not path.is_file():
                continue
            rel = path.relative_to(run_dir).as_posix()
            if path.suffix == ".parquet":
                text = _parquet(path, masks[0])
                for mask in masks[1:]:
                    text = text.replace(mask, RUN)
                out[rel] = text
            elif TIME_FILES.search(rel):
                out[rel] = "<a run time>"
            else:
                data = path.read_bytes()
                try:
                    text = data.decode("utf-8")
                except UnicodeDecodeError:
                    out[rel] = data
                    continue
                for mask in masks:
                    text = text.replace(mask, RUN)
                if path.suffix == ".json":
                    text = json.dumps(_without_times(json.loads(text)), sort_keys=True)
                out[rel] = text
    return out


def differences(got: dict[str, str | bytes], want: dict[str, str | bytes]) -> list[str]:
    """What differs between two snapshots, one line per file (empty when they are the same)."""
    lines = [f"missing: {k}" for k in sorted(set(want) - set(got))]
    lines += [f"unexpected: {k}" for k in sorted(set(got) - set(want))]
    for key in sorted(set(got) & set(want)):
        a, b = got[key], want[key]
        if a != b:
            at = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            lines.append(f"differs: {key} at offset {at}: got {a[max(0, at - 60): at + 60]!r}, "
                         f"want {b[max(0, at - 60): at + 60]!r}")
    return lines


def temporaries(run_dir: Path) -> list[Path]:
    """Leftovers of an interrupted atomic write (``.<name>.<random>.tmp`` / ``.old``) below ``run_dir``."""
    return sorted(p for pattern in (".*.tmp", ".*.old") for p in Path(run_dir).rglob(pattern))
