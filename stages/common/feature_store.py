"""On-disk feature arrays of one sequence: written once by the features stage, read by match, sync, refine.

A store is a folder of flat little-endian binary arrays, rows of every frame one after another (the
features manifest gives each frame's ``offset`` and ``num_keypoints``):

    keypoints.f32    [K x 2] float32  undistorted pixel positions (ETH3D convention)
    points.f32       [K x 3] float32  camera-frame 3D points (metres), from the sensor depth
    descriptors.f16  [K x D] float16  L2-normalised descriptors
    global.f32       [N x G] float32  one L2-normalised retrieval descriptor per frame
    store.json       sizes, dtypes, backend; written last

Readers map the files (``np.memmap``), so memory stays bounded however long the sequence is. The folder
is written under a temporary name and moved into place, so a killed write leaves no half store.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np
import pyarrow as pa

from manifests.io import storage_error

from .errors import InputError

STORE_VERSION = 1
MARKER = "store.json"


@contextlib.contextmanager
def _naming(path: Path) -> Iterator[None]:
    """A disk-full / read-only / quota error of a raw write as a StorageError naming the store file."""
    try:
        yield
    except OSError as exc:
        error = storage_error(path, exc)
        if error is None or error is exc:
            raise
        raise error from exc


class FeatureStoreWriter:
    """Append frames' features in order, then :meth:`close` with the global descriptors."""

    def __init__(self, folder: Path, descriptor_dim: int, backend: str) -> None:
        self.folder = Path(folder)
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.folder.name}.", suffix=".tmp", dir=self.folder.parent))
        os.chmod(self.tmp, 0o755)
        self.dim = descriptor_dim
        self.backend = backend
        self.rows = 0
        self.frames = 0
        self._files: dict[str, BinaryIO] = {
            name: open(self.tmp / name, "wb") for name in ("keypoints.f32", "points.f32", "descriptors.f16")
        }

    def append(self, keypoints: np.ndarray, points: np.ndarray, descriptors: np.ndarray) -> int:
        """Add one frame ([K x 2], [K x 3], [K x D]); returns its offset (first row)."""
        k = len(keypoints)
        if points.shape != (k, 3) or descriptors.shape != (k, self.dim) or keypoints.shape != (k, 2):
            raise ValueError(f"feature arrays disagree: {keypoints.shape}, {points.shape}, {descriptors.shape}")
        offset = self.rows
        for name, array, dtype in (("keypoints.f32", keypoints, "<f4"), ("points.f32", points, "<f4"),
                                   ("descriptors.f16", descriptors, "<f2")):
            with _naming(self.folder / name):
                self._files[name].write(np.ascontiguousarray(array, dtype=dtype).tobytes())
        self.rows += k
        self.frames += 1
        return offset

    def descriptors_so_far(self) -> np.ndarray:
        """[rows x D] float16 view of what was appended (flushes; for building the retrieval codebook)."""
        handle = self._files["descriptors.f16"]
        with _naming(self.folder / "descriptors.f16"):
            handle.flush()
        if self.rows == 0:
            return np.zeros((0, self.dim), dtype=np.float16)
        return np.memmap(self.tmp / "descriptors.f16", dtype="<f2", mode="r", shape=(self.rows, self.dim))

    def close(self, global_descriptors: np.ndarray) -> Path:
        """Write the retrieval descriptors [N x G] and the marker, then move the store into place."""
        if len(global_descriptors) != self.frames:
            raise ValueError(f"{len(global_descriptors)} global descriptors for {self.frames} frames")
        for name, handle in self._files.items():
            with _naming(self.folder / name):
                handle.flush()
                os.fsync(handle.fileno())
                handle.close()
        glob = np.ascontiguousarray(global_descriptors, dtype="<f4")
        with _naming(self.folder / "global.f32"):
            (self.tmp / "global.f32").write_bytes(glob.tobytes())
        meta = {"version": STORE_VERSION, "backend": self.backend, "rows": self.rows, "frames": self.frames,
                "descriptor_dim": self.dim, "global_dim": int(glob.shape[1]) if glob.ndim == 2 else 0}
        with _naming(self.folder / MARKER):
            (self.tmp / MARKER).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        if self.folder.exists():  # replace an older store: move it aside first, then drop it
            old = Path(tempfile.mkdtemp(prefix=f".{self.folder.name}.", suffix=".old", dir=self.folder.parent))
            os.replace(self.folder, old / "store")
            os.replace(self.tmp, self.folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.folder)
        return self.folder

    def abort(self) -> None:
        for handle in self._files.values():
            try:
                handle.close()  # flushes what is buffered: may meet the same full disk, and is thrown away
            except OSError:
                pass
        shutil.rmtree(self.tmp, ignore_errors=True)


@dataclass
class FeatureStore:
    """Read access to a store; ``offsets``/``counts`` [N] come from the features manifest."""

    folder: Path
    offsets: np.ndarray
    counts: np.ndarray
    keypoints: np.ndarray  # [K x 2] memmap
    points: np.ndarray  # [K x 3] memmap
    descriptors: np.ndarray  # [K x D] memmap
    global_descriptors: np.ndarray  # [N x G]
    backend: str

    @classmethod
    def open(cls, folder: Path, offsets: np.ndarray, counts: np.ndarray) -> FeatureStore:
        """Open and check a store against the manifest's offsets and counts (InputError when broken)."""
        folder = Path(folder)
        marker = folder / MARKER
        try:
            meta = json.loads(marker.read_text(encoding="utf-8"))
            rows, dim, frames, gdim = int(meta["rows"]), int(meta["descriptor_dim"]), int(meta["frames"]), int(meta["global_dim"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(marker, f"unreadable feature store marker ({exc}); re-run the features stage") from exc
        if meta.get("version") != STORE_VERSION:
            raise InputError(marker, f"feature store version {meta.get('version')} is not {STORE_VERSION}; re-run features")
        offsets = np.asarray(offsets, dtype=np.int64)
        counts = np.asarray(counts, dtype=np.int64)
        if len(offsets) != frames or (len(counts) and int((offsets + counts).max()) > rows):
            raise InputError(folder, f"feature store holds {frames} frames / {rows} rows, the manifest expects "
                             f"{len(offsets)} frames / {int((offsets + counts).max()) if len(counts) else 0} rows")
        arrays = {}
        for name, dtype, width in (("keypoints.f32", "<f4", 2), ("points.f32", "<f4", 3), ("descriptors.f16", "<f2", dim)):
            path = folder / name
            expected = rows * width * np.dtype(dtype).itemsize
            size = path.stat().st_size if path.exists() else -1
            if size != expected:
                raise InputError(path, f"feature file is {size} bytes, expected {expected} (truncated or corrupt); "
                                 "re-run the features stage with --force")
            arrays[name] = (np.memmap(path, dtype=dtype, mode="r", shape=(rows, width)) if rows
                            else np.zeros((0, width), dtype=dtype))
        gpath = folder / "global.f32"
        if not gpath.exists() or gpath.stat().st_size != frames * gdim * 4:
            raise InputError(gpath, "retrieval descriptors missing or truncated; re-run the features stage with --force")
        glob = np.fromfile(gpath, dtype="<f4").reshape(frames, gdim)
        return cls(folder, offsets, counts, arrays["keypoints.f32"], arrays["points.f32"],
                   arrays["descriptors.f16"], glob, str(meta.get("backend")))

    @classmethod
    def from_manifest(cls, features: pa.Table) -> FeatureStore:
        """The store a sequence's features manifest refers to (frames in index order)."""
        table = features.sort_by("frame_index")
        stores = table.column("store").unique().to_pylist()
        if len(stores) != 1:
            raise InputError(stores[0] if stores else "features", f"a features manifest must name one store, found {len(stores)}")
        if table.column("frame_index").to_pylist() != list(range(table.num_rows)):
            raise InputError(stores[0], "features manifest frame indices are not 0..N-1")
        return cls.open(Path(stores[0]), table.column("offset").to_numpy(), table.column("num_keypoints").to_numpy())

    @property
    def num_frames(self) -> int:
        return len(self.offsets)

    def _rows(self, frame: int) -> slice:
        start = int(self.offsets[frame])
        return slice(start, start + int(self.counts[frame]))

    def frame_keypoints(self, frame: int) -> np.ndarray:
        """[K x 2] float32 undistorted pixels of one frame."""
        return np.asarray(self.keypoints[self._rows(frame)])

    def frame_points(self, frame: int) -> np.ndarray:
        """[K x 3] float32 camera-frame points of one frame."""
        return np.asarray(self.points[self._rows(frame)])

    def frame_descriptors(self, frame: int) -> np.ndarray:
        """[K x D] float16 descriptors of one frame."""
        return np.asarray(self.descriptors[self._rows(frame)])
