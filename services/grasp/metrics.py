"""The grasp service's Prometheus metrics (served on ``/metrics``)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["GraspMetrics"]


class GraspMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.plan_duration = Histogram(
            "leafgrasp_plan_duration_seconds",
            "Wall time of one plan (scene decoded to plan chosen), seconds",
            buckets=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
            registry=registry,
        )
        self.plans = Counter("leafgrasp_plans_total", "Plans made, by status", ["status"], registry=registry)
        self.model_info = Gauge(
            "leafgrasp_model_info", "The GraspPointCNN version served (value 1)", ["version"], registry=registry
        )
        self.releases = Counter(
            "leafgrasp_model_releases_total", "Model releases offered, by result", ["result"], registry=registry
        )
        self.releases_rejected = Counter(
            "leafgrasp_model_releases_rejected_total",
            "Model releases refused, by reason (replayed: a sequence at or below the highest seen)",
            ["reason"],
            registry=registry,
        )
        self.scenes = Counter("leafgrasp_scenes_received_total", "LeafScenes received", registry=registry)
        self.scenes_rejected = Counter(
            "leafgrasp_scenes_rejected_total", "LeafScenes that could not be decoded", registry=registry
        )
        self.plans_unrecorded = Counter(
            "leafgrasp_plans_unrecorded_total",
            "Plans refused because the sample log could not record their candidates (a full disk)",
            registry=registry,
        )
        self.samples_logged = Counter(
            "leafgrasp_samples_logged_total", "Candidates written to the sample log", registry=registry
        )
        self.outcomes = Counter(
            "leafgrasp_outcomes_total", "Grasp outcomes received, by outcome", ["outcome"], registry=registry
        )
        for status in ("ok", "no_target", "error"):
            self.plans.labels(status)
