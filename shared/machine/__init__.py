"""The machine's geometry, shared by the robot (motion) and its digital twin (sim).

- `shared.machine.limits`: machine-coordinate targets (`MachinePose`) and the workspace limits;
- `shared.machine.kinematics`: the frames, the calibration file and the camera/tool transforms;
- `shared.machine.bed`: where every plant stands (the bed layout file, ``GET /v1/bed``);
- `shared.machine.envelope`: the space around a plant where a grasp for it may lie.

Pure geometry, pydantic models and file loading: no service settings, no I/O at import. Both
sides import one implementation, so a convention error here is caught by the hand-computed
poses in ``tests/unit/test_machine_frames.py`` rather than cancelled out between them.
"""

from __future__ import annotations

__all__: list[str] = []
