"""Bounded exploration among validated candidates (issue 11): which of the top-k *validated*
candidates a plan executes, and the probability it had of being executed (its propensity).

The planner hands over only candidates that passed every pre-grasp check, in the fusion's order;
exploration never reaches an unvalidated one. With the policy "off" (the default) the first is
always executed with propensity 1. With "epsilon" the greedy candidate is executed with probability
1 − ε + ε/k and each other one with ε/k; a budget caps the share of plans that explore over a
sliding window (when spent, ε is 0 for the plan and its propensity is 1). The propensity logged
with every sample is the probability the policy actually used for that plan, so training and the
gate's off-policy estimate (services/trainer/offpolicy.py) can correct for the choice.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ExplorationConfig", "Explorer", "Choice"]


class ExplorationConfig(BaseModel):
    """Per site (`LEAFGRASP_GRASP__EXPLORATION__…` through the grasp config). Off by default: a site
    explores only when it says so."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    policy: Literal["off", "epsilon"] = "off"
    epsilon: float = Field(0.2, ge=0, le=1, description="share of plans that try a non-greedy candidate")
    top_k: int = Field(3, ge=1, le=20, description="validated candidates (in fusion order) eligible")
    budget_share: float = Field(0.25, ge=0, le=1,
                                description="at most this share of the last `budget_window` plans explore")
    budget_window: int = Field(200, ge=1)
    seed: int | None = Field(None, description="RNG seed (None: from the OS); benchmarks fix it")

    @property
    def active(self) -> bool:
        return self.policy != "off" and self.epsilon > 0 and self.top_k > 1 and self.budget_share > 0


@dataclass(frozen=True)
class Choice:
    position: int  # index into the validated list handed in (0 = greedy)
    propensity: float  # probability this position had of being chosen
    policy: str  # "greedy" (no exploration possible/allowed), "exploit" or "explore"
    probabilities: tuple[float, ...] = (1.0,)  # of each eligible position (the rest had 0)


class Explorer:
    """Thread-safe: the grasp service plans from worker threads."""

    def __init__(self, config: ExplorationConfig | None = None) -> None:
        self.config = config or ExplorationConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._recent: deque[bool] = deque(maxlen=self.config.budget_window)
        self._lock = threading.Lock()

    @property
    def wanted(self) -> int:
        """How many validated candidates the planner should collect (1 when not exploring)."""
        return self.config.top_k if self.config.active else 1

    @property
    def explored_share(self) -> float:
        with self._lock:
            return float(np.mean(self._recent)) if self._recent else 0.0

    def choose(self, n_valid: int) -> Choice:
        if n_valid < 1:
            raise ValueError("choose needs at least one validated candidate")
        cfg = self.config
        with self._lock:
            # The budget counts explorations in the last `budget_window` plans against the whole
            # window, so a site that just started cannot spend it all on its first plans.
            spent = sum(self._recent) >= cfg.budget_share * cfg.budget_window
            k = min(n_valid, cfg.top_k)
            if not cfg.active or k < 2 or spent:
                self._recent.append(False)
                return Choice(0, 1.0, "greedy", (1.0,))
            eps = cfg.epsilon
            probs = np.full(k, eps / k)
            probs[0] += 1.0 - eps
            position = int(self._rng.choice(k, p=probs))
            self._recent.append(position != 0)
            return Choice(position, float(probs[position]), "exploit" if position == 0 else "explore",
                          tuple(float(p) for p in probs))
