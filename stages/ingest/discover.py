"""Finding the sequence folders of a dataset root."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from stages.common import InputError

from .types import DATASET_KINDS, SequenceRef

logger = logging.getLogger("syncpose.ingest")

SPLIT_LISTS = {"dataset_list_training.txt": "train", "dataset_list_test.txt": "test"}
IGNORED_FOLDERS = ("__MACOSX",)


def looks_like_sequence(folder: Path) -> bool:
    """True when ``folder`` has an ``rgb.txt`` file or an ``rgb/`` folder."""
    return (folder / "rgb.txt").is_file() or (folder / "rgb").is_dir()


def read_split_lists(root: Path) -> dict[str, str]:
    """Sequence name -> split from ``dataset_list_training.txt`` / ``dataset_list_test.txt`` in root."""
    splits: dict[str, str] = {}
    for filename, split in SPLIT_LISTS.items():
        path = root / filename
        if not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(path, f"cannot read split list: {exc}") from exc
        for line in text.splitlines():
            name = line.strip()
            if name and not name.startswith("#"):
                splits[name] = split
    return splits


def _split_of(folder: Path, listed: dict[str, str]) -> str:
    if folder.name in listed:
        return listed[folder.name]
    return "train" if (folder / "groundtruth.txt").is_file() else "unknown"


def discover_sequences(dataset: str, root: Path, names: list[str] | None = None) -> list[SequenceRef]:
    """The sequences under ``root``, sorted by name.

    If ``root`` itself looks like a sequence (has ``rgb.txt`` or ``rgb/``) it is the only one; otherwise
    every non-hidden subfolder is a candidate (a folder that turns out not to be a sequence still gets
    a ref, so ingesting it fails visibly). ``names`` keeps only those sequences.

    Raises:
        ValueError: unknown ``dataset`` kind.
        InputError: ``root`` is missing, not a folder or unreadable, holds no subfolders, or a
            requested name is not there (the message lists the available names).
    """
    if dataset not in DATASET_KINDS:
        raise ValueError(f"unknown dataset kind {dataset!r}; expected one of {DATASET_KINDS}")
    root = Path(root)
    if not root.exists():
        raise InputError(root, "dataset folder does not exist")
    if not root.is_dir():
        raise InputError(root, "dataset path is not a folder")
    try:
        os.listdir(root)  # an unreadable folder: say so here, not with a traceback from a later check
        sequence_here = looks_like_sequence(root)
    except OSError as exc:
        raise InputError(root, f"cannot read the dataset folder: {exc.strerror or exc}") from exc
    if sequence_here:
        listed = read_split_lists(root.parent) if root.parent != root else {}
        refs = [SequenceRef(root.name, root, _split_of(root, listed))]
    else:
        listed = read_split_lists(root)
        try:
            folders = sorted(
                p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name not in IGNORED_FOLDERS
            )
        except OSError as exc:
            raise InputError(root, f"cannot read the dataset folder: {exc.strerror or exc}") from exc
        if not folders:
            raise InputError(root, "no sequence folders found (expected one subfolder per sequence, or rgb.txt here)")
        refs = [SequenceRef(p.name, p, _split_of(p, listed)) for p in folders]
    if names is not None:
        available = {ref.name: ref for ref in refs}
        unknown = [n for n in names if n not in available]
        if unknown:
            shown = ", ".join(sorted(available)[:40]) + (", ..." if len(available) > 40 else "")
            raise InputError(root, f"unknown sequence(s) {', '.join(unknown)}; available: {shown}")
        wanted = set(names)
        refs = [ref for ref in refs if ref.name in wanted]
    logger.debug("discovered %d %s sequence(s) in %s", len(refs), dataset, root)
    return refs
