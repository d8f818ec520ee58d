"""Downloading ETH3D SLAM sequences: official lists, resumable archive downloads, safe extraction.

Layout on the server (``base_url``, default ``https://www.eth3d.net/data/slam``):
``dataset_list_training.txt`` / ``dataset_list_test.txt`` (one sequence name per line) and
``datasets/<seq>_mono.zip`` (rgb/, rgb.txt, calibration.txt, groundtruth.txt for training) plus
``datasets/<seq>_rgbd.zip`` (depth/, depth.txt, associated.txt), each holding a top folder ``<seq>/``.

On disk (``root``): the list files, ``<seq>/`` per finished sequence with a ``.download_complete.json``
marker (finished sequences are skipped on rerun), archives in progress under
``.downloads/<archive>.zip.part`` (resumed with HTTP Range requests) and temporary extraction folders
``.extract-*`` (hidden, so discovery ignores them). Both archives are extracted into the extraction
folder, the marker is written there, and the folder is renamed to ``<seq>/`` in one step, so a
``<seq>/`` folder made by the downloader is never half there. A folder that already holds a whole
sequence (copied by hand, no marker) is left alone.
"""

from __future__ import annotations

import contextlib
import http.client
import logging
import os
import re
import shutil
import socket
import tempfile
import time
import urllib.error
import urllib.request
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from manifests import atomic_write_json, atomic_write_text
from manifests.io import StorageError, storage_error
from stages.common import InputError

from .archives import ArchiveError, safe_extract, verify_zip
from .lists import read_associations

if TYPE_CHECKING:
    from rich.progress import Progress

logger = logging.getLogger("syncpose.ingest")

MARKER_NAME = ".download_complete.json"
ARCHIVE_KINDS = ("mono", "rgbd")
SPLITS = ("training", "test")
DOWNLOADS_DIR = ".downloads"
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_USER_AGENT = "syncpose-ingest/0.1 (+urllib)"


@dataclass
class DownloadConfig:
    """Settings of :func:`download_eth3d`.

    Attributes:
        base_url: server folder holding the list files and ``datasets/``.
        splits: which official lists to download when no names are given ("training", "test").
        timeout_s: socket timeout per request.
        retries: extra attempts per file after a failed or cut-short transfer (each resumes).
        retry_wait_s: pause before retry k is k * retry_wait_s.
        chunk_size: bytes per read.
        keep_archives: keep the zips in ``root/.downloads`` after extraction.
        progress: show a progress bar over bytes.
    """

    base_url: str = "https://www.eth3d.net/data/slam"
    splits: tuple[str, ...] = ("training",)
    timeout_s: float = 60.0
    retries: int = 3
    retry_wait_s: float = 2.0
    chunk_size: int = 1 << 20
    keep_archives: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        self.base_url = self.base_url.rstrip("/")
        self.splits = tuple(self.splits)
        bad = [s for s in self.splits if s not in SPLITS]
        if bad or not self.splits:
            raise ValueError(f"DownloadConfig.splits must be drawn from {SPLITS}, got {self.splits!r}")
        if self.retries < 0 or self.chunk_size <= 0 or self.timeout_s <= 0:
            raise ValueError("DownloadConfig: retries must be >= 0, chunk_size and timeout_s positive")


@dataclass(frozen=True)
class DownloadResult:
    """Outcome for one sequence: ``path`` is the sequence folder when ``ok``; ``error`` says why not."""

    name: str
    ok: bool
    path: Path | None
    error: str | None
    skipped: bool = False  # already complete on disk from an earlier run


class DownloadError(Exception):
    """The lists cannot be fetched (network down, wrong base URL) or a requested name is unknown."""


class _TransferError(Exception):
    """A failed file transfer; ``retryable`` is False for answers like HTTP 404."""

    def __init__(self, message: str, retryable: bool = True) -> None:
        super().__init__(message)
        self.retryable = retryable


def _unreachable(url: str, reason: object, root: Path) -> str:
    return (
        f"cannot reach {url}: {reason}; check the network or pass --base-url / download the data by hand into {root}"
    )


def _open(url: str, conf: DownloadConfig, start: int = 0) -> http.client.HTTPResponse:
    headers = {"User-Agent": _USER_AGENT}
    if start:
        headers["Range"] = f"bytes={start}-"
    return urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=conf.timeout_s)


def _fetch_text(url: str, conf: DownloadConfig, root: Path) -> str:
    """GET a small text file, retrying transient failures; raises DownloadError with a clear message."""
    last: Exception | None = None
    for attempt in range(conf.retries + 1):
        if attempt:
            time.sleep(conf.retry_wait_s * attempt)
        try:
            with _open(url, conf) as response:
                return response.read().decode("utf-8")
        except urllib.error.HTTPError as exc:
            if exc.code < 500:
                raise DownloadError(f"{url}: HTTP {exc.code} {exc.reason}; is --base-url right?") from exc
            last = exc
        except urllib.error.URLError as exc:
            last = exc
            if isinstance(exc.reason, (ConnectionRefusedError, socket.gaierror)):
                break  # nothing listens there or the host does not resolve: retrying will not help
        except (OSError, http.client.HTTPException, UnicodeDecodeError) as exc:
            last = exc
    reason = last.reason if isinstance(last, urllib.error.URLError) else last
    raise DownloadError(_unreachable(url, reason, root)) from last


@contextlib.contextmanager
def _progress_bar(enabled: bool) -> Iterator[Progress | None]:
    if not enabled:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TransferSpeedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
        yield progress


def _transfer_once(url: str, part: Path, conf: DownloadConfig, progress: Progress | None, root: Path, label: str) -> None:
    """One GET of ``url`` appending to ``part`` from its current size; raises _TransferError."""
    start = part.stat().st_size if part.exists() else 0
    try:
        response = _open(url, conf, start)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and start:
            return  # nothing left to send: the part file is (at least) complete; verification decides
        raise _TransferError(f"{url}: HTTP {exc.code} {exc.reason}", retryable=exc.code >= 500) from exc
    except urllib.error.URLError as exc:
        raise _TransferError(_unreachable(url, exc.reason, root)) from exc
    except (OSError, http.client.HTTPException) as exc:
        raise _TransferError(f"{url}: {exc}") from exc
    with response:
        status = response.status
        if start and status == 206:
            content_range = response.headers.get("Content-Range", "")
            if not content_range.startswith(f"bytes {start}-"):
                raise _TransferError(f"{url}: server answered range {content_range!r}, asked from byte {start}")
        elif start:
            logger.info("%s: server ignored the range request, downloading from the start", url)
            start = 0
        length = response.headers.get("Content-Length")
        expected = int(length) if length is not None and length.isdigit() else None
        task = None
        if progress is not None:
            total = start + expected if expected is not None else None
            task = progress.add_task(label, total=total, completed=start)
        received = 0
        try:
            with open(part, "ab" if start else "wb") as out:
                while True:
                    chunk = response.read(conf.chunk_size)
                    if not chunk:
                        break
                    out.write(chunk)
                    received += len(chunk)
                    if task is not None:
                        progress.update(task, advance=len(chunk))
        except (OSError, http.client.HTTPException) as exc:
            full = storage_error(part, exc)
            if full is not None:  # the disk, not the transfer: retrying cannot help; the part file is kept
                raise full from exc
            raise _TransferError(f"{url}: transfer cut short after {start + received} bytes ({exc})") from exc
        finally:
            if task is not None:
                progress.remove_task(task)
        if expected is not None and received < expected:
            raise _TransferError(f"{url}: transfer cut short after {start + received} of {start + expected} bytes")


def download_file(
    url: str,
    dest: Path,
    conf: DownloadConfig,
    progress: Progress | None = None,
    root: Path | None = None,
    label: str | None = None,
) -> Path:
    """Download ``url`` to ``dest`` through ``dest.part``, resuming after cut-short transfers.

    ``root`` (default: dest's folder) is the data folder named in the "cannot reach" message; ``label``
    (default: the file name) describes the transfer on the progress bar.

    The finished file must be a complete zip (:func:`verify_zip`); a part file that turns out corrupt
    is deleted and downloaded again from the start (this counts as one retry).

    Raises:
        _TransferError: the file could not be fetched completely within ``conf.retries`` retries.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    failures = 0
    while True:
        try:
            _transfer_once(url, part, conf, progress, root or dest.parent, label or dest.name)
            verify_zip(part)
            os.replace(part, dest)
            return dest
        except ArchiveError as exc:
            part.unlink(missing_ok=True)
            error: _TransferError = _TransferError(f"{url}: downloaded archive is {exc.problem}")
        except _TransferError as exc:
            if not exc.retryable:
                raise
            error = exc
        failures += 1
        if failures > conf.retries:
            raise error
        logger.warning("%s; retry %d of %d", error, failures, conf.retries)
        time.sleep(conf.retry_wait_s * failures)


def looks_complete(folder: Path) -> bool:
    """True when ``folder`` holds a whole ETH3D sequence (both archives' files), marker or not."""
    return all((folder / f).is_file() for f in ("rgb.txt", "calibration.txt", "associated.txt", "depth.txt")) and all(
        (folder / d).is_dir() for d in ("rgb", "depth")
    )


def _check_extracted(staging: Path, name: str, archive: Path) -> None:
    """Every image associated.txt lists must have come out of the archives; raises ArchiveError."""
    if not (staging / "rgb.txt").is_file() and not (staging / "associated.txt").is_file():
        raise ArchiveError(archive, f"archives hold no sequence (no rgb.txt/associated.txt under {name}/ or at the top)")
    if not (staging / "associated.txt").is_file():
        raise ArchiveError(archive, "archives hold no associated.txt (the RGB-D archive is incomplete)")
    try:
        entries = read_associations(staging / "associated.txt")
    except InputError as exc:
        raise ArchiveError(archive, f"associated.txt in the archive is refused: {exc.problem}") from exc
    missing = [p for e in entries for p in (e.rgb_path, e.depth_path) if not (staging / p).is_file()]
    if missing:
        raise ArchiveError(archive, f"archives lack {len(missing)} of the images associated.txt lists (e.g. {missing[0]})")


def _move_into_place(staging: Path, target: Path) -> None:
    """Move the extracted sequence (its marker already inside) from ``staging`` to ``target``.

    A new target is one atomic rename. An existing one (an incomplete copy made by hand) gets the
    entries one by one, same-named ones replaced, the marker last.
    """
    if not target.exists():
        os.replace(staging, target)
        return
    entries = sorted(staging.iterdir(), key=lambda p: (p.name == MARKER_NAME, p.name))
    for entry in entries:
        dest = target / entry.name
        if dest.is_dir() and not dest.is_symlink():
            shutil.rmtree(dest)
        elif dest.exists() or dest.is_symlink():
            dest.unlink()
        os.replace(entry, dest)


def _download_sequence(
    root: Path, name: str, conf: DownloadConfig, progress: Progress | None, position: str = ""
) -> DownloadResult:
    target = root / name
    if (target / MARKER_NAME).is_file():
        logger.info("Skipping %s: already downloaded", name)
        return DownloadResult(name, True, target, None, skipped=True)
    if looks_complete(target):
        logger.info("Skipping %s: a complete copy is already in %s (delete it to download again)", name, target)
        return DownloadResult(name, True, target, None, skipped=True)
    archives = []
    try:
        for kind in ARCHIVE_KINDS:
            url = f"{conf.base_url}/datasets/{name}_{kind}.zip"
            dest = root / DOWNLOADS_DIR / f"{name}_{kind}.zip"
            if dest.is_file():
                try:
                    verify_zip(dest)
                except ArchiveError:
                    dest.unlink()
            if not dest.is_file():
                download_file(url, dest, conf, progress, root, f"{position} {dest.name}".strip())
            archives.append((kind, url, dest))
        for stale in root.glob(f".extract-{name}-*"):  # left by a run killed while extracting
            shutil.rmtree(stale, ignore_errors=True)
        staging = Path(tempfile.mkdtemp(prefix=f".extract-{name}-", dir=root))
        os.chmod(staging, 0o755)  # mkdtemp makes it private; it becomes the sequence folder
        try:
            try:
                for _, _, dest in archives:
                    safe_extract(dest, staging, strip_top=name)
                _check_extracted(staging, name, archives[-1][2])
            except ArchiveError as exc:
                for _, _, dest in archives:  # a bad archive must not be reused by the next run
                    dest.unlink(missing_ok=True)
                raise ArchiveError(exc.path, f"{exc.problem} (archives deleted: the next run downloads them again)") from exc
            atomic_write_json(
                staging / MARKER_NAME,
                {
                    "name": name,
                    "base_url": conf.base_url,
                    "archives": {kind: {"url": url, "bytes": dest.stat().st_size} for kind, url, dest in archives},
                    "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                },
            )
            _move_into_place(staging, target)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    except (_TransferError, ArchiveError) as exc:
        logger.error("%s: %s", name, exc)
        return DownloadResult(name, False, None, str(exc))
    except StorageError:  # a full or read-only disk stops the download: every other sequence would fail too
        raise
    except (OSError, zipfile.BadZipFile) as exc:
        full = storage_error(root, exc) if isinstance(exc, OSError) else None
        if full is not None:  # e.g. extracting onto a full disk (the staging folder is already removed)
            raise full from exc
        logger.error("%s: %s", name, exc)  # anything else: this sequence fails, the others go on
        return DownloadResult(name, False, None, f"{root}: {exc}")
    if not conf.keep_archives:
        for _, _, dest in archives:
            dest.unlink(missing_ok=True)
    return DownloadResult(name, True, target, None)


def _parse_list(text: str, url: str) -> list[str]:
    names = []
    for line in text.splitlines():
        name = line.strip()
        if not name or name.startswith("#"):
            continue
        if not _SAFE_NAME.match(name):
            logger.warning("%s: ignoring list entry %r (not a plain sequence name)", url, name)
            continue
        names.append(name)
    return names


def _load_lists(root: Path, splits: tuple[str, ...], conf: DownloadConfig) -> dict[str, list[str]]:
    """Fetch the official lists of ``splits`` and save them into root (discovery reads splits there)."""
    lists = {}
    for split in splits:
        url = f"{conf.base_url}/dataset_list_{split}.txt"
        text = _fetch_text(url, conf, root)
        atomic_write_text(root / f"dataset_list_{split}.txt", text)
        lists[split] = _parse_list(text, url)
        logger.info("%s: %d sequences", url, len(lists[split]))
    return lists


def _present(folder: Path) -> bool:
    return (folder / MARKER_NAME).is_file() or looks_complete(folder)


def _local_lists(root: Path) -> dict[str, list[str]]:
    lists = {}
    for split in SPLITS:
        path = root / f"dataset_list_{split}.txt"
        if path.is_file():
            lists[split] = _parse_list(path.read_text(encoding="utf-8"), str(path))
    return lists


def _wanted(lists: dict[str, list[str]], names: list[str] | None, splits: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(names to download in order, requested names in none of the lists)."""
    if names is None:
        seen: dict[str, None] = {}
        for split in splits:
            seen.update(dict.fromkeys(lists.get(split, [])))
        return list(seen), []
    known = {n for names_ in lists.values() for n in names_}
    wanted = list(dict.fromkeys(names))
    return wanted, [n for n in wanted if n not in known]


def download_eth3d(root: Path, names: list[str] | None = None, conf: DownloadConfig | None = None) -> list[DownloadResult]:
    """Download ETH3D SLAM sequences into ``root`` (one folder per sequence, ETH3D layout).

    Args:
        root: dataset folder; created if missing.
        names: sequences to fetch (any split); None = every sequence of ``conf.splits``.

    Returns:
        One result per sequence, in order; one failed sequence never stops the others.

    Raises:
        DownloadError: a list cannot be fetched (the message names the URL and how to go on), or a
            requested name is in no official list.
        StorageError: the disk is full or not writable (downloads stop; partial archives are kept and
            resumed by the next call).
    """
    conf = conf or DownloadConfig()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    logger.info("downloading ETH3D SLAM from %s into %s (splits %s, names %s)", conf.base_url, root, conf.splits, names)
    try:
        lists = _load_lists(root, conf.splits, conf)
        wanted, unknown = _wanted(lists, names, conf.splits)
        other = tuple(s for s in SPLITS if s not in lists)
        if unknown and other:
            lists.update(_load_lists(root, other, conf))
            wanted, unknown = _wanted(lists, names, conf.splits)
    except DownloadError:
        # Offline (or wrong URL) but everything asked for is already here: nothing to download.
        wanted, unknown = _wanted(_local_lists(root), names, conf.splits)
        if names is None and not wanted:  # no saved lists: the sequence folders that are there
            wanted = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and _present(p))
        if not wanted or not all(_present(root / n) for n in wanted):
            raise
        unknown = []
        logger.warning("server unreachable, but all %d requested sequences are already on disk", len(wanted))
    if unknown:
        known = sorted({n for names_ in lists.values() for n in names_})
        shown = ", ".join(known[:20]) + (", ..." if len(known) > 20 else "")
        raise DownloadError(f"unknown ETH3D sequence(s) {', '.join(unknown)}; known: {shown}")
    results = []
    with _progress_bar(conf.progress) as progress:
        for index, name in enumerate(wanted, start=1):
            logger.info("[%d/%d] %s", index, len(wanted), name)
            results.append(_download_sequence(root, name, conf, progress, f"[{index}/{len(wanted)}]"))
    failed = [r.name for r in results if not r.ok]
    logger.info(
        "download: %d downloaded, %d skipped, %d failed%s",
        sum(r.ok and not r.skipped for r in results),
        sum(r.skipped for r in results),
        len(failed),
        f" ({', '.join(failed)})" if failed else "",
    )
    return results
