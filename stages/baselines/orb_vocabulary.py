"""A bag-of-words vocabulary of ORB descriptors in the text format ORB-SLAM3 loads (DBoW2's ``ORBvoc.txt``).

ORB-SLAM3 needs a vocabulary to start (place recognition, relocalisation, loop closure), and the official
one is not shipped with its bindings. When the user has none, this module builds one from the ORB
descriptors of the sequence's own frames, the way DBoW2 trains one:

1. Hierarchical k-majority clustering: at each node the descriptors are split into ``k`` clusters
   (k-means++ seeding with Hamming distance, then alternating nearest-centre assignment and a bitwise
   majority vote per centre), recursively to depth ``L``; the leaves are the words.
2. TF-IDF weights: a word's weight is ``log(N / n_w)``, N the number of images, n_w those that contain
   the word (the term-frequency part is computed by ORB-SLAM3 at query time).

The text format, one node per line after a header ``k L scoring weighting`` (0 0 = L1 norm, TF-IDF):
``parent_id is_leaf d_0 ... d_31 weight``, nodes in breadth-first order (node 0, the root, is implicit).
DBoW2's reader creates one node per line until the end of the file, so the file must not end with a
newline (an empty last line would become a node with an undefined parent).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("syncpose.baselines")

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between binary descriptors. a: [M x 32] uint8, b: [K x 32] uint8 -> [M x K]."""
    return _POPCOUNT[a[:, None, :] ^ b[None, :, :]].sum(axis=2, dtype=np.int32)


def _nearest(descriptors: np.ndarray, centres: np.ndarray, chunk: int = 4096) -> np.ndarray:
    out = np.empty(len(descriptors), dtype=np.int64)
    for s in range(0, len(descriptors), chunk):
        out[s:s + chunk] = np.argmin(hamming(descriptors[s:s + chunk], centres), axis=1)
    return out


def _majority(descriptors: np.ndarray) -> np.ndarray:
    """Bitwise majority of [M x 32] uint8 descriptors -> [32] uint8 (ties give 0, as in DBoW2)."""
    bits = np.unpackbits(descriptors, axis=1)
    return np.packbits((2 * bits.sum(axis=0, dtype=np.int64) > len(descriptors)).astype(np.uint8))


def k_majority(descriptors: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 10) -> np.ndarray:
    """Split [M x 32] descriptors (M > k) into k clusters; returns the label of each, [M] in 0..k'-1 (k' <= k,
    empty clusters dropped)."""
    m = len(descriptors)
    # k-means++ seeding with Hamming distances.
    centres = [descriptors[rng.integers(m)]]
    dist = hamming(descriptors, centres[0][None])[:, 0].astype(np.float64)
    while len(centres) < k:
        weights = dist**2
        total = weights.sum()
        if total <= 0:
            break  # every descriptor equals a centre already
        centres.append(descriptors[rng.choice(m, p=weights / total)])
        dist = np.minimum(dist, hamming(descriptors, centres[-1][None])[:, 0])
    centre_array = np.stack(centres)
    labels = _nearest(descriptors, centre_array)
    for _ in range(iterations):
        centre_array = np.stack([_majority(descriptors[labels == c]) for c in np.unique(labels)])
        new = _nearest(descriptors, centre_array)
        if np.array_equal(new, labels):
            break
        labels = new
    _, labels = np.unique(labels, return_inverse=True)  # drop empty clusters
    return labels


@dataclass
class _Node:
    parent: int
    descriptor: np.ndarray
    members: np.ndarray  # indices of the training descriptors below this node
    depth: int
    children: list[int] = field(default_factory=list)
    weight: float = 0.0


@dataclass(frozen=True)
class Vocabulary:
    """A trained tree: ``nodes`` in breadth-first order (0 = root), the leaves being the words."""

    k: int
    depth: int
    parents: np.ndarray  # [V] int, -1 for the root
    descriptors: np.ndarray  # [V x 32] uint8
    leaf: np.ndarray  # [V] bool
    weights: np.ndarray  # [V] float64 (IDF on words, 0 elsewhere)

    @property
    def num_words(self) -> int:
        return int(self.leaf.sum())

    def to_text(self) -> str:
        lines = [f"{self.k} {self.depth} 0 0"]  # L1-norm scoring, TF-IDF weighting
        for v in range(1, len(self.parents)):
            desc = " ".join(str(int(x)) for x in self.descriptors[v])
            lines.append(f"{self.parents[v]} {int(self.leaf[v])} {desc} {self.weights[v]:.6f}")
        return "\n".join(lines)  # no trailing newline: see the module docstring

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """Word node id of each descriptor [M x 32] -> [M] (descending to the nearest child at each level)."""
        children: dict[int, list[int]] = {}
        for v in range(1, len(self.parents)):
            children.setdefault(int(self.parents[v]), []).append(v)
        out = np.empty(len(descriptors), dtype=np.int64)
        for i, d in enumerate(descriptors):
            node = 0
            while node in children:
                kids = children[node]
                node = kids[int(np.argmin(hamming(d[None], self.descriptors[kids])[0]))]
            out[i] = node
        return out


def train_vocabulary(descriptors_per_image: list[np.ndarray], k: int = 10, depth: int = 5, seed: int = 0,
                     min_leaf: int = 1) -> Vocabulary:
    """Hierarchical k-majority vocabulary with IDF weights from images' ORB descriptors ([M_i x 32] uint8).

    The depth is lowered so the tree has no more levels than the data can fill (k^L <= descriptors).
    """
    if not 2 <= k <= 20:
        raise ValueError(f"vocabulary branching factor k must be in 2..20 (DBoW2's limit), got {k}")
    parts = [np.asarray(d, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in descriptors_per_image]
    image_of = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)]) if parts else np.zeros(0, int)
    data = np.concatenate(parts) if parts else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    if len(data) < k:
        raise ValueError(f"only {len(data)} ORB descriptors to train a vocabulary with k = {k}")
    depth = max(1, min(depth, int(math.floor(math.log(len(data), k)))))
    rng = np.random.default_rng(seed)
    nodes = [_Node(-1, np.zeros(DESCRIPTOR_BYTES, np.uint8), np.arange(len(data)), 0)]
    queue = deque([0])
    while queue:
        v = queue.popleft()
        node = nodes[v]
        if node.depth >= depth or len(node.members) <= max(k, min_leaf):
            continue
        sub = data[node.members]
        labels = k_majority(sub, k, rng)
        if labels.max() == 0:
            continue  # all identical: stays a leaf
        for c in range(labels.max() + 1):
            members = node.members[labels == c]
            nodes.append(_Node(v, _majority(data[members]), members, node.depth + 1))
            node.children.append(len(nodes) - 1)
            queue.append(len(nodes) - 1)
    num_images = max(1, len(parts))
    for node in nodes[1:]:
        if not node.children:
            n_w = len(np.unique(image_of[node.members]))
            node.weight = math.log(num_images / max(1, n_w))
    leaf = np.array([not n.children for n in nodes])
    leaf[0] = False
    return Vocabulary(
        k=k, depth=depth, parents=np.array([n.parent for n in nodes]),
        descriptors=np.stack([n.descriptor for n in nodes]), leaf=leaf,
        weights=np.array([n.weight for n in nodes]),
    )


def orb_descriptors(image_paths: list[str], max_images: int = 200, num_features: int = 1000,
                    scale_factor: float = 1.2, num_levels: int = 8) -> list[np.ndarray]:
    """ORB descriptors ([M x 32] uint8) of up to ``max_images`` frames spread evenly over the list, with
    the detector settings ORB-SLAM3 uses."""
    import cv2

    picks = np.unique(np.linspace(0, len(image_paths) - 1, min(max_images, len(image_paths))).round().astype(int))
    orb = cv2.ORB_create(nfeatures=num_features, scaleFactor=scale_factor, nlevels=num_levels, fastThreshold=7)
    out = []
    for i in picks:
        gray = cv2.imread(image_paths[i], cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise OSError(f"{image_paths[i]}: cannot read image")
        _, desc = orb.detectAndCompute(gray, None)
        if desc is not None and len(desc):
            out.append(desc)
    return out


def cached_vocabulary(image_paths: list[str], cache_dir: Path, k: int = 10, depth: int = 5, seed: int = 0,
                      max_images: int = 200) -> Path:
    """Build (or reuse) the vocabulary of a sequence's frames under ``cache_dir``; returns the file.

    The file name hashes the images and the settings, so a cached vocabulary is reused only for the same
    inputs. Written atomically (temporary file, then rename).
    """
    key = hashlib.sha256(repr((sorted(image_paths), k, depth, seed, max_images)).encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"orbvoc-{key}.txt"
    if path.is_file():
        log.info("ORB vocabulary: reusing %s", path)
        return path
    descriptors = orb_descriptors(image_paths, max_images=max_images)
    vocab = train_vocabulary(descriptors, k=k, depth=depth, seed=seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(vocab.to_text(), encoding="ascii")
    os.replace(tmp, path)
    log.info("ORB vocabulary: %d words (k=%d, L=%d) from %d images -> %s", vocab.num_words, vocab.k, vocab.depth,
             len(descriptors), path)
    return path
