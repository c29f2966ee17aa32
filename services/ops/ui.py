"""HTML fragments of the dashboard page, swapped in by htmx when the merged event stream says
something changed. Plain escaped strings and inline SVG: no template engine, no build step."""

from __future__ import annotations

import html
from collections.abc import Sequence

from services.ops.schemas import BedView, CycleView, GantryList, GantryView, JobPage, TrainerView

__all__ = ["bed_map", "esc", "estop_bar", "gantry_cards", "history_chart", "jobs_table", "live_view", "models",
           "status"]

OUTCOME_COLOURS = {"sampled": "#2e9d4f", "empty": "#e0a526", "no_target": "#7a8a99", "fault": "#d2372c"}


def esc(value: object) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def estop_bar(site: GantryList) -> str:
    buttons = [
        '<button class="estop estop-all" hx-post="/v1/estop" hx-ext="json-form" hx-swap="none" '
        'data-testid="estop-all">STOP ALL</button>'
    ]
    for g in site.gantries:
        cls = "estop stopped" if g.estopped else "estop"
        label = f"{esc(g.gantry_id)} STOPPED" if g.estopped else f"STOP {esc(g.gantry_id)}"
        buttons.append(
            f'<button class="{cls}" hx-post="/v1/gantries/{esc(g.gantry_id)}/estop" hx-ext="json-form" '
            f'hx-swap="none" data-testid="estop-{esc(g.gantry_id)}">{label}</button>'
        )
    return "".join(buttons)


# No `throttle:` on these triggers: htmx's throttle silences every trigger of the element for its
# window and drops the last event, so a card could miss the e-stop that followed a state change.
# While a request is in flight htmx queues the last trigger, which coalesces bursts by itself.
# The status also refreshes every 2 s: the controller's state (Run, Idle, Hold) changes between
# events, and its age should visibly grow if motion goes quiet.
def gantry_cards(gantries: Sequence[GantryView], beds: dict[str, BedView | None]) -> str:
    if not gantries:
        return '<p class="muted" data-testid="no-gantries">No gantry is alive yet: waiting for liveliness tokens…</p>'
    cards = []
    for g in gantries:
        gid = esc(g.gantry_id)
        bed = beds.get(g.gantry_id)
        choices = ""
        if bed is not None:
            choices = "".join(
                f'<label class="plant-choice"><input type="checkbox" name="plants" value="{esc(p.plant_id)}" '
                f'data-testid="choose-{gid}-{esc(p.plant_id)}">{esc(p.plant_id)}</label>'
                for p in bed.plants
            )
        cards.append(f"""
<section class="gantry card" id="gantry-{gid}" data-testid="gantry-{gid}">
  <h2>Gantry {gid}</h2>
  <div class="status" hx-get="/ui/gantries/{gid}/status"
       hx-trigger="load, every 2s, sse:state, sse:estop, sse:job, sse:cycle, sse:model">…</div>
  <div class="columns">
    <div class="live" hx-get="/ui/gantries/{gid}/view" hx-trigger="load, sse:plan">…</div>
    <div class="bed" hx-get="/ui/gantries/{gid}/bed" hx-trigger="load, sse:cycle">…</div>
  </div>
  <form class="job-form" hx-post="/v1/gantries/{gid}/jobs" hx-ext="json-form" hx-swap="none"
        data-testid="job-form-{gid}">
    <fieldset><legend>Start a job over the chosen plants</legend>{choices}</fieldset>
    <button type="submit" class="start" data-testid="start-{gid}">Start job</button>
  </form>
  <div class="history" hx-get="/ui/gantries/{gid}/history" hx-trigger="load, sse:cycle">…</div>
</section>""")
    return "".join(cards)


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f} %"


def status(g: GantryView) -> str:
    gid = esc(g.gantry_id)
    badge = (f'<span class="badge stopped" data-testid="estopped-{gid}">E-STOPPED: {esc(g.estop_reason)}</span>'
             f'<button class="reset" hx-post="/v1/gantries/{gid}/reset" hx-ext="json-form" hx-swap="none" '
             f'data-testid="reset-{gid}">Reset</button>'
             if g.estopped else f'<span class="badge ok" data-testid="running-{gid}">not stopped</span>')
    job = '<span class="muted">no job</span>'
    if g.job_id:
        cancel = ""
        if g.job_status in ("queued", "running"):
            cancel = (f'<button class="cancel" hx-post="/v1/gantries/{gid}/jobs/{esc(g.job_id)}/cancel" '
                      f'hx-ext="json-form" hx-swap="none" data-testid="cancel-{gid}">Cancel</button>')
        plant = f", at {esc(g.current_plant)}" if g.current_plant else ""
        job = (f'<span data-testid="job-{gid}">job {esc(g.job_id[:8])} {esc(g.job_status)}: '
               f'<b data-testid="cycles-{gid}">{g.job_cycles_done}</b>/{g.job_plants} cycles{plant}</span> {cancel}')
    return f"""
<div class="row">{badge}</div>
<dl class="facts">
  <dt>controller</dt><dd data-testid="state-{gid}">{esc(g.state or "unknown")}{' (homed)' if g.homed else ''}</dd>
  <dt>job</dt><dd>{job}</dd>
  <dt>model</dt><dd>{esc(g.model_version or "–")}</dd>
  <dt>success</dt><dd data-testid="success-{gid}">{_pct(g.success_rate)} of the last {g.cycles_counted} cycles
    (window {g.success_window})</dd>
  <dt>services</dt><dd>{esc(", ".join(g.services))}</dd>
</dl>"""


def live_view(g: GantryView) -> str:
    plan = g.last_plan
    if plan is None:
        return '<p class="muted">No plan yet: the camera view appears with the first cycle.</p>'
    caption = (f"plant {esc(plan.plant_id or '?')}: {esc(plan.status)}"
               + (f", leaf {plan.leaf_id}, score {plan.score:.2f}" if plan.score is not None else "")
               + (f" ({esc(plan.decided_by)})" if plan.decided_by else "")
               + (f" – {esc(plan.reason)}" if plan.reason else ""))
    return (f'<figure><img src="{esc(plan.picture_url)}" alt="latest scene of {esc(g.gantry_id)} with the chosen '
            f'grasp" data-testid="picture-{esc(g.gantry_id)}" loading="lazy">'
            f"<figcaption>{caption}</figcaption></figure>")


def bed_map(bed: BedView) -> str:
    """The bed from above: X along (3 m), Y across (1.5 m); each plant coloured by its last outcome."""
    if not bed.plants:
        return '<p class="muted">The bed has no plants.</p>'
    width_m = max(3.0, max(p.x_m for p in bed.plants) + 0.2)
    depth_m = max(1.5, max(p.y_m for p in bed.plants) + 0.2)
    scale = 300 / width_m
    h = depth_m * scale
    marks = []
    for p in bed.plants:
        colour = OUTCOME_COLOURS.get(p.last_outcome or "", "#ffffff")
        cx, cy = p.x_m * scale, p.y_m * scale
        title = f"{p.plant_id}: {p.last_outcome or 'not sampled yet'}" + (f" ({p.last_reason})" if p.last_reason else "")
        marks.append(
            f'<g data-testid="plant-{esc(bed.gantry_id)}-{esc(p.plant_id)}" data-outcome="{esc(p.last_outcome or "")}">'
            f'<title>{esc(title)}</title><circle cx="{cx:.1f}" cy="{cy:.1f}" r="11" fill="{colour}" '
            f'stroke="#234" stroke-width="1.5"/><text x="{cx:.1f}" y="{cy + 24:.1f}" text-anchor="middle" '
            f'font-size="10">{esc(p.plant_id)}</text></g>')
    legend = " ".join(f'<span class="dot" style="background:{c}"></span>{esc(k)}' for k, c in OUTCOME_COLOURS.items())
    return (f'<svg viewBox="-15 -15 {300 + 30} {h + 40:.0f}" role="img" aria-label="bed of {esc(bed.gantry_id)}">'
            f'<rect x="-10" y="-10" width="{300 + 20}" height="{h + 30:.0f}" fill="#d9c9a8" rx="6"/>'
            f'{"".join(marks)}</svg><div class="legend">{legend}</div>')


def history_chart(gantry_id: str, cycles: Sequence[CycleView], window: int) -> str:
    """Each cycle a coloured bar; the line is the success rate over the last `window` cycles."""
    if not cycles:
        return '<p class="muted">No cycles yet.</p>'
    shown = list(cycles)[-120:]
    w, h = 600, 120
    step = w / max(len(shown), 1)
    bars, points = [], []
    for i, c in enumerate(shown):
        x = i * step
        bars.append(f'<rect x="{x:.1f}" y="{h - 14}" width="{max(step - 1, 1):.1f}" height="14" '
                    f'fill="{OUTCOME_COLOURS.get(c.outcome, "#999")}"><title>{esc(c.plant_id)}: {esc(c.outcome)}'
                    f"</title></rect>")
        recent = shown[max(0, i + 1 - window): i + 1]
        rate = sum(1 for r in recent if r.outcome == "sampled") / len(recent)
        points.append(f"{x + step / 2:.1f},{(h - 20) - rate * (h - 30):.1f}")
    sampled = sum(1 for c in shown if c.outcome == "sampled")
    return (f'<svg viewBox="0 0 {w} {h}" class="chart" role="img" data-testid="history-{esc(gantry_id)}" '
            f'data-cycles="{len(shown)}" aria-label="outcome history">'
            f'<line x1="0" y1="{h - 20}" x2="{w}" y2="{h - 20}" stroke="#ccc"/>'
            f'<line x1="0" y1="10" x2="{w}" y2="10" stroke="#eee"/>'
            f'<polyline fill="none" stroke="#1f5fa8" stroke-width="2" points="{" ".join(points)}"/>'
            # One cycle is one point: a polyline needs two, so the rate shows as a dot then.
            + (f'<circle cx="{points[0].split(",")[0]}" cy="{points[0].split(",")[1]}" r="3" fill="#1f5fa8"/>'
               if len(points) == 1 else "")
            + f'{"".join(bars)}'
            f'</svg><p class="muted">{len(shown)} cycles, {sampled} sampled; the line is the success rate over '
            f"the last {window}.</p>")


def jobs_table(page: JobPage) -> str:
    if not page.jobs:
        return '<p class="muted">No jobs yet.</p>'
    rows = []
    for j in page.jobs:
        counts: dict[str, int] = {}
        for c in j.cycles:
            counts[c.outcome] = counts.get(c.outcome, 0) + 1
        summary = ", ".join(f"{n} {k}" for k, n in counts.items()) or "–"
        cancel = ""
        if j.status in ("queued", "running"):
            cancel = (f'<button class="cancel" hx-post="/v1/gantries/{esc(j.gantry_id)}/jobs/{esc(j.job_id)}/cancel" '
                      f'hx-ext="json-form" hx-swap="none">Cancel</button>')
        rows.append(f"<tr><td>{esc(j.gantry_id)}</td><td>{esc(j.job_id[:8])}</td><td>{esc(j.status)}</td>"
                    f"<td>{len(j.cycles)}/{len(j.plants)}</td><td>{esc(summary)}</td>"
                    f"<td>{esc(j.created_at.strftime('%H:%M:%S'))}</td><td>{cancel}</td></tr>")
    unreachable = (f'<p class="warn">Not answering: {esc(", ".join(page.unreachable))}</p>' if page.unreachable else "")
    return (f"{unreachable}<table><thead><tr><th>gantry</th><th>job</th><th>status</th><th>cycles</th>"
            f"<th>outcomes</th><th>created (UTC)</th><th></th></tr></thead><tbody>{''.join(rows)}</tbody></table>")


def models(view: TrainerView) -> str:
    if not view.reachable:
        return f'<p class="warn">Trainer not reachable: {esc(view.error)}</p>'
    rows = []
    for m in sorted(view.models, key=lambda m: -int(m.get("version", 0))):
        aliases = ", ".join(m.get("aliases", []))
        rows.append(f"<tr><td>{esc(m.get('version'))}</td><td>{esc(m.get('model_version'))}</td>"
                    f"<td>{esc(aliases)}</td><td>{esc(str(m.get('created_at', ''))[:19])}</td></tr>")
    gates = []
    # The registry's decisions outlive the trainer that took them (its job records do not).
    for entry in [d for d in view.decisions if d.get("kind") in ("pass", "reject")][-8:]:
        verdict = "passed" if entry.get("kind") == "pass" else "refused"
        raw = entry.get("reasons")
        reasons: list[object] = raw if isinstance(raw, list) else []
        gates.append(f"<li>{esc(str(entry.get('job_id', ''))[:8])}: {verdict} – {esc('; '.join(map(str, reasons)))}"
                     "</li>")
    for job in [] if view.decisions else view.jobs[-8:]:
        gate = job.get("gate")
        if not gate:
            continue
        verdict = "passed" if gate.get("passed") else "refused"
        gates.append(f"<li>{esc(job.get('job_id', '')[:8])}: {verdict} – {esc('; '.join(gate.get('reasons', [])))}"
                     "</li>")
    history = " → ".join(str(v) for v in view.champion_history) or "–"
    last_change = view.champion_changes[-1] if view.champion_changes else None
    if last_change is not None:
        history += (f" (last: {last_change.get('action')} to {last_change.get('version')}, "
                    f"{str(last_change.get('at', ''))[:19]}, {last_change.get('reason') or 'no reason given'})")
    return (f'<p>Champion <b data-testid="champion">{esc(view.champion)}</b>, challenger {esc(view.challenger) or "none"}; '
            f"releases: {esc(history)}</p>"
            f"<table><thead><tr><th>version</th><th>model</th><th>aliases</th><th>created</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>"
            + (f"<h3>Gate decisions</h3><ul>{''.join(gates)}</ul>" if gates else
               '<p class="muted">No gate decision yet.</p>'))
