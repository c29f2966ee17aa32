"""Issue 11: exploration among validated candidates, the leaf veto, propensities in the sample log,
off-policy estimates, calibration, the live sequential watch and registry decisions."""

from datetime import UTC, datetime

import numpy as np
import pytest

from services.grasp.config import GraspConfig
from services.grasp.exploration import ExplorationConfig, Explorer
from services.grasp.planner import GraspPlanner
from services.grasp.sample_log import LoggedCandidate, SampleLog
from services.perception.pipeline import Perception
from services.trainer.dataset import PatchDataset
from services.trainer.offpolicy import (
    PASS,
    LoggedPlan,
    SequentialWatch,
    calibration,
    fusion_policy,
    off_policy_compare,
    off_policy_estimate,
)
from services.trainer.registry import ModelRegistry
from services.trainer.train import TrainConfig, sample_weights
from shared.messages import GraspOutcome


def test_exploration_off_is_greedy_with_propensity_one():
    ex = Explorer()
    assert ex.wanted == 1
    for _ in range(20):
        c = ex.choose(5)
        assert (c.position, c.propensity, c.policy) == (0, 1.0, "greedy")


def test_epsilon_greedy_frequencies_match_the_logged_propensities():
    ex = Explorer(ExplorationConfig(policy="epsilon", epsilon=0.3, top_k=3, budget_share=1.0, seed=1))
    picks = [ex.choose(5) for _ in range(6000)]
    counts = np.bincount([c.position for c in picks], minlength=3) / len(picks)
    expected = np.array([1 - 0.3 + 0.1, 0.1, 0.1])
    assert np.allclose(counts, expected, atol=0.02)
    for c in picks[:50]:
        assert c.position < 3 and c.propensity == pytest.approx(expected[c.position])
    # Fewer validated candidates than top_k: only those can be drawn.
    assert {ex.choose(2).position for _ in range(200)} <= {0, 1}


def test_the_budget_caps_exploration_over_the_window():
    ex = Explorer(ExplorationConfig(policy="epsilon", epsilon=1.0, top_k=3, budget_share=0.1, budget_window=100,
                                    seed=2))
    picks = [ex.choose(3) for _ in range(100)]
    explored = sum(c.policy == "explore" for c in picks)
    assert explored <= 10
    # Once spent, a plan is greedy with propensity 1 (what was actually used).
    assert picks[-1].policy == "greedy" and picks[-1].propensity == 1.0


class _FakeCNN:
    """Scores every candidate alike (a model that predicts every grasp on the scene fails)."""

    version = "fake-1"

    def __init__(self, value: float) -> None:
        self.value = value

    def predict(self, patches):
        return np.full(len(patches), self.value, np.float32)


@pytest.fixture(scope="module")
def perceived(small_scenes):
    perception = Perception()
    return [perception.perceive(s.pair.left_bgr, s.pair.right_bgr, s.calibration, scene_id=s.name,
                                camera_pose=s.camera_pose) for s in small_scenes]


def test_exploring_planner_executes_only_validated_candidates_and_reports_the_propensity(perceived):
    cfg = GraspConfig(exploration=ExplorationConfig(policy="epsilon", epsilon=1.0, top_k=3, budget_share=1.0, seed=3))
    planner = GraspPlanner(cfg, None)
    seen = set()
    for _ in range(4):
        for scene in perceived:
            result = planner.plan(scene)
            if result.plan.status != "ok":
                continue
            chosen = result.plan.candidates[result.chosen_index]
            assert chosen.validated is True and chosen.rejected is None
            assert result.chosen_index in result.valid_indices[:3]
            assert result.plan.propensity == pytest.approx(result.action_probs[result.chosen_index])
            assert sum(result.action_probs.values()) == pytest.approx(1.0)
            seen.add(result.plan.choice)
    assert "explore" in seen


def test_the_leaf_veto_moves_to_the_next_leaf_and_falls_back_when_every_leaf_is_vetoed(perceived):
    base = GraspPlanner(GraspConfig(mode="hybrid"), _FakeCNN(0.9))
    vetoing = GraspPlanner(GraspConfig(mode="hybrid", cnn_leaf_veto=0.5), _FakeCNN(0.1))
    checked = 0
    for scene in perceived:
        a, b = base.plan(scene), vetoing.plan(scene)
        if a.plan.status != "ok":
            continue
        checked += 1
        # Every leaf vetoed: the first leaf's choice is kept (no refusal), the reason says why.
        assert b.plan.status == "ok" and b.leaf_id == a.leaf_id
        assert "CNN predicts failure" in (b.plan.reason or "")
    assert checked >= 2
    off = GraspPlanner(GraspConfig(mode="hybrid", cnn_leaf_veto=0.0), _FakeCNN(0.1))
    assert all("CNN predicts" not in (off.plan(s).plan.reason or "") for s in perceived)


def test_a_vetoed_leaf_is_passed_over_for_one_the_model_trusts(perceived):
    class ByLeaf:
        version = "fake-2"

        def __init__(self):
            self.calls = 0

        def predict(self, patches):
            self.calls += 1
            return np.full(len(patches), 0.1 if self.calls == 1 else 0.9, np.float32)

    for scene in perceived:
        first = GraspPlanner(GraspConfig(mode="hybrid"), _FakeCNN(0.9)).plan(scene)
        vetoed = GraspPlanner(GraspConfig(mode="hybrid", cnn_leaf_veto=0.5), ByLeaf()).plan(scene)
        if first.plan.status == "ok" and len(first.plan.leaves) > 1 and vetoed.leaf_id != first.leaf_id:
            assert vetoed.plan.status == "ok" and f"leaf {first.leaf_id}: CNN predicts failure" in vetoed.plan.reason
            return
    pytest.skip("no small scene has a second plannable leaf")


def test_sample_log_keeps_validation_propensity_and_the_outcome_reason(tmp_path, perceived):
    planner = GraspPlanner(GraspConfig(mode="geometric"))
    result = next(r for r in (planner.plan(s) for s in perceived) if r.plan.status == "ok")
    plan = result.plan
    cands = [LoggedCandidate(i, c.geometric, c.cnn, 1.0, c.validated, result.action_probs.get(i, 0.0))
             for i, c in enumerate(plan.candidates)]
    with SampleLog(tmp_path / "s.sqlite", "g1") as log:
        log.record_plan(plan, result.patches, cands, result.chosen_index)
        log.record_outcome(GraspOutcome(outcome_id="o1", plan_id=plan.plan_id, cycle_id="c1", gantry_id="g1",
                                        outcome="empty", reason="blocked", at=datetime.now(UTC)))
        records, _, _, _ = log.batch(labelled_only=False)
    chosen = [r for r in records if r.chosen]
    assert len(chosen) == 1 and chosen[0].label == 0 and chosen[0].reason == "blocked"
    assert chosen[0].propensity == pytest.approx(1.0) and chosen[0].validated is True
    assert all(r.propensity == 0.0 for r in records if not r.chosen)


def _plans(rng, n, p_explore):
    """Two candidates per plan; candidate 0 succeeds 50 %, candidate 1 80 %; logging picks 0 with 1 − p."""
    plans = []
    for k in range(n):
        a = int(rng.random() < p_explore)
        prop = p_explore if a == 1 else 1 - p_explore
        reward = int(rng.random() < (0.8 if a == 1 else 0.5))
        plans.append(LoggedPlan(f"p{k}", f"plant{k}", np.zeros((2, 9, 32, 32), np.float32),
                                np.array([1.0, 0.9], np.float32), np.array([True, True]), a, prop, reward))
    return plans


def test_off_policy_estimates_recover_each_policys_success_and_their_difference():
    plans = _plans(np.random.default_rng(0), 3000, 0.3)
    always_1 = off_policy_estimate(plans, lambda p: 1, reward_model=lambda p, a: 0.6)
    always_0 = off_policy_estimate(plans, lambda p: 0, reward_model=lambda p, a: 0.6)
    assert always_1.snips == pytest.approx(0.8, abs=0.04) and always_1.dr == pytest.approx(0.8, abs=0.05)
    assert always_0.snips == pytest.approx(0.5, abs=0.04)
    assert always_1.snips_ci[0] < always_1.snips < always_1.snips_ci[1]
    diff = off_policy_compare(plans, lambda p: 1, lambda p: 0, lambda p, a: 0.6, resamples=300)
    assert diff.dr_diff == pytest.approx(0.3, abs=0.07) and diff.dr_diff_ci[0] > 0
    # A policy that passes the leaf is valued at the reward model's guess, never matched.
    passing = off_policy_estimate(plans, lambda p: PASS, reward_model=lambda p, a: 0.6)
    assert passing.matched == 0 and passing.dr == pytest.approx(0.6)


def test_fusion_policy_picks_the_best_valid_candidate_or_passes_under_the_veto():
    plan = LoggedPlan("p", "x", np.zeros((3, 9, 32, 32), np.float32), np.array([1.0, 0.9, 0.8], np.float32),
                      np.array([False, True, True]), 1, 1.0, 1)
    geometric_first = fusion_policy(lambda p: None, lambda s, m: s)
    assert geometric_first(plan) == 1  # candidate 0 is best but not valid
    low = fusion_policy(lambda p: np.array([0.9, 0.2, 0.3], np.float32), lambda s, m: s, veto=0.5)
    assert low(plan) == PASS


def test_calibration_brier_and_reliability():
    rng = np.random.default_rng(1)
    s = rng.random(20000)
    y = (rng.random(20000) < s).astype(int)
    good = calibration(s, y)
    assert good.ece < 0.02 and good.brier == pytest.approx(1 / 6, abs=0.01)
    bad = calibration(np.clip(s + 0.3, 0, 1), y)
    assert bad.ece > 0.15 and bad.brier > good.brier
    assert sum(b["count"] for b in good.bins) == 20000


def test_sequential_watch_rolls_back_a_worse_model_and_keeps_an_equal_one():
    rng = np.random.default_rng(2)
    worse = SequentialWatch(0.8, worse_by=0.15)
    verdicts = [worse.add(bool(rng.random() < 0.5)) for _ in range(80)]
    assert "rollback" in verdicts and verdicts.index("rollback") < 60
    same = SequentialWatch(0.8, worse_by=0.15)
    verdicts = [same.add(bool(rng.random() < 0.8)) for _ in range(80)]
    assert "rollback" not in verdicts and "keep" in verdicts


def test_sample_weights_balance_classes_and_weigh_the_teacher_down():
    n = 10
    ds = PatchDataset(np.zeros((n, 9, 32, 32), np.float32), np.array([1] * 8 + [0] * 2, np.uint8),
                      np.array([f"s{k}" for k in range(n)]), np.array(["outcome"] * 6 + ["teacher"] * 4),
                      np.array([f"id{k}" for k in range(n)]))
    w, pos_weight = sample_weights(ds, TrainConfig(teacher_weight=0.25, pos_weight_mode="balanced"))
    assert w.flatten().tolist() == [1.0] * 6 + [0.25] * 4
    # positives: 6 outcome + 2 teacher = 6.5; negatives: 2 teacher = 0.5
    assert pos_weight == pytest.approx(0.5 / 6.5)
    _, fixed = sample_weights(ds, TrainConfig())
    assert fixed == 2.0


def test_registry_records_decisions_with_their_numbers(tmp_path):
    reg = ModelRegistry(tmp_path / "r")
    reg.record_decision("reject", None, frozen_challenger=10, frozen_champion=11)
    reg.record_decision("rollback", 1, live_success=0.5)
    got = reg.decisions()
    assert [d["kind"] for d in got] == ["reject", "rollback"] and got[0]["frozen_champion"] == 11


def test_release_gate_refuses_a_challenger_worse_on_the_frozen_set_or_off_policy():
    from services.trainer.offpolicy import PolicyComparison, release_gate

    ok, _ = release_gate([True, True, False], [True, False, False], None)
    assert ok
    worse, reasons = release_gate([True, False, False], [True, True, False], None)
    assert not worse and "frozen set: 1 vs champion 2" in reasons[0]
    bad_ope = PolicyComparison(plans=50, differing=10, dr_diff=-0.1, dr_diff_ci=(-0.2, -0.01))
    refused, reasons = release_gate([True], [True], bad_ope)
    assert not refused and "off-policy" in reasons[0]


@pytest.mark.slow  # renders ~36 scenes and trains once (~4 min on the shared cores)
def test_learning_bench_runs_the_whole_loop_and_records_every_decision(tmp_path):
    import argparse

    from bench.learning_bench import _write_outputs, render_markdown, run

    args = argparse.Namespace(rounds=1, plants=32, gantries=2, heldout=2, gate=2, veto=0.5, epsilon=0.5, budget=1.0,
                              teacher_weight=0.2, epochs=2, train_budget_s=30.0, watch_worse_by=0.15,
                              watch_window=80, threads=1, workers=0, cache=None, out=tmp_path / "l.json")
    report = run(args)
    (r,) = report["rounds"]
    assert "skipped" not in r, "too few training plans: raise plants"
    assert r["plants"] == 32 and r["explored"] >= 1
    # Both gantries served the shipped default through a signed release before learning.
    assert set(r["models_served"]) == {report["round0_heldout"]["model"]}
    kinds = [d["kind"] for d in report["decisions"]]
    assert kinds[0] == "release" and kinds[-1] in ("release", "reject")
    gate = r["gate"]
    assert gate["frozen_n"] == 2 and "ope" in gate and gate["train"]["outcome_samples"] > 0
    if gate["passed"]:
        assert r["served_after"] == report["decisions"][-1]["served"][0] != report["round0_heldout"]["model"]
    else:
        assert r["served_after"] == report["round0_heldout"]["model"]
    _write_outputs(report, args.out)
    assert "| 1 |" in render_markdown(report) and (tmp_path / "l_curve.png").stat().st_size > 1000


def test_the_release_gate_replays_both_models_on_logged_plans_and_says_its_numbers():
    from services.grasp.cnn import GraspCNN
    from services.trainer.fleet_gate import decide_release
    from services.trainer.offpolicy import LoggedPlan
    from services.trainer.settings import DEFAULT_MODEL_DIR

    cnn = GraspCNN(DEFAULT_MODEL_DIR)
    rng = np.random.default_rng(3)
    plans = [LoggedPlan(plan_id=f"p{i}", plant=f"plant{i}", patches=rng.random((4, 9, 32, 32), dtype=np.float32),
                        geometric=rng.random(4).astype(np.float32), valid=np.array([True, True, True, False]),
                        executed=int(i % 3), propensity=0.8 if i % 3 == 0 else 0.1, reward=int(i % 2))
             for i in range(12)]
    cfg = GraspConfig(mode="hybrid")
    same = decide_release(cnn, cnn, [], plans, cfg, reward_baseline=0.5)
    assert same.passed and same.ope is not None and same.ope.differing == 0 and same.ope.dr_diff == 0.0
    assert same.holdout_plans == 12 and same.frozen_n == 0 and same.calibration_brier is not None
    # Against frozen geometric (no champion model) the hybrid may choose differently; the numbers say how.
    vs_geo = decide_release(cnn, None, [], plans, cfg.model_copy(update={"cnn_leaf_veto": 0.99}))
    assert vs_geo.champion is None and vs_geo.ope is not None and vs_geo.ope.differing > 0
    assert vs_geo.reward_baseline == pytest.approx(0.5)  # default: the held-out logged success rate
    # Nothing logged with a candidate set: the off-policy half is said not to have run.
    none = decide_release(cnn, cnn, [], [], cfg)
    assert none.passed and none.ope is None and any("off-policy test not run" in r for r in none.reasons)


def test_the_trainer_service_gates_on_the_learning_benchs_frozen_plants():
    from bench.seeds import LEARNING_GATE_SEEDS
    from services.trainer.settings import TrainerSettings

    s = TrainerSettings()
    first, n = s.physics_gate_first_seed, s.physics_gate_plants
    assert n > 0 and first in LEARNING_GATE_SEEDS and first + n - 1 in LEARNING_GATE_SEEDS
