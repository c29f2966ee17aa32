"""Learned time budgets (`shared.budget`) and the lease that stretches to a plan source's budget."""

from __future__ import annotations

import math
import time

import pytest

from services.motion.lease import HeartbeatLease, LeaseExpiry
from shared.budget import LearnedBudget
from tests.support.wait import wait_for


def test_a_budget_is_headroom_times_the_p95_of_recent_durations_within_floor_and_ceiling() -> None:
    budget = LearnedBudget("frame", floor_s=2.0, initial_s=30.0, headroom=3.0, ceiling_s=60.0, window=20)
    assert budget.timeout_s == 30.0 and budget.measured == 0 and "nothing measured yet" in budget.describe()
    for _ in range(19):
        budget.observe(0.1)
    assert budget.timeout_s == 2.0  # 3 x 0.1 s is under the floor
    budget.observe(4.0)  # one slow frame in 20 lies above the p95 (nearest rank 19 of 20): an outlier
    assert budget.recent_quantile_s() == pytest.approx(0.1)
    for _ in range(5):
        budget.observe(4.0)  # the machine got busy: the budget follows
    assert budget.timeout_s == pytest.approx(12.0)
    for _ in range(20):
        budget.observe(50.0)
    assert budget.timeout_s == 60.0  # never above the ceiling
    assert "3 x p95 50 s of 20" in budget.describe()
    budget.observe(math.nan)
    budget.observe(-1.0)
    assert budget.measured == 20
    with pytest.raises(ValueError):
        LearnedBudget("bad", floor_s=5.0, initial_s=1.0, ceiling_s=1.0)


def test_a_stretched_lease_holds_for_the_budget_then_falls_back_to_its_period() -> None:
    expiries: list[LeaseExpiry] = []
    with HeartbeatLease(0.2, expiries.append, name="t") as lease:
        with lease.stretched(1.0) as period:
            assert period == 1.0 and lease.period_s == 1.0
            t0 = time.monotonic()
            wait_for(lambda: time.monotonic() - t0 > 0.5, 2.0, "half a second into the stretch")
            assert not lease.expired  # past the configured 0.2 s, inside the stretch
        assert lease.period_s == 0.2
        with lease.stretched(None) as period:
            assert period == 0.2
        wait_for(lambda: lease.expired, 2.0, "the lease to expire at its own period")
    assert len(expiries) == 1 and expiries[0].period_s == pytest.approx(0.2)


def test_the_suite_runs_beside_a_cpu_hog_unless_told_not_to() -> None:
    from tests import conftest

    if not conftest._hog_wanted():
        pytest.skip("LEAFGRASP_TEST_HOG=0: this run is without the hog")
    assert conftest._HOG is not None and conftest._HOG.poll() is None  # started, still spinning
