"""The ROS 2 topics of one gantry (documented in README.md "ROS 2"), and the LeafGrasp keys they mirror.

Every gantry's topics live under ``/<gantry id>/``; TF goes to the shared ``/tf`` with gantry-prefixed
frame names, as ROS tools expect one tree.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.ros2_bridge.ros_types import Types

__all__ = ["GantryTopics", "TF_TOPIC"]

TF_TOPIC = "/tf"


@dataclass(frozen=True)
class GantryTopics:
    gantry_id: str

    def _t(self, rest: str) -> str:
        return f"/{self.gantry_id}/{rest}"

    @property
    def namespace(self) -> str:
        return f"/{self.gantry_id}"

    @property
    def image(self) -> str:
        return self._t("camera/left/image_raw")

    @property
    def camera_info(self) -> str:
        return self._t("camera/left/camera_info")

    @property
    def depth(self) -> str:
        return self._t("camera/depth/image")

    @property
    def grasp_pose(self) -> str:
        return self._t("grasp/pose")

    @property
    def candidates(self) -> str:
        return self._t("grasp/candidates")

    @property
    def plan(self) -> str:
        return self._t("grasp/plan")

    @property
    def joints(self) -> str:
        return self._t("joint_states")

    @property
    def estop(self) -> str:
        """std_msgs/Empty here stops the gantry (forwarded to motion's e-stop key)."""
        return self._t("estop")

    @property
    def scene_wire(self) -> str:
        """Recordings only: the LeafGrasp scene byte for byte (leafgrasp_msgs/WireMessage)."""
        return self._t("leafgrasp/scene")

    @property
    def plan_wire(self) -> str:
        return self._t("leafgrasp/plan")

    @property
    def outcome_wire(self) -> str:
        return self._t("leafgrasp/outcome")

    def published(self) -> dict[str, str]:
        """Topic → ROS type of everything the bridge publishes."""
        return {
            self.image: Types.IMAGE, self.camera_info: Types.CAMERA_INFO, self.depth: Types.IMAGE,
            self.grasp_pose: Types.POSE_STAMPED, self.candidates: Types.MARKER_ARRAY, self.plan: Types.GRASP_PLAN,
            self.joints: Types.JOINT_STATE, TF_TOPIC: Types.TF_MESSAGE,
        }
