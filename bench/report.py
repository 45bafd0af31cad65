"""``bench report`` and ``bench compare``: metrics recomputed from the log, figures, one self-contained HTML file."""

from __future__ import annotations

import base64
import html
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

from . import derived, figures, outfiles, scope_report
from .analysis import Backlash, FrequencyResponse
from .metrics import Metrics
from .rundata import RunData
from .runsummary import RunSummary
from .judge import Verdict


@dataclass
class Report:
    run: RunSummary | RunData
    metrics: Metrics
    verdicts: list[Verdict]
    figures: dict[str, object] = field(default_factory=dict)  # name -> matplotlib Figure
    backlash: Backlash | None = None
    response: FrequencyResponse | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(v.passed is not False for v in self.verdicts)

    @property
    def bandwidth_hz(self) -> float | None:
        return self.response.bandwidth_hz() if self.response is not None else None


def build_report(run: RunSummary | RunData) -> Report:
    metrics, verdicts = run.metrics()
    rep = Report(run, metrics, verdicts)
    rep.figures = {"tracking": figures.tracking([run]), "error": figures.error([run]),
                   "currents": figures.currents([run]), "phase_plane": figures.phase_plane([run])}
    if run.capture is not None:
        rep.figures["scope"] = scope_report.figure(run.capture, run.controller)
    if isinstance(run, RunSummary) and run.late_samples:
        rep.notes.append(f"{run.late_samples} samples were logged too far out of order to be put back in place"
                         " (bench/ordered.py): the metrics took them where they were logged")
    kind, p = run.profile.reference.kind, run.profile.reference.params
    if kind == "triangle":
        rep.backlash = derived.backlash(run)
        if rep.backlash is not None:
            rep.figures["backlash"] = figures.hysteresis(run, rep.backlash)
    if kind == "chirp":
        rep.response = derived.frequency_response(run)
        rep.figures["bode"] = figures.bode(rep.response, run.label)
        if rep.bandwidth_hz is None:
            rep.notes.append(f"the gain stays above −3 dB up to {p['f1_hz']:g} Hz: the bandwidth is beyond the chirp")
    return rep


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _folder(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise outfiles.cannot(out_dir, err, "--out") from err


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def write_pngs(figures: dict[str, object], out_dir: Path, stem: str) -> tuple[list[Path], list[tuple[str, bytes]]]:
    """Each figure as ``out_dir/stem_name.png``, each whole or absent (bench/outfiles.py); returns the
    paths and (name, PNG bytes) for the page."""
    _folder(out_dir)
    pngs, images = [], []
    for name, fig in figures.items():
        data = _png(fig)
        path = out_dir / f"{stem}_{name}.png"
        outfiles.write_bytes(path, data, "--out")
        pngs.append(path)
        images.append((name, data))
    return pngs, images


def write_report(rep: Report, out_dir: Path) -> tuple[list[Path], Path]:
    stem = rep.run.path.stem
    pngs, images = write_pngs(rep.figures, out_dir, stem)
    page = out_dir / f"{stem}.html"
    outfiles.write_text(page, _html(rep, images), "--out")
    return pngs, page


def _table(headers: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


STYLE = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
         "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
         ".PASS{color:#080;font-weight:bold}.FAIL{color:#c00;font-weight:bold}img{max-width:100%}")


def _verdict_rows(metrics: Metrics, verdicts: list[Verdict]) -> list[list[str]]:
    by = {v.metric: v for v in verdicts}
    rows = []
    for name, value in metrics.as_dict().items():
        v = by.get(name)
        if value is None and v is None:
            continue
        result = "" if v is None or v.passed is None else ("PASS" if v.passed else "FAIL")
        rows.append([name, _fmt(value), html.escape(v.limit.describe()) if v else "", f'<span class="{result}">{result}</span>'])
    return rows


def _html(rep: Report, images: list[tuple[str, bytes]]) -> str:
    run = rep.run
    meta = run.log.metadata
    result = meta.get("result", {})
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(run.label)}</title>"
             f"<style>{STYLE}</style></head><body>",
             f"<h1>{html.escape(run.profile.name)} · {html.escape(run.controller)}</h1>",
             f"<p>{html.escape(run.profile.description)}<br>log: <code>{html.escape(str(run.path))}</code><br>"
             f"end cause: <b>{html.escape(str(run.log.end_cause))}</b> · samples {run.samples}"
             f" · dropped {html.escape(result.get('dropped_samples', '?'))} · verdict "
             f"<span class='{'PASS' if rep.passed else 'FAIL'}'>{'PASS' if rep.passed else 'FAIL'}</span></p>",
             "<h2>Metrics (recomputed from the log)</h2>",
             _table(["metric", "value", "limit", "result"], _verdict_rows(rep.metrics, rep.verdicts))]
    if rep.backlash is not None:
        b = rep.backlash
        parts.append(f"<p>Estimated backlash gap: <b>{b.width_motor_rad * 1e3:.3f} mrad</b> at the motor "
                     f"({b.width_flap_rad * 1e3:.4f} mrad at the flap), from {b.samples_used} samples of the sweeps.</p>")
    if rep.response is not None:
        bw = rep.bandwidth_hz
        parts.append(f"<p>−3 dB bandwidth: <b>{'n/a' if bw is None else f'{bw:.2f} Hz'}</b></p>")
    for note in rep.notes:
        parts.append(f"<p><i>{html.escape(note)}</i></p>")
    if run.capture is not None:
        parts.append(scope_report.section(run.capture, run.controller))
    for name, data in images:
        parts.append(f"<h2>{html.escape(name.replace('_', ' '))}</h2>"
                     f"<img alt='{html.escape(name)}' src='data:image/png;base64,{base64.b64encode(data).decode()}'>")
    parts.append("<h2>Run</h2>")
    for section in ("run", "ema_identity", "load_sim_identity", "result"):
        if section in meta:
            parts.append(f"<h3>{section}</h3>" + _table(["key", "value"], [[html.escape(k), html.escape(v)]
                                                                          for k, v in meta[section].items()]))
    parts.append("</body></html>")
    return "\n".join(parts)


# --- compare

@dataclass
class Comparison:
    runs: list[RunSummary | RunData]
    metrics: list[Metrics]

    def rows(self) -> list[tuple[str, list[float | None], list[float | None]]]:
        """(metric, values per run, deltas from the first run) for every metric any run has."""
        out = []
        dicts = [m.as_dict() for m in self.metrics]
        for name in dicts[0]:
            values = [d[name] for d in dicts]
            if all(v is None for v in values):
                continue
            base = values[0]
            deltas = [None if v is None or base is None else v - base for v in values]
            out.append((name, values, deltas))
        return out


def build_comparison(runs: list[RunSummary | RunData]) -> Comparison:
    return Comparison(runs, [run.metrics()[0] for run in runs])


def write_comparison(cmp: Comparison, out_dir: Path) -> tuple[list[Path], Path]:
    _folder(out_dir)
    figs = {"tracking": figures.tracking(cmp.runs), "error": figures.error(cmp.runs),
            "currents": figures.currents(cmp.runs), "phase_plane": figures.phase_plane(cmp.runs)}
    stem = "compare_" + "_vs_".join(r.path.stem.split("_", 1)[-1] for r in cmp.runs)[:120]
    pngs, images = write_pngs(figs, out_dir, stem)
    headers = ["metric"] + [f"{i}: {r.label}" for i, r in enumerate(cmp.runs)] + \
              [f"Δ {i} − 0" for i in range(1, len(cmp.runs))]
    rows = [[name] + [_fmt(v) for v in values] + [_fmt(d) for d in deltas[1:]] for name, values, deltas in cmp.rows()]
    body = [f"<!doctype html><html><head><meta charset='utf-8'><title>comparison</title><style>{STYLE}</style></head><body>",
            "<h1>Comparison</h1>", _table(headers, rows)]
    for name, data in images:
        body.append(f"<h2>{name.replace('_', ' ')}</h2><img alt='{name}' src='data:image/png;base64,"
                    f"{base64.b64encode(data).decode()}'>")
    body.append("</body></html>")
    page = out_dir / f"{stem}.html"
    outfiles.write_text(page, "\n".join(body), "--out")
    return pngs, page
