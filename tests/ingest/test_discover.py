"""Sequence discovery: single-sequence roots, subfolders, splits, name filters, bad roots."""

from __future__ import annotations

from pathlib import Path

import pytest

from stages.common import InputError
from stages.ingest import DATASET_KINDS, discover_sequences
from tests.ingest.fake_eth3d import write_eth3d_sequence


def test_dataset_kinds() -> None:
    assert DATASET_KINDS == ("eth3d", "folder", "demo", "tum")


def test_root_that_is_a_sequence_is_the_only_one(tmp_path: Path) -> None:
    folder = write_eth3d_sequence(tmp_path, "only_seq")
    refs = discover_sequences("folder", folder, None)
    assert [(r.name, r.path, r.split) for r in refs] == [("only_seq", folder, "train")]


def test_subfolders_sorted_hidden_and_macosx_ignored(tmp_path: Path) -> None:
    write_eth3d_sequence(tmp_path, "zeta")
    write_eth3d_sequence(tmp_path, "alpha", groundtruth=False)
    (tmp_path / "not_a_sequence").mkdir()
    (tmp_path / ".extract-tmp").mkdir()
    (tmp_path / "__MACOSX").mkdir()
    (tmp_path / "README.txt").write_text("plain files are ignored\n")
    refs = discover_sequences("eth3d", tmp_path, None)
    assert [(r.name, r.split) for r in refs] == [("alpha", "unknown"), ("not_a_sequence", "unknown"), ("zeta", "train")]


def test_splits_from_official_lists(tmp_path: Path) -> None:
    for name in ("a_train", "b_test", "c_unlisted"):
        write_eth3d_sequence(tmp_path, name, groundtruth=False)
    (tmp_path / "dataset_list_training.txt").write_text("a_train\nother\n")
    (tmp_path / "dataset_list_test.txt").write_text("b_test\n")
    refs = discover_sequences("eth3d", tmp_path, None)
    assert {r.name: r.split for r in refs} == {"a_train": "train", "b_test": "test", "c_unlisted": "unknown"}


def test_names_filter(tmp_path: Path) -> None:
    for name in ("s1", "s2", "s3"):
        write_eth3d_sequence(tmp_path, name)
    assert [r.name for r in discover_sequences("eth3d", tmp_path, ["s3", "s1"])] == ["s1", "s3"]


def test_unknown_name_lists_available(tmp_path: Path) -> None:
    for name in ("s1", "s2"):
        write_eth3d_sequence(tmp_path, name)
    with pytest.raises(InputError, match=r"unknown sequence\(s\) nope; available: s1, s2") as info:
        discover_sequences("eth3d", tmp_path, ["s1", "nope"])
    assert info.value.path == tmp_path


def test_missing_root(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="dataset folder does not exist") as info:
        discover_sequences("eth3d", tmp_path / "missing", None)
    assert str(tmp_path / "missing") in str(info.value)


def test_empty_root(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no sequence folders found"):
        discover_sequences("tum", tmp_path, None)


def test_unknown_dataset_kind(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown dataset kind"):
        discover_sequences("scannet", tmp_path, None)
