"""The per-pair choice between GART's and the match stage's matches as the refine stage's tracks."""

import numpy as np
import pytest

from stages.refine.track_source import choose_track_matches


def _m(n: int, start: int = 0) -> np.ndarray:
    return np.stack([np.arange(start, start + n), np.arange(start, start + n) + 1], axis=1).astype(np.int32)


def test_the_match_stage_set_is_taken_where_it_holds_enough_inliers() -> None:
    pairs = np.array([[0, 1], [0, 2], [1, 3]])
    sync = [_m(10), _m(40), _m(8)]
    # (0, 1): the match stage has 9 of GART's 10; (0, 2): 10 of 40; (1, 3): the match stage did not accept it
    match_pairs = np.array([[0, 2], [0, 1]])
    match = [_m(10, 100), _m(9, 200)]
    chosen, swapped = choose_track_matches(pairs, sync, match_pairs, match, min_ratio=0.5)
    assert swapped == 1
    assert np.array_equal(chosen[0], match[1])
    assert chosen[1] is sync[1] and chosen[2] is sync[2]
    everything, swapped = choose_track_matches(pairs, sync, match_pairs, match, min_ratio=0.0)
    assert swapped == 2 and np.array_equal(everything[1], match[0]) and everything[2] is sync[2]


def test_identical_sets_do_not_count_as_swapped_and_an_empty_set_is_never_taken() -> None:
    pairs = np.array([[0, 1], [1, 2]])
    sync = [_m(5), _m(5)]
    chosen, swapped = choose_track_matches(pairs, sync, pairs, [_m(5), _m(0)], min_ratio=0.0)
    assert swapped == 0 and np.array_equal(chosen[0], sync[0]) and chosen[1] is sync[1]
    with pytest.raises(ValueError, match="min_ratio"):
        choose_track_matches(pairs, sync, pairs, sync, min_ratio=-1.0)
