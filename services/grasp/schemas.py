"""The grasp service's HTTP bodies (`app.py` uses them as request and response models)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field

from services.grasp.config import GraspWeights, LeafWeights
from shared.plan import Mode

__all__ = ["ConfigUpdate", "ConfigView"]



class ConfigUpdate(BaseModel):
    """``PUT /v1/config``: the fields given replace the current ones (nested weights merge field
    by field); fields left out keep their values. Validated as a whole GraspConfig."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode | None = None
    cnn_cap: float | None = Field(None, ge=0, le=1, description="w_ML = min(cap, 0.6·C)")
    leaf_weights: LeafWeights | None = None
    grasp_weights: GraspWeights | None = None
    without: list[str] | None = Field(None, description="ablation switches (services.grasp.config.ABLATIONS)")


class ConfigView(BaseModel):
    """``GET /v1/config``: the planner settings the next plan uses."""

    mode: Mode
    cnn_cap: float
    leaf_weights: LeafWeights
    grasp_weights: GraspWeights
    without: list[str]
    revision: int = Field(description="increases with every accepted PUT")
    updated_at: datetime
