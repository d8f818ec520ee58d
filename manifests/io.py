"""Atomic, validated Parquet IO for manifests.

Every file is written to a temporary name in its target folder, flushed to disk, then moved over the
target with ``os.replace``: a reader sees the old file or the new one, never half of one. Every read
checks the manifest kind, the schema version stored in the file metadata and the column types, and
raises :class:`ManifestError` naming the file and the problem instead of returning a misread table.

A write that fails because of where the file is stored (the disk is full, the quota is exceeded, the
file system is read-only, the folder is not writable) raises :class:`StorageError` naming the file; the
temporary file is removed and the previous file is left as it was.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq

from .schemas import ADDED_COLUMNS, SCHEMA_VERSION, schema_for

KIND_KEY = b"syncpose.manifest"
VERSION_KEY = b"syncpose.schema_version"


class ManifestError(Exception):
    """A manifest file that is missing, unreadable, of the wrong kind, too new or malformed."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


#: errno of a failed write -> what it means, and what to do about it.
STORAGE_ERRNOS: dict[int, tuple[str, str]] = {
    errno.ENOSPC: ("the disk is full", "free some space, then run the command again"),
    errno.EDQUOT: ("the disk quota is exceeded", "free some space, then run the command again"),
    errno.EROFS: ("the file system is read-only", "make it writable or choose another folder"),
    errno.EACCES: ("permission denied", "make the folder writable or choose another folder"),
    errno.EPERM: ("operation not permitted", "make the folder writable or choose another folder"),
    errno.EIO: ("input/output error", "check the disk (or the network mount), then run the command again"),
}


class StorageError(ManifestError, OSError):
    """A file could not be written because of where it is stored: the disk is full, the quota is
    exceeded, the file system is read-only or the folder is not writable.

    Unlike a bad input it is nobody's sequence's fault and every later write would fail the same way, so
    the pipeline stops the command on it (exit 2) instead of recording failed units. It is a
    :class:`ManifestError` (reported as ``"<path>: <problem>"`` like every output problem) and an
    :class:`OSError` whose ``errno`` is the original one.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str, errno_: int | None = None) -> None:
        ManifestError.__init__(self, path, problem)
        self.errno = errno_
        self.filename = str(self.path)

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (self.path, self.problem, self.errno)


def storage_error(path: str | os.PathLike[str], exc: BaseException, doing: str = "write") -> StorageError | None:
    """``exc`` as a StorageError naming ``path`` when a storage fault caused it (see STORAGE_ERRNOS), else None.

    ``doing`` completes "cannot ...", e.g. "write" or "create the folder".
    """
    if isinstance(exc, StorageError):
        return exc
    if not isinstance(exc, OSError) or exc.errno not in STORAGE_ERRNOS:
        return None
    what, advice = STORAGE_ERRNOS[exc.errno]
    return StorageError(path, f"cannot {doing}: {what} ({exc.strerror or exc}); {advice}", exc.errno)


def make_folder(folder: str | os.PathLike[str], for_path: str | os.PathLike[str] | None = None) -> Path:
    """``mkdir -p folder`` with errors that say what is wrong; returns the folder.

    Raises:
        ManifestError: a file is in the way (``folder`` or one of its parents is not a folder).
        StorageError: the folder cannot be created (disk full, read-only, not writable).
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        blocker = next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), folder)
        what = f"cannot write {for_path} inside it" if for_path is not None else f"cannot create {folder}"
        raise ManifestError(blocker, f"is a file, not a folder: {what}") from exc
    except OSError as exc:
        error = storage_error(folder, exc, "create the folder")
        if error is None:
            raise
        raise error from exc
    return folder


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

    Raises:
        StorageError: the file cannot be written where it is stored (disk full, read-only, ...); also
            when the caller's own writes to the handle fail that way.
        ManifestError: a folder is in the way of ``path``, or a file in the way of its folder.
    """
    if mode not in ("wb", "w"):
        raise ValueError("atomic_open writes only: mode must be 'wb' or 'w'")
    target = Path(path)
    make_folder(target.parent, target)
    if target.is_dir():
        raise ManifestError(target, "is a folder: cannot replace it with a file (move the folder away)")
    tmp_name: str | None = None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        try:
            os.fchmod(fd, _new_file_mode())  # mkstemp makes 0600 files; outputs are meant to be shared
            handle = os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {}))
        except BaseException:
            os.close(fd)
            raise
        with handle:
            yield handle  # type: ignore[misc]
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
        _fsync_dir(target.parent)
    except BaseException as exc:
        if tmp_name is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)
        error = storage_error(target, exc)
        if error is None or error is exc:
            raise
        raise error from exc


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
    if path.is_dir():
        raise ManifestError(path, "is a folder, not a manifest file (was it replaced by hand?)")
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
        if field.name not in table.column_names and field.nullable and field.name in ADDED_COLUMNS.get(kind, ()):
            table = table.append_column(field, pa.nulls(table.num_rows, field.type))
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
