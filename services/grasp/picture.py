"""A picture of one grasp decision: selected leaf outline, candidates, chosen point, finger closing line."""

from __future__ import annotations

import cv2
import numpy as np

from shared.plan import GraspPlan
from shared.scene import LeafScene

__all__ = ["plan_picture"]


def plan_picture(scene: LeafScene, plan: GraspPlan) -> np.ndarray:
    base = scene.left_bgr if scene.left_bgr is not None else np.zeros((*scene.labels.shape, 3), np.uint8)
    img = base.copy()
    for leaf in plan.leaves:
        mask = (scene.labels == leaf.id).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        chosen = leaf.id == plan.leaf_id
        cv2.drawContours(img, contours, -1, (255, 128, 0) if chosen else (200, 200, 200), 4 if chosen else 1)
    for cand in plan.candidates:
        colour = (0, 0, 255) if cand.rejected else (0, int(255 * min(1.0, cand.score)), 255)
        cv2.circle(img, cand.pixel, 6, colour, 2)
    if plan.grasp is not None:
        u, v = (int(round(c)) for c in plan.grasp.pixel)
        cv2.drawMarker(img, (u, v), (255, 255, 255), cv2.MARKER_CROSS, 40, 4)
        # Fingers close across the midrib: draw the closing line perpendicular to the leaf axis.
        ang = plan.grasp.leaf_axis_rad + np.pi / 2
        d = np.array([np.cos(ang), np.sin(ang)]) * 45
        cv2.line(img, (int(u - d[0]), int(v - d[1])), (int(u + d[0]), int(v + d[1])), (0, 255, 255), 3)
        z = plan.grasp.point_m[2]
        text = f"leaf {plan.leaf_id}  score {plan.grasp.score:.2f}  z {z:.3f} m  ({plan.decided_by})"
    else:
        text = f"{plan.status}: {plan.reason or plan.error}"
    cv2.putText(img, text, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (0, 0, 0), 6)
    cv2.putText(img, text, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 2)
    return img
