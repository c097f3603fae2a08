"""The landing plan's lead after a late solve: grows to cover the solve, never installs late."""

from __future__ import annotations

import pytest

from companion.config import ConfigError, load_config
from companion.mission import PLAN_ATTEMPTS, next_plan_lead


def test_next_lead_covers_twice_the_measured_solve():
    assert next_plan_lead(0.25, 0.4, 1, 2.0) == pytest.approx(0.8)
    assert next_plan_lead(0.25, 0.05, 1, 2.0) == 0.25       # never less lead than before


def test_the_lead_is_capped_and_no_more_attempts_means_abort():
    assert next_plan_lead(0.25, 1.5, 1, 2.0) == 2.0           # capped: the snapshot must stay fresh
    assert next_plan_lead(0.25, 0.4, PLAN_ATTEMPTS, 2.0) is None


def test_max_plan_lead_is_validated():
    with pytest.raises(ConfigError, match="max_plan_lead_s"):
        load_config(overrides={"mission.max_plan_lead_s": -1.0})
