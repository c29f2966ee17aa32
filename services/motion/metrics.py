"""The motion service's Prometheus metrics (``GET /metrics``): cycles, jobs, e-stops, lease expiries, outbox."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["MotionMetrics"]


class MotionMetrics:
    """One set per service instance, on the app's own registry (tests run several in one process)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.cycles = Counter(
            "leafgrasp_cycles_total", "Sampling cycles by outcome", ["outcome"], registry=registry
        )
        self.cycle_duration = Histogram(
            "leafgrasp_cycle_duration_seconds",
            "Whole cycle: travel, plan, grasp, retract",
            buckets=(1, 2, 5, 10, 20, 30, 60, 120, 300),
            registry=registry,
        )
        self.grasp_duration = Histogram(
            "leafgrasp_grasp_duration_seconds",
            "Pre-grasp to retract",
            buckets=(0.5, 1, 2, 5, 10, 20, 60),
            registry=registry,
        )
        self.estops = Counter("leafgrasp_estop_total", "Software e-stops", ["source"], registry=registry)
        self.estop_latency = Histogram(
            "leafgrasp_estop_latency_seconds",
            "Feed hold + jog cancel + torque off, written",
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25),
            registry=registry,
        )
        self.lease_expiries = Counter("leafgrasp_lease_expiries_total", "Heartbeat lease expiries", registry=registry)
        self.jobs = Counter("leafgrasp_jobs_total", "Finished jobs by status", ["status"], registry=registry)
        self.job_running = Gauge("leafgrasp_job_running", "1 while a job runs", registry=registry)
        self.outbox_outcomes = Gauge(
            "leafgrasp_outbox_outcomes",
            "Outcomes in the outbox: pending (to deliver), dead (refused by grasp for good), "
            "unwritten (waiting in memory: the disk refused them)",
            ["state"],
            registry=registry,
        )
