"""Zip verification and extraction that refuses members escaping the target folder."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import pytest

from stages.ingest.archives import ArchiveError, safe_extract, verify_zip


def _write_zip(path: Path, members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
        for name, link_target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            archive.writestr(info, link_target)
    return path


def test_extracts_and_strips_top_folder(tmp_path: Path) -> None:
    archive = _write_zip(tmp_path / "a.zip", {"seq/rgb.txt": b"r", "seq/rgb/1.png": b"p"})
    assert verify_zip(archive) == 2
    written = safe_extract(archive, tmp_path / "out", strip_top="seq")
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in written) == ["rgb.txt", "rgb/1.png"]
    assert (tmp_path / "out" / "rgb" / "1.png").read_bytes() == b"p"


def test_other_top_folder_is_kept(tmp_path: Path) -> None:
    archive = _write_zip(tmp_path / "a.zip", {"other/rgb.txt": b"r"})
    safe_extract(archive, tmp_path / "out", strip_top="seq")
    assert (tmp_path / "out" / "other" / "rgb.txt").is_file()


@pytest.mark.parametrize(
    ("members", "symlinks", "problem"),
    [
        ({"seq/ok.txt": b"1", "../evil.txt": b"x"}, None, "'..' escapes the target folder"),
        ({"seq/a/../../../evil.txt": b"x"}, None, "'..' escapes the target folder"),
        ({"/tmp/evil.txt": b"x"}, None, "absolute path escapes the target folder"),
        ({"C:/evil.txt": b"x"}, None, "absolute path escapes the target folder"),
        ({"seq/ok.txt": b"1"}, {"seq/link": "/etc/passwd"}, "symbolic links are not allowed"),
    ],
)
def test_zip_slip_is_refused_before_writing_anything(
    tmp_path: Path, members: dict[str, bytes], symlinks: dict[str, str] | None, problem: str
) -> None:
    archive = _write_zip(tmp_path / "bad.zip", members, symlinks)
    target = tmp_path / "deep" / "out"
    with pytest.raises(ArchiveError, match=problem) as info:
        safe_extract(archive, target, strip_top="seq")
    assert info.value.path == archive
    assert not list(tmp_path.rglob("evil.txt"))
    assert not list(target.rglob("*"))  # nothing extracted, not even the harmless members


def test_truncated_zip_is_detected(tmp_path: Path) -> None:
    archive = _write_zip(tmp_path / "a.zip", {f"seq/{i}.bin": bytes(range(256)) * 40 for i in range(5)})
    data = archive.read_bytes()
    (tmp_path / "cut.zip").write_bytes(data[: len(data) - 200])
    with pytest.raises(ArchiveError, match="not a complete zip archive"):
        verify_zip(tmp_path / "cut.zip")


def test_corrupt_member_fails_crc(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("seq/data.bin", b"A" * 1000)
    data = bytearray(buffer.getvalue())
    data[data.index(b"A" * 1000) + 500] = ord("B")  # flip one stored byte: central directory intact
    (tmp_path / "bad.zip").write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match="fails its CRC check"):
        verify_zip(tmp_path / "bad.zip")
