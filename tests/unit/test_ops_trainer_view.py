"""The dashboard's models panel reads gate decisions from the trainer's registry (they outlive the
trainer that took them; its job records do not) and says why the champion last changed."""

from services.ops import ui
from services.ops.schemas import TrainerView


def test_gate_decisions_come_from_the_registry_after_a_failover() -> None:
    view = TrainerView(
        reachable=True, champion=2, champion_history=[1, 2],
        models=[{"version": 2, "model_version": "graspcnn-2", "aliases": ["champion"]}],
        jobs=[],  # the new leader ran no job: the dead leader's records went with its disk
        decisions=[{"kind": "pass", "version": 2, "job_id": "abcdef123456", "reasons": ["auc +0.01"]},
                   {"kind": "release", "version": 2, "reason": "initial"},
                   {"kind": "reject", "version": None, "job_id": "0123456789ab", "reasons": ["worse on the bench"]}],
        champion_changes=[{"action": "promote", "version": 2, "at": "2026-12-17T01:02:03.456+00:00",
                           "reason": "passed the evaluation gate"}],
    )
    html = ui.models(view)
    assert "abcdef12: passed – auc +0.01" in html
    assert "01234567: refused – worse on the bench" in html
    assert "initial" not in html  # a release decision is not a gate decision
    assert "last: promote to 2, 2026-12-17T01:02:03, passed the evaluation gate" in html


def test_without_registry_decisions_the_jobs_gates_are_shown() -> None:
    view = TrainerView(reachable=True, champion=1, jobs=[{"job_id": "feedbeef0000", "gate": {"passed": False,
                                                                                               "reasons": ["no data"]}}])
    assert "feedbeef: refused – no data" in ui.models(view)
    assert "No gate decision yet" in ui.models(TrainerView(reachable=True))
