"""`--set KEY=VALUE`: nested settings, frozen groups (refine.odometry) included, and clear errors."""

from __future__ import annotations

import pytest

from pipeline.config import EstimateConfig, apply_setting


def test_a_setting_inside_a_frozen_group_is_set_on_a_changed_copy() -> None:
    config = EstimateConfig()
    before = config.refine.odometry
    apply_setting(config, "refine.odometry.gaps=[1,2,5]")
    apply_setting(config, "pass_choice.signal=depth")
    assert config.refine.odometry.gaps == (1, 2, 5) and before.gaps == (1, 2, 4)
    assert config.refine.odometry.max_change_m == before.max_change_m  # the rest of the group is kept
    assert config.pass_choice.signal == "depth"


def test_bad_settings_name_the_problem() -> None:
    config = EstimateConfig()
    with pytest.raises(ValueError, match="unknown setting 'refine.odometry.nope'"):
        apply_setting(config, "refine.odometry.nope=1")
    with pytest.raises(ValueError, match="group of settings"):
        apply_setting(config, "refine.odometry=1")
    with pytest.raises(ValueError, match="gaps must be >= 1"):  # the frozen group's own check runs
        apply_setting(config, "refine.odometry.gaps=[0]")
    with pytest.raises(ValueError, match="pass_choice.signal"):
        apply_setting(config, "pass_choice.signal=psychic")
