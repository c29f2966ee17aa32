"""Time budgets measured on the machine at hand, for the timeouts and leases of the cycle.

A bare constant is either too tight on a busy machine (a frame that takes 6 s under load fails a
5 s wait) or too loose everywhere else. A `LearnedBudget` is `headroom` × the 95th percentile of
the recent durations of the step it bounds, never below a floor (a step that was fast so far
may still jitter) and never above a ceiling (a stuck step must still end); before the first
measurement it is `initial_s`, which a service replaces by timing the step once at start-up
where it can. `describe()` states it for logs and `/metrics`.
"""

from __future__ import annotations

import math
import threading
from collections import deque

__all__ = ["LearnedBudget"]


class LearnedBudget:
    """A timeout (seconds) learned from the durations of what it bounds. Thread-safe."""

    def __init__(
        self,
        name: str,
        *,
        floor_s: float,
        initial_s: float,
        headroom: float = 3.0,
        ceiling_s: float = math.inf,
        window: int = 32,
        quantile: float = 0.95,
    ) -> None:
        if not 0 < floor_s <= ceiling_s:
            raise ValueError(f"budget {name!r}: need 0 < floor_s <= ceiling_s, got {floor_s}, {ceiling_s}")
        if headroom < 1.0 or not 0.0 < quantile <= 1.0 or window < 1:
            raise ValueError(f"budget {name!r}: headroom >= 1, 0 < quantile <= 1, window >= 1")
        self.name = name
        self.floor_s = floor_s
        self.ceiling_s = ceiling_s
        self.initial_s = initial_s
        self.headroom = headroom
        self.quantile = quantile
        self._durations: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()

    def observe(self, duration_s: float) -> None:
        """Record one duration of the step (a success, or a timeout's full wait: both are evidence)."""
        if math.isfinite(duration_s) and duration_s >= 0:
            with self._lock:
                self._durations.append(float(duration_s))

    @property
    def measured(self) -> int:
        with self._lock:
            return len(self._durations)

    def recent_quantile_s(self) -> float | None:
        """The `quantile` of the recent durations (nearest rank); None before any."""
        with self._lock:
            ordered = sorted(self._durations)
        if not ordered:
            return None
        return ordered[min(len(ordered) - 1, max(0, math.ceil(self.quantile * len(ordered)) - 1))]

    @property
    def timeout_s(self) -> float:
        q = self.recent_quantile_s()
        learned = self.initial_s if q is None else self.headroom * q
        return min(self.ceiling_s, max(self.floor_s, learned))

    def describe(self) -> str:
        q = self.recent_quantile_s()
        if q is None:
            basis = f"initial {self.initial_s:.3g} s, nothing measured yet"
        else:
            basis = f"{self.headroom:g} x p{round(self.quantile * 100)} {q:.3g} s of {self.measured}"
        return f"{self.name} budget {self.timeout_s:.3g} s ({basis}; floor {self.floor_s:g} s, ceiling {self.ceiling_s:g} s)"
