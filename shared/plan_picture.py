"""The one drawing of a grasp plan: leaf outlines, candidates, the chosen point, the fingers'
closing line and a caption. Perception draws it over its scene overlay, the plan command and
the demos over the left image.
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.plan import GraspPlan
from shared.scene import LeafScene

__all__ = ["draw_plan", "plan_picture"]


def draw_plan(image_bgr: np.ndarray, plan: GraspPlan, *, labels: np.ndarray | None = None) -> np.ndarray:
    """A copy of `image_bgr` (the left image's size, or the left half of an overlay) with `plan`
    drawn on it; with `labels` (the scene's leaf ids) the considered leaves are outlined too.
    Strokes scale with the picture's height (1080 px = 1)."""
    img = image_bgr.copy()
    scale = max(0.4, img.shape[0] / 1080.0)
    thick = max(1, int(round(3 * scale)))
    if labels is not None:
        for leaf in plan.leaves:
            mask = (labels == leaf.id).astype(np.uint8)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            chosen = leaf.id == plan.leaf_id
            cv2.drawContours(img, contours, -1, (255, 128, 0) if chosen else (200, 200, 200),
                             thick + 1 if chosen else 1)
    for cand in plan.candidates:
        colour = (0, 0, 255) if cand.rejected else (0, int(255 * min(1.0, max(0.0, cand.score))), 255)
        cv2.circle(img, (int(cand.pixel[0]), int(cand.pixel[1])), max(2, int(6 * scale)), colour, max(1, thick - 1))
    if plan.grasp is not None:
        u, v = (int(round(c)) for c in plan.grasp.pixel)
        cv2.drawMarker(img, (u, v), (255, 255, 255), cv2.MARKER_CROSS, int(40 * scale), thick + 1)
        # Fingers close across the midrib: the closing line is perpendicular to the leaf axis.
        ang = plan.grasp.leaf_axis_rad + np.pi / 2
        d = np.array([np.cos(ang), np.sin(ang)]) * 45 * scale
        cv2.line(img, (int(u - d[0]), int(v - d[1])), (int(u + d[0]), int(v + d[1])), (0, 255, 255), thick)
        text = (f"leaf {plan.leaf_id}  score {plan.grasp.score:.2f}  z {plan.grasp.point_m[2]:.3f} m"
                f"  ({plan.decided_by})")
    else:
        text = f"{plan.status}: {plan.reason or plan.error or ''}"[:90]
    org = (int(20 * scale), int(50 * scale))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 1.2 * scale, (0, 0, 0), thick * 2)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 1.2 * scale, (255, 255, 255), thick)
    return img


def plan_picture(scene: LeafScene, plan: GraspPlan) -> np.ndarray:
    """The plan over the scene's left image (black where the scene carries none), leaves outlined."""
    base = scene.left_bgr if scene.left_bgr is not None else np.zeros((*scene.labels.shape, 3), np.uint8)
    return draw_plan(base, plan, labels=scene.labels)
