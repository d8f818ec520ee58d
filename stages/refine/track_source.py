"""Which matches of a frame pair become the bundle adjustment's tracks: GART's or the match stage's.

GART (the sync stage) matches a pair again with the synchronized poses in the match distance, so its inliers
lean towards those poses; the match stage's inliers were found by the descriptors alone. Per pair, the
match stage's set is used when it holds at least ``min_ratio`` times as many inliers as GART's (GART's set
wins where the poses' guidance found many more, as on wide baselines); pairs the match stage did not
accept keep GART's matches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def choose_track_matches(pairs: np.ndarray, sync_matches: Sequence[np.ndarray], match_pairs: np.ndarray,
                         match_matches: Sequence[np.ndarray], min_ratio: float) -> tuple[list[np.ndarray], int]:
    """Per pair of ``pairs`` [P x 2] (frame indices), the sync stage's [M_p x 2] keypoint matches or the match
    stage's for the same pair (``match_pairs`` [Q x 2] with ``match_matches``, accepted pairs only).

    Returns the chosen list (aligned with ``pairs``) and how many pairs took the match stage's set.
    """
    if min_ratio < 0:
        raise ValueError(f"min_ratio must be >= 0, got {min_ratio}")
    by_pair = {(int(i), int(j)): m for (i, j), m in zip(np.asarray(match_pairs).reshape(-1, 2), match_matches)}
    chosen: list[np.ndarray] = []
    swapped = 0
    for (i, j), ours in zip(np.asarray(pairs).reshape(-1, 2), sync_matches):
        theirs = by_pair.get((int(i), int(j)))
        if theirs is not None and len(theirs) and len(theirs) >= min_ratio * len(ours):
            swapped += int(len(theirs) != len(ours) or not np.array_equal(theirs, ours))
            chosen.append(theirs)
        else:
            chosen.append(ours)
    return chosen, swapped
