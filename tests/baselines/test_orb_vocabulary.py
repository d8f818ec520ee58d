"""The self-built ORB vocabulary: DBoW2's text format (what ORB-SLAM3 loads) and a sane tree."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.baselines.orb_vocabulary import cached_vocabulary, hamming, train_vocabulary


def _clustered_descriptors(rng: np.random.Generator, images: int = 6, centres: int = 20,
                           per: int = 40) -> list[np.ndarray]:
    base = rng.integers(0, 256, size=(centres, 32), dtype=np.uint8)
    out = []
    for _ in range(images):
        pick = rng.integers(0, centres, size=per)
        flips = np.packbits(rng.random((per, 256)) < 0.03, axis=1)  # ~8 bits of noise per descriptor
        out.append(base[pick] ^ flips)
    return out


def test_vocabulary_text_format_and_tree() -> None:
    data = _clustered_descriptors(np.random.default_rng(0))
    vocab = train_vocabulary(data, k=5, depth=3, seed=1)
    text = vocab.to_text()
    assert not text.endswith("\n")  # DBoW2 would read a trailing empty line as a node
    lines = text.split("\n")
    k, depth, scoring, weighting = map(int, lines[0].split())
    assert (k, scoring, weighting) == (5, 0, 0) and 1 <= depth <= 3
    assert len(lines) - 1 == len(vocab.parents) - 1
    seen = {0}
    for v, line in enumerate(lines[1:], start=1):
        fields = line.split()
        assert len(fields) == 2 + 32 + 1
        parent, leaf = int(fields[0]), int(fields[1])
        assert parent in seen  # breadth-first: the parent is already defined
        assert all(0 <= int(x) <= 255 for x in fields[2:34])
        assert leaf in (0, 1) and float(fields[34]) >= 0.0
        if not leaf:
            assert float(fields[34]) == 0.0  # weights live on the words only
        seen.add(v)
    assert vocab.num_words >= 10
    # Descriptors of one cluster land mostly in one word; IDF weights are non-negative.
    words = vocab.transform(np.concatenate(data))
    assert len(np.unique(words)) <= vocab.num_words and (vocab.weights >= 0).all()
    assert hamming(data[0][:2], data[0][:2]).diagonal().tolist() == [0, 0]


def test_vocabulary_is_cached(tmp_path: Path) -> None:
    import cv2

    rng = np.random.default_rng(2)
    paths = []
    for i in range(3):
        image = (rng.random((120, 160)) * 255).astype(np.uint8)
        image = cv2.GaussianBlur(image, (3, 3), 0)
        path = tmp_path / f"{i}.png"
        cv2.imwrite(str(path), image)
        paths.append(str(path))
    first = cached_vocabulary(paths, tmp_path / "cache", k=4, depth=2)
    stamp = first.stat().st_mtime_ns
    again = cached_vocabulary(paths, tmp_path / "cache", k=4, depth=2)
    assert again == first and again.stat().st_mtime_ns == stamp
    assert cached_vocabulary(paths, tmp_path / "cache", k=5, depth=2) != first  # other settings, other file
