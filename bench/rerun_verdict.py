"""The verdict panel's text and the events' severity: what a run is, how it is going, how it ended.

Markdown for Rerun's text document view: the run's identity (profile, controller, unit, the
parameters that differ from the defaults), then either the live status or, at the end, the
metrics against the profile's limits with PASS/FAIL and the end cause.
"""

from __future__ import annotations

import math

from .listener import RunEnd
from .rerun_view import RunInfo


def identity(info: RunInfo) -> str:
    prof = info.profile
    rows = [f"**{prof.name}** · {info.controller} · {prof.duration_s:g} s", "", f"{prof.description}", ""]
    facts = [("unit", info.unit), ("EMA", info.device), ("operator", info.operator), ("backend", info.backend),
             ("source", info.source or "live")]
    rows.append(" · ".join(f"{k}: {v}" for k, v in facts if v))
    rows.append("")
    rows.append(f"soft limits (abort): \\|θs\\| ≤ {info.travel_rad:g} rad, \\|i_q\\| ≤ {info.current_a:g} A,"
                f" \\|load torque\\| ≤ {info.load_torque_nm:g} N·m")
    rows.append("")
    if info.changed:
        rows.append("parameters changed from the defaults: " + ", ".join(
            f"`{name}` = {_num(v)} (default {_num(d)})" for name, (v, d) in sorted(info.changed.items())))
    else:
        rows.append("parameters: all at their defaults")
    return "\n".join(rows)


def status(info: RunInfo, t_s: float, peak_iq_a: float, max_error_rad: float) -> str:
    return "\n".join([
        identity(info), "", f"### RUNNING · t = {t_s:.2f} s of {info.profile.duration_s:g} s", "",
        f"so far: peak |i_q| {peak_iq_a:.2f} A · max |e| {max_error_rad:.4g} rad",
        "", "limits: " + (", ".join(f"`{m}` {lim.describe()}" for m, lim in info.profile.limits.items()) or "none"),
    ])


def verdict(info: RunInfo, end: RunEnd) -> str:
    if end.end_cause != "complete":
        head = f"### ABORTED · {end.end_cause}"
    else:
        head = "### PASSED" if end.passed else "### FAILED"
    rows = [identity(info), "", head, "", f"end cause: **{end.end_cause}** ({end.detail})", ""]
    if end.verdicts:
        rows += ["| metric | value | limit | verdict |", "|---|---:|---|---|"]
        for v in end.verdicts:
            mark = "n/a" if v.passed is None else ("PASS" if v.passed else "**FAIL**")
            limit = v.limit.describe().replace("|", "\\|")  # |x| would split the table's cell
            rows.append(f"| {v.metric} | {_num(v.value)} | {limit} | {mark} |")
    elif end.metrics:
        rows.append("no limits declared by the profile")
    else:
        rows.append("no metrics: the run ended before enough samples arrived")
    others = [(k, v) for k, v in end.metrics.items() if v is not None and k not in {x.metric for x in end.verdicts}]
    if others:
        rows += ["", "other metrics: " + ", ".join(f"{k} {_num(v)}" for k, v in others)]
    return "\n".join(rows)


def failures(end: RunEnd) -> list[tuple[str, str]]:
    """(level, text) of the events the end adds: each failed limit, the overall verdict."""
    out = [("WARN", f"limit failed: {v.metric} = {_num(v.value)}, expected {v.limit.describe()}")
           for v in end.verdicts if v.passed is False]
    if end.end_cause != "complete":
        out.append(("ERROR", f"run ABORTED: {end.end_cause} ({end.detail})"))
    else:
        out.append(("INFO", "run PASSED") if end.passed else ("WARN", "run FAILED its limits"))
    return out


ERROR_KINDS = {"fault", "refused", "exception", "not_safe", "abort_failed"}
WARN_KINDS = {"envelope_forced", "transport"}


def level(source: str, kind: str, detail: str) -> str:
    """An event's severity: device faults and aborts for a reason other than the profile's end are
    errors, an operator's stop and transport trouble warnings, state changes information."""
    if kind in ERROR_KINDS:
        return "ERROR"
    if kind in WARN_KINDS:
        return "WARN"
    if kind == "end":
        return "INFO" if detail.startswith("complete") else ("WARN" if detail.startswith(("operator", "terminated")) else "ERROR")
    if kind == "abort":
        return "INFO" if "end_of_profile" in detail else "WARN"
    if kind == "state" and (detail.startswith("faulted") or "-> fault" in detail):
        return "ERROR"
    if kind == "state" and source == "host" and detail.startswith("stopping") and detail != "stopping (complete)":
        return "WARN"
    return "INFO"


def event_text(kind: str, detail: str, state: str) -> str:
    """One line for an event as the recorder holds it: a host state with its reason ("stopping
    (soft_limit)"), the end with its detail ("complete (2000 samples)"), or the detail."""
    if state and detail:
        return f"{detail} ({state})" if kind == "end" else f"{state} ({detail})"
    return detail or state


def _num(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, str):
        return v
    return f"{v:.4g}"
