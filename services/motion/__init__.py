"""Motion: the gantry controller, gripper servo and needle axis behind small interfaces, their
safety rules (limits, homing, heartbeat lease, e-stop) and sampling jobs. The machine geometry it
plans with (kinematics, limits, the bed layout) is `shared.machine`, shared with the sim's twin.

Import the submodules directly (`services.motion.grbl_driver`, …); this package imports nothing
so that loading one driver never loads the others.
"""

__all__: list[str] = []
