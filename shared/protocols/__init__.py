"""Wire codecs that a hardware driver and its simulator share, so both speak one implementation.

`dynamixel`: ROBOTIS Dynamixel Protocol 2.0 packets; `grbl`: the GRBL 1.1 / grblHAL line grammar.
Pure code: no I/O, no threads.
"""

from __future__ import annotations

__all__: list[str] = []
