"""Judging a grasp model from logged outcomes (issue 11): calibration of S_ML, off-policy estimates
of a policy's success on logged plans, and the sequential test that watches a release live.

Numpy only (no torch): the gate and the learning benchmark call it on scores they already have.

- Calibration: Brier score, expected calibration error and the reliability diagram's bins, so that
  C = |S − 0.5|·2 can be read as a probability's distance from a coin flip.
- Off-policy: each logged plan carries its validated candidates, the one executed, the
  probability the logging policy had of executing it (its propensity) and the physics' verdict.
  A target policy is a function plan → candidate position; its success is estimated by
  self-normalised inverse propensity (SNIPS) and by doubly robust (DR, reward model = a fixed
  model's calibrated scores), each with a bootstrap interval over plans. Comparisons are paired:
  the difference of two policies is bootstrapped on the same resampled plans.
- Live watch: Wald's sequential probability ratio test on a release's live outcomes against the
  success rate of the model it replaced, over a sliding window; it says "rollback", "keep" or
  "continue".
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

__all__ = [
    "Calibration",
    "LoggedPlan",
    "PASS",
    "OffPolicyEstimate",
    "Policy",
    "SequentialWatch",
    "WatchVerdict",
    "calibration",
    "fusion_policy",
    "off_policy_compare",
    "off_policy_estimate",
    "release_gate",
]


class Calibration(BaseModel):
    samples: int
    positives: int
    brier: float | None = None
    ece: float | None = None  # expected calibration error, equal-width bins, weighted by count
    bins: list[dict[str, float]] = []  # lo, hi, count, mean_score, success_rate


def calibration(scores: npt.ArrayLike, labels: npt.ArrayLike, n_bins: int = 10) -> Calibration:
    """Brier score, ECE and reliability bins of probabilities `scores` against 0/1 outcomes."""
    s = np.asarray(scores, np.float64).reshape(-1)
    y = np.asarray(labels, np.float64).reshape(-1)
    if s.size == 0:
        return Calibration(samples=0, positives=0)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    which = np.clip(np.digitize(s, edges[1:-1]), 0, n_bins - 1)
    bins = []
    ece = 0.0
    for b in range(n_bins):
        m = which == b
        if not m.any():
            continue
        mean_s, rate = float(s[m].mean()), float(y[m].mean())
        ece += m.sum() / s.size * abs(mean_s - rate)
        bins.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": float(m.sum()),
                     "mean_score": mean_s, "success_rate": rate})
    return Calibration(samples=int(s.size), positives=int(y.sum()), brier=float(np.mean((s - y) ** 2)),
                       ece=float(ece), bins=bins)


@dataclass
class LoggedPlan:
    """One executed plan as the sample log holds it: the validated candidates in the logging
    policy's order, which was executed, with what probability, and what happened."""

    plan_id: str
    plant: str  # hold-outs and splits are per plant (scene), never per candidate
    patches: npt.NDArray[np.float32]  # [K, 9, 32, 32]: every candidate of the executed leaf
    geometric: npt.NDArray[np.float32]  # [K] S_CV
    valid: npt.NDArray[np.bool_]  # [K] passed validation (a target policy may choose only these)
    executed: int  # index in the K
    propensity: float
    reward: int  # 1 sampled, 0 otherwise
    reason: str | None = None
    extra: dict[str, object] = field(default_factory=dict)


# A policy maps a logged plan to the candidate index it would execute (deterministic), or PASS
# when it would not execute this leaf at all (a leaf veto sends the gantry to another leaf).
PASS = -1
Policy = Callable[[LoggedPlan], int]


def fusion_policy(scores_of: Callable[[LoggedPlan], npt.NDArray[np.float32] | None],
                  decide_fn: Callable[[npt.NDArray[np.float32], npt.NDArray[np.float32] | None],
                                      npt.NDArray[np.float32]],
                  veto: float = 0.0) -> Policy:
    """The planner's greedy rule on a logged leaf: the best validated candidate by `decide_fn(S_CV,
    S_ML)` (the fusion), or PASS when its S_ML is below `veto` (the leaf veto)."""
    def policy(plan: LoggedPlan) -> int:
        s_ml = scores_of(plan)
        final = np.asarray(decide_fn(plan.geometric, s_ml), np.float64)
        final = np.where(plan.valid, final, -np.inf)
        best = int(np.argmax(final))
        if veto > 0 and s_ml is not None and float(s_ml[best]) < veto:
            return PASS
        return best
    return policy


# q(plan, action) -> expected success of taking `action` (a candidate index or PASS) on the plan.
RewardModel = Callable[[LoggedPlan, int], float]


class OffPolicyEstimate(BaseModel):
    plans: int
    matched: int  # plans where the target policy executes what was executed
    snips: float | None = None
    snips_ci: tuple[float, float] | None = None
    dr: float | None = None
    dr_ci: tuple[float, float] | None = None
    logged_success: float | None = None


def _terms(plans: Sequence[LoggedPlan], policy: Policy, reward_model: RewardModel | None) -> tuple[np.ndarray, ...]:
    w = np.zeros(len(plans))
    r = np.zeros(len(plans))
    dr = np.zeros(len(plans))
    for k, p in enumerate(plans):
        a = policy(p)
        match = float(a == p.executed)
        w[k] = match / max(p.propensity, 1e-6)
        r[k] = p.reward
        if reward_model is not None:
            dr[k] = reward_model(p, a) + w[k] * (p.reward - reward_model(p, p.executed))
    return w, r, dr


def _boot(values_fn: Callable[[np.ndarray], float], n: int, resamples: int, seed: int) -> tuple[float, float] | None:
    if n == 0:
        return None
    rng = np.random.default_rng(seed)
    stats = [values_fn(rng.integers(0, n, n)) for _ in range(resamples)]
    stats = [s for s in stats if math.isfinite(s)]
    if not stats:
        return None
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def _snips(w: np.ndarray, r: np.ndarray, idx: np.ndarray) -> float:
    ws = w[idx].sum()
    return float((w[idx] * r[idx]).sum() / ws) if ws > 0 else float("nan")


def off_policy_estimate(plans: Sequence[LoggedPlan], policy: Policy, *,
                        reward_model: RewardModel | None = None,
                        resamples: int = 1000, seed: int = 0) -> OffPolicyEstimate:
    """SNIPS and DR estimates of `policy`'s success rate on `plans`, 95 % bootstrap intervals."""
    n = len(plans)
    if n == 0:
        return OffPolicyEstimate(plans=0, matched=0)
    w, r, dr = _terms(plans, policy, reward_model)
    all_idx = np.arange(n)
    out = OffPolicyEstimate(plans=n, matched=int((w > 0).sum()), logged_success=float(r.mean()),
                            snips=_snips(w, r, all_idx),
                            snips_ci=_boot(lambda i: _snips(w, r, i), n, resamples, seed))
    if reward_model is not None:
        out.dr = float(dr.mean())
        out.dr_ci = _boot(lambda i: float(dr[i].mean()), n, resamples, seed)
    return out


class PolicyComparison(BaseModel):
    plans: int
    differing: int  # plans where the two policies execute different candidates
    dr_diff: float | None = None  # challenger − champion
    dr_diff_ci: tuple[float, float] | None = None
    snips_diff: float | None = None
    snips_diff_ci: tuple[float, float] | None = None


def off_policy_compare(plans: Sequence[LoggedPlan], challenger: Policy, champion: Policy,
                       reward_model: RewardModel, *,
                       resamples: int = 1000, seed: int = 0) -> PolicyComparison:
    """Paired DR and SNIPS differences (challenger − champion) with 95 % bootstrap intervals."""
    n = len(plans)
    if n == 0:
        return PolicyComparison(plans=0, differing=0)
    w1, r, d1 = _terms(plans, challenger, reward_model)
    w0, _, d0 = _terms(plans, champion, reward_model)
    differing = sum(challenger(p) != champion(p) for p in plans)
    diff = d1 - d0
    all_idx = np.arange(n)

    def snips_diff(i: np.ndarray) -> float:
        return _snips(w1, r, i) - _snips(w0, r, i)

    return PolicyComparison(plans=n, differing=int(differing), dr_diff=float(diff.mean()),
                            dr_diff_ci=_boot(lambda i: float(diff[i].mean()), n, resamples, seed),
                            snips_diff=snips_diff(all_idx),
                            snips_diff_ci=_boot(snips_diff, n, resamples, seed))


WatchVerdict = Literal["continue", "keep", "rollback"]


class SequentialWatch:
    """Wald's SPRT on a release's live outcomes, over the last `window` of them.

    H0: success = `baseline` (the replaced model's live rate); H1: success = baseline − `worse_by`.
    "rollback" when the log-likelihood ratio crosses log((1 − β)/α), "keep" when it falls below
    log(β/(1 − α)) after at least `min_outcomes`; "continue" otherwise. The window keeps an old
    good run from hiding a later drop.
    """

    def __init__(self, baseline: float, *, worse_by: float = 0.15, alpha: float = 0.05, beta: float = 0.2,
                 window: int = 80, min_outcomes: int = 20) -> None:
        p0 = min(max(baseline, 0.02), 0.98)
        p1 = min(max(p0 - worse_by, 0.01), p0 - 1e-3)
        self.baseline, self.p0, self.p1 = baseline, p0, p1
        self._win = math.log(p1 / p0), math.log((1 - p1) / (1 - p0))
        self.upper = math.log((1 - beta) / alpha)
        self.lower = math.log(beta / (1 - alpha))
        self.min_outcomes = min_outcomes
        self._recent: deque[int] = deque(maxlen=window)
        self.seen = 0

    @property
    def llr(self) -> float:
        s = sum(self._recent)
        return s * self._win[0] + (len(self._recent) - s) * self._win[1]

    @property
    def success_rate(self) -> float | None:
        return float(np.mean(self._recent)) if self._recent else None

    def add(self, success: bool) -> WatchVerdict:
        self._recent.append(int(success))
        self.seen += 1
        llr = self.llr
        if llr >= self.upper:
            return "rollback"
        if self.seen >= self.min_outcomes and llr <= self.lower:
            return "keep"
        return "continue"


def release_gate(frozen_challenger: Sequence[bool], frozen_champion: Sequence[bool],
                 comparison: PolicyComparison | None, *, frozen_tolerance: int = 0) -> tuple[bool, list[str]]:
    """Release a challenger only if it is no worse than the champion (a) on the frozen simulated set,
    plant for plant, judged by the grasp physics (at most `frozen_tolerance` fewer successes), and
    (b) off-policy on held-out logged plants: the 95 % interval of the DR difference must reach 0.
    Returns (passed, reasons with the numbers)."""
    if len(frozen_challenger) != len(frozen_champion):
        raise ValueError("both models must be judged on the same frozen plants")
    reasons: list[str] = []
    passed = True
    c, k = int(sum(frozen_challenger)), int(sum(frozen_champion))
    if c < k - frozen_tolerance:
        passed = False
        reasons.append(f"frozen set: {c} vs champion {k} of {len(frozen_champion)}")
    if comparison is not None and comparison.dr_diff_ci is not None and comparison.dr_diff_ci[1] < 0:
        passed = False
        reasons.append(f"off-policy DR difference {comparison.dr_diff:.3f}, 95 % CI "
                       f"[{comparison.dr_diff_ci[0]:.3f}, {comparison.dr_diff_ci[1]:.3f}] below 0")
    if passed:
        reasons.append(f"no worse on the frozen set ({c} vs {k} of {len(frozen_champion)}) and off-policy")
    return passed, reasons
