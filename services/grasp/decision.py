"""Hybrid decision (paper §3.6): S = (1−w)·S_CV + w·S_ML with w = min(cap, gain·C), C = |S_ML − 0.5|·2.

Modes: hybrid (confidence-weighted, geometric fallback when every C is below the threshold),
geometric (S_CV), neural (S_ML alone ranks), static (fixed blend). The ablation
"confidence_weighting" replaces w by the cap for every candidate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, overload

import numpy as np
import numpy.typing as npt

from services.grasp.config import GraspConfig

__all__ = ["Decision", "confidence", "decide"]


@overload
def confidence(score: float) -> float: ...
@overload
def confidence(score: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float32]: ...
def confidence(score: float | npt.NDArray[np.floating[Any]]) -> float | npt.NDArray[np.float32]:
    """C = |S - 0.5| * 2: 1 for a decided score (0 or 1), 0 for a coin flip (0.5).

    DESIGN.md erratum: the paper prints C = 1 - |S - 0.5| * 2, which gives the *lowest* confidence
    to extreme predictions, contradicting its own next sentence; this is the stated intent.
    """
    if isinstance(score, np.ndarray):
        out: npt.NDArray[np.float32] = np.abs(score.astype(np.float32) - np.float32(0.5)) * np.float32(2.0)
        return out
    return abs(float(score) - 0.5) * 2.0


@dataclass
class Decision:
    scores: np.ndarray  # final per-candidate score
    weights: np.ndarray  # w_ML per candidate
    confidences: np.ndarray | None
    decided_by: str


def decide(geometric: np.ndarray, cnn: np.ndarray | None, config: GraspConfig) -> Decision:
    """Per-candidate final scores. `geometric` is S_CV, `cnn` is S_ML (None without a model)."""
    s_cv = geometric / max(float(geometric.max()), 1e-9) if geometric.size else geometric
    zeros = np.zeros_like(s_cv)
    if config.mode == "geometric" or cnn is None:
        decided = "geometric" if config.mode == "geometric" else "geometric_fallback"
        return Decision(s_cv, zeros, None if cnn is None else confidence(cnn), decided)
    conf = confidence(cnn)
    if config.mode == "neural":
        return Decision(cnn.astype(np.float32), np.ones_like(s_cv), conf, "neural")
    if config.mode == "static":
        w = np.full_like(s_cv, config.static_cnn_weight)
        return Decision((1 - w) * s_cv + w * cnn, w, conf, "static")
    if float(conf.max()) < config.fallback_confidence:
        return Decision(s_cv, zeros, conf, "geometric_fallback")
    if config.uses("confidence_weighting"):
        w = np.minimum(config.cnn_cap, config.cnn_confidence_gain * conf)
    else:
        w = np.full_like(s_cv, config.cnn_cap)
    return Decision((1 - w) * s_cv + w * cnn, w.astype(np.float32), conf, "hybrid")
