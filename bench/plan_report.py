"""The plan run's report: every step's verdict and key metrics, the unit, the devices, drift, one HTML page."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from . import history
from .plan import PlanRun
from .report import STYLE, _fmt, _png, _table

KEY_METRICS = ("rise_time_s", "overshoot_pct", "steady_state_error_rad", "limit_cycle_rad", "rms_error_rad",
               "phase_lag_deg", "max_error_rad", "peak_iq_a")


def as_json(pr: PlanRun, drift: list[history.Drift], devices: dict) -> dict:
    return {
        "plan": pr.plan.name, "plan_run": pr.id, "folder": str(pr.folder), "unit": pr.unit, "operator": pr.operator,
        "started": pr.started, "finished": pr.finished, "passed": pr.passed, "stopped_at": pr.stopped_at,
        "software_version": devices.get("software_version"), "devices": devices.get("identities", {}),
        "steps": [{"index": s.index, "name": s.step.name, "profile": s.step.profile.name, "controller": s.step.controller,
                   "status": s.status, "mcap": s.mcap, "message": s.message, "metrics": s.metrics,
                   "limits": (s.result or {}).get("limits", {}), "derived": _derived(s)} for s in pr.steps],
        "drift": [{"metric": d.metric, "baseline": d.baseline, "value": d.value, "change": d.change,
                   "tolerance": d.tolerance, "flagged": d.flagged} for d in drift],
    }


def _derived(step) -> dict:
    if not step.mcap or not Path(step.mcap).is_file():
        return {}
    from .derived import derived_metrics
    from .rundata import load_run

    try:
        return derived_metrics(load_run(step.mcap))
    except Exception:  # a log the analysis cannot read has no derived values; the step's verdict stands
        return {}


def devices_of(pr: PlanRun) -> dict:
    """Software version and device identities, from the first step that has a log."""
    from .mcaplog import read

    for s in pr.steps:
        if s.mcap and Path(s.mcap).is_file():
            meta = read(s.mcap, topics=set()).metadata
            return {"software_version": meta.get("run", {}).get("software_version"),
                    "identities": {k: v for k, v in meta.items() if k.endswith("_identity")}}
    return {}


def unit_drift(pr: PlanRun, store_file: Path) -> list[history.Drift]:
    """This plan run's values against the unit's first acceptance, for the plan's drift tolerances."""
    if not store_file.is_file():
        return []
    with history.Store(store_file) as store:
        runs = store.runs(unit=pr.unit.get("serial"))
    mine = {str(Path(s.mcap).resolve()) for s in pr.steps if s.mcap}
    return [d for d in history.drifts(runs, pr.plan.drift) if d.path in mine]


def write(pr: PlanRun, data: dict) -> Path:
    from .outfiles import write_text

    write_text(pr.folder / "plan.json", json.dumps(data, indent=1), "--output-dir")  # whole or absent
    verdict = "PASS" if pr.passed else "FAIL"
    rows = []
    for s in data["steps"]:
        cls = {"passed": "PASS", "failed": "FAIL"}.get(s["status"], "FAIL" if s["status"] != "not run" else "")
        keys = ", ".join(f"{k} {_fmt(s['metrics'].get(k))}" for k in KEY_METRICS if s["metrics"].get(k) is not None)
        keys += "".join(f", {k} {_fmt(v)}" for k, v in s["derived"].items())
        failed = ", ".join(k for k, v in s["limits"].items() if v.get("passed") is False)
        rows.append([str(s["index"]), html.escape(s["name"]), html.escape(s["profile"]), s["controller"],
                     f"<span class='{cls}'>{s['status']}</span>" + (f"<br><small>{html.escape(s['message'])}</small>"
                                                                  if s["message"] else ""),
                     html.escape(failed), html.escape(keys)])
    unit = ", ".join(f"{k} {html.escape(v)}" for k, v in pr.unit.items())
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(pr.id)}</title>"
             f"<style>{STYLE}</style></head><body>",
             f"<h1>{html.escape(pr.plan.name)} · {html.escape(pr.unit.get('serial', '?'))}: "
             f"<span class='{verdict}'>{verdict}</span></h1>",
             f"<p>unit: {unit}<br>operator: {html.escape(pr.operator)} · software {html.escape(str(data['software_version']))}"
             f"<br>started {pr.started} · finished {pr.finished}"
             + (f"<br><b>stopped at {html.escape(pr.stopped_at)}</b>" if pr.stopped_at else "") + "</p>",
             "<h2>Steps</h2>", _table(["#", "step", "profile", "controller", "result", "limits failed", "key metrics"], rows)]
    if data["drift"]:
        parts.append("<h2>Drift from the unit's first acceptance</h2>")
        parts.append(_table(["metric", "first", "now", "change", "tolerance", ""],
                            [[d["metric"], _fmt(d["baseline"]), _fmt(d["value"]), f"{100 * d['change']:+.1f} %",
                              f"±{100 * d['tolerance']:.0f} %", "<span class='FAIL'>DRIFT</span>" if d["flagged"] else "ok"]
                             for d in data["drift"]]))
    if data["devices"]:
        parts.append("<h2>Devices</h2>")
        for name, ident in data["devices"].items():
            parts.append(f"<h3>{html.escape(name)}</h3>" + _table(["key", "value"], [[html.escape(k), html.escape(str(v))]
                                                                                     for k, v in ident.items()]))
    parts += _figures(pr)
    parts.append("</body></html>")
    page = pr.folder / "plan.html"
    write_text(page, "\n".join(parts), "--output-dir")
    return page


def _figures(pr: PlanRun) -> list[str]:
    try:
        from . import figures
        from .runsummary import summarize
    except ImportError:  # matplotlib absent: the page has its tables
        return []
    out = []
    for s in pr.steps:
        if not s.mcap or not Path(s.mcap).is_file():
            continue
        try:
            fig = figures.tracking([summarize(s.mcap)])  # streamed: a long step's log in bounded memory
        except Exception:  # an unreadable log gets no figure; its row says what happened
            continue
        out.append(f"<h2>{s.index}. {html.escape(s.step.name)}</h2><img alt='{html.escape(s.step.name)}' "
                   f"src='data:image/png;base64,{base64.b64encode(_png(fig)).decode()}'>")
    return out
