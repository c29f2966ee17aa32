"""Wall-clock fault injection for one service process (the e2e fault matrix's clock jump).

On PYTHONPATH of a process whose environment names ``LEAFGRASP_TEST_CLOCK_SHIFT_FILE``, this
module (imported by `site` before anything else) makes ``time.time()`` return the real wall
clock plus the number of seconds written in that file, re-read at most every 0.2 s: writing
``2592000`` there steps the process's wall clock 30 days ahead at once, as NTP or a dead RTC
battery would, while ``time.monotonic()`` is untouched (a step cannot move it). Whatever the
process binds ``time.time`` to at import (a default argument) sees the shifted clock too.
Without the variable it does nothing. Tests only: never on the path of a real deployment.
"""

from __future__ import annotations

import os
import time

_PATH = os.environ.get("LEAFGRASP_TEST_CLOCK_SHIFT_FILE")

if _PATH:
    _real_time = time.time
    _real_monotonic = time.monotonic
    _state = [0.0, -1.0]  # shift (s), monotonic time it was read

    def _shift_s() -> float:
        now = _real_monotonic()
        if now - _state[1] > 0.2:
            _state[1] = now
            try:
                with open(_PATH) as f:
                    _state[0] = float(f.read().strip() or 0.0)
            except (OSError, ValueError):
                _state[0] = 0.0
        return _state[0]

    def _shifted_time() -> float:
        return _real_time() + _shift_s()

    time.time = _shifted_time
