"""Features extracted in parallel chunks (a CPU budget above one core) equal the one-thread extraction exactly:
the same manifest rows and the same bytes in the feature store, also when frames lower their contrast
threshold so that chunk starts must be detected again."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from stages.features import FeatureConfig, extract_sequence
from stages.features import extract as extract_module

CONFIGS = {
    "textured": FeatureConfig(),  # frames keep the full threshold: chunks never need repair
    "lowering": FeatureConfig(contrast_threshold=0.3),  # every frame lowers it twice: chunk starts repaired
}


def _store_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_chunked_extraction_equals_one_thread(name: str, easy_frames, tmp_path: Path,  # noqa: ANN001
                                              monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    config = CONFIGS[name]
    monkeypatch.setattr(extract_module, "CHUNK_FRAMES", 3)  # 16 frames: six chunks, five chunk starts
    monkeypatch.setenv("SYNCPOSE_UNIT_CPUS", "1")
    one = extract_sequence(easy_frames, tmp_path / "one", config)
    monkeypatch.setenv("SYNCPOSE_UNIT_CPUS", "2")
    with caplog.at_level(logging.DEBUG, logger="syncpose.features"):
        two = extract_sequence(easy_frames, tmp_path / "two", config)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "store"} for r in rows]  # noqa: E731
    assert strip(two) == strip(one)
    assert _store_bytes(tmp_path / "two") == _store_bytes(tmp_path / "one")
    lowered = [r["detect_threshold"] < config.contrast_threshold for r in one]
    repaired = "detected again at chunk starts" in caplog.text
    if name == "lowering":
        assert sum(lowered) >= 8 and repaired  # the repair path ran and still matched
    else:
        assert not any(lowered) and not repaired


def test_a_bad_budget_is_a_clear_error(easy_frames, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    monkeypatch.setenv("SYNCPOSE_UNIT_CPUS", "two")
    with pytest.raises(ValueError, match="SYNCPOSE_UNIT_CPUS='two'"):
        extract_sequence(easy_frames, tmp_path / "store", FeatureConfig())
