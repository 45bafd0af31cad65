"""``bench sweep report``: what a results table says, per profile and controller.

Each metric's distribution, the pass rate per limit, the sensitivity of each metric to each varied
parameter (Spearman's rank correlation: monotone effects of any shape, robust to outliers), and the
worst points as ``bench sim`` command lines that reproduce them; PNGs and one HTML page in the style
of ``bench report``'s.
"""

from __future__ import annotations

import base64
import html
import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from profiles import model as profile_model

from ..report import STYLE, _fmt, _table, write_pngs
from .errors import StudyError
from .limits import excess, from_table
from .model import is_profile_field, profile_to_dict, with_fields
from .table import metadata

MIN_POINTS_FOR_SENSITIVITY = 5


@dataclass(frozen=True)
class Worst:
    profile: str
    controller: str
    limit: str
    value: float | None
    passed: bool | None
    point_id: str
    command: str


@dataclass
class Group:
    """One profile under one controller."""

    profile: str
    controller: str
    points: int
    errors: int
    passed: int
    limit_rates: dict[str, tuple[float | None, int]]  # limit -> (pass rate among judged points, judged)
    sensitivity: dict[str, dict[str, float | None]]  # metric -> parameter -> Spearman rho
    quantiles: dict[str, tuple[float, float, float]]  # metric -> (5 %, median, 95 %)

    @property
    def pass_rate(self) -> float | None:
        ran = self.points - self.errors
        return self.passed / ran if ran else None


@dataclass
class SweepReport:
    meta: dict[str, str]
    parameters: list[str]
    metrics: list[str]
    groups: list[Group]
    worst: list[Worst]
    point_files: dict[Path, str] = field(default_factory=dict)  # path -> profile TOML of a worst point
    figures: dict[str, object] = field(default_factory=dict)
    points_dir: Path | None = None  # where worst points' profile files go (build() is told)
    values: dict = field(default_factory=dict)  # metric -> (profile, controller) -> values of the points that ran

    def as_json(self) -> dict:
        return {"study": self.meta.get("study_path"), "groups": [
            {"profile": g.profile, "controller": g.controller, "points": g.points, "errors": g.errors,
             "pass_rate": g.pass_rate, "limits": {k: {"pass_rate": r, "judged": n} for k, (r, n) in g.limit_rates.items()},
             "sensitivity": g.sensitivity} for g in self.groups],
            "worst": [w.__dict__ for w in self.worst]}

    def text_lines(self) -> list[str]:
        out = []
        for g in self.groups:
            rate = "n/a" if g.pass_rate is None else f"{100 * g.pass_rate:.1f} %"
            out.append(f"{g.profile} · {g.controller}: {g.points} points, every limit passed in {rate}, {g.errors} errors")
            for name, (r, n) in g.limit_rates.items():
                out.append(f"  {name}: {'n/a' if r is None else f'{100 * r:.1f} %'} of {n}")
        # the console shows the worst failing point per limit; the page lists --worst of them
        firsts = {}
        for w in self.worst:
            if w.passed is not True:
                firsts.setdefault((w.profile, w.controller, w.limit), w)
        if firsts:
            out.append("worst failing point per limit (reproduce with):")
            out.extend(f"  [{w.limit} = {_fmt(w.value)}] {w.command}" for w in firsts.values())
        return out


def _columns(table: pa.Table, prefix: str) -> list[str]:
    return [n[len(prefix):] for n in table.schema.names if n.startswith(prefix)]


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < MIN_POINTS_FOR_SENSITIVITY or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(x[ok], y[ok]).statistic)


def _floats(values: list) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def build(table: pa.Table, n_worst: int, points_dir: Path) -> SweepReport:
    """The report's numbers; a worst point whose profile the study changed gets a profile file in ``points_dir``."""
    meta = metadata(table)
    if table.num_rows == 0:
        raise StudyError(f"{meta.get('study_path', 'the study')}: its table holds no points yet; run the study"
                         f" (or --resume it) first")
    cols = table.to_pydict()
    params = _columns(table, "param.")
    numeric = [p for p in params if pa.types.is_floating(table.schema.field(f"param.{p}").type)]
    metrics = [m for m in _columns(table, "metric.") if any(v is not None for v in cols[f"metric.{m}"])]
    limits = json.loads(meta["profiles"])
    rep = SweepReport(meta, params, metrics, [], [], points_dir=points_dir)
    label = cols["controller"]
    if "baseline" in cols:  # a tune table: each baseline is a group of its own beside the trials
        label = [c if b is None else f"{c} (baseline {b})" for c, b in zip(cols["controller"], cols["baseline"])]
    keys = sorted(set(zip(cols["profile"], label)))
    for prof, ctrl in keys:
        idx = [i for i, (p, c) in enumerate(zip(cols["profile"], label)) if (p, c) == (prof, ctrl)]
        ran = [i for i in idx if cols["error"][i] is None]
        rates = {}
        for lim in limits[prof]["limits"]:
            judged = [cols[f"pass.{lim}"][i] for i in ran if cols[f"pass.{lim}"][i] is not None]
            rates[lim] = (sum(judged) / len(judged) if judged else None, len(judged))
        sens, quant = {}, {}
        for m in metrics:
            y = _floats([cols[f"metric.{m}"][i] for i in ran])
            rep.values.setdefault(m, {})[(prof, ctrl)] = y
            if np.isfinite(y).any():
                quant[m] = tuple(float(q) for q in np.nanpercentile(y, [5, 50, 95]))
            sens[m] = {p: spearman(_floats([cols[f"param.{p}"][i] for i in ran]), y) for p in numeric}
        rep.groups.append(Group(prof, ctrl, len(idx), len(idx) - len(ran), sum(bool(cols["passed"][i]) for i in ran),
                                rates, sens, quant))
        rep.worst.extend(_worst(rep, cols, prof, ctrl, ran, limits[prof]["limits"], n_worst))
        rep.worst.extend(_reproduce(rep, cols, i, "error", None, None, ctrl) for i in idx if cols["error"][i] is not None)
    return rep


def _worst(rep, cols, prof, ctrl, ran, limits, n) -> list[Worst]:
    out = []
    for lim, spec in limits.items():
        scored = [(excess(cols[f"metric.{lim}"][i], from_table(spec)), i) for i in ran if cols[f"metric.{lim}"][i] is not None]
        for _, i in sorted(scored, reverse=True)[:n]:
            out.append(_reproduce(rep, cols, i, lim, cols[f"metric.{lim}"][i], cols[f"pass.{lim}"][i], ctrl))
    return out


def _reproduce(rep: SweepReport, cols: dict, i: int, limit: str, value, passed, group: str) -> Worst:
    """The bench sim line for row i: the fixed values, the point's values, and its profile (a file if changed)."""
    meta = rep.meta
    prof = cols["profile"][i]
    profiles, sources = json.loads(meta["profiles"]), json.loads(meta["profile_sources"])
    point = {p: cols[f"param.{p}"][i] for p in rep.parameters if cols[f"param.{p}"][i] is not None}
    sets = {**json.loads(meta["fixed"]), **{k: v for k, v in point.items() if not is_profile_field(k)}}
    effective = with_fields(profile_model.from_dict(profiles[prof]), {k: v for k, v in point.items() if is_profile_field(k)})
    source = sources[prof]
    try:
        original = profile_model.load(source)
    except (profile_model.ProfileError, OSError):
        original = None
    args = ["bench", "sim"]
    same = original is not None and {**profile_to_dict(original), "duration_s": 0} == \
        {**profile_to_dict(effective), "duration_s": 0}
    if same:
        builtin = Path(source).parent == profile_model.BUILTIN_DIR
        args.append(Path(source).stem if builtin else source)
        if effective.duration_s != original.duration_s:
            args += ["--duration", repr(effective.duration_s)]
    else:
        path = rep.points_dir / f"{cols['point_id'][i].replace('/', '_')}.toml"
        rep.point_files[path] = f"# point {cols['point_id'][i]} of the study\n" + profile_model.to_toml(effective)
        args.append(str(path))
    args += ["--controller", cols["controller"][i]]
    if float(meta["sample_rate_hz"]) != 1000.0:
        args += ["--sample-rate-hz", meta["sample_rate_hz"]]
    for k, v in sets.items():
        args += ["--set", f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}"]
    return Worst(prof, group, limit, value, passed, cols["point_id"][i], shlex.join(args))


def write(rep: SweepReport, out_dir: Path, stem: str) -> tuple[list[Path], Path]:
    from . import plots

    rep.figures = plots.all_figures(rep)
    pngs, images = write_pngs(rep.figures, out_dir, stem)
    from ..outfiles import write_text

    for path, text in rep.point_files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, text, "--out")  # whole or absent
    page = out_dir / f"{stem}.html"
    write_text(page, _html(rep, images), "--out")
    return pngs, page


def _pct(r) -> str:
    return "n/a" if r is None else f"{100 * r:.1f} %"


def _html(rep: SweepReport, images: list[tuple[str, bytes]]) -> str:
    title = Path(rep.meta.get("study_path", "study")).stem
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{STYLE}</style></head><body>", f"<h1>Study {html.escape(title)}</h1>",
             f"<p>{sum(g.points for g in rep.groups)} points · varied: {html.escape(', '.join(rep.parameters) or 'nothing')}"
             f"</p>", "<h2>Pass rate per limit</h2>"]
    limits = list(dict.fromkeys(k for g in rep.groups for k in g.limit_rates))
    rows = [[html.escape(g.profile), html.escape(g.controller), str(g.points), str(g.errors), _pct(g.pass_rate)]
            + [_pct(g.limit_rates[k][0]) if k in g.limit_rates else "" for k in limits] for g in rep.groups]
    parts.append(_table(["profile", "controller", "points", "errors", "all limits"] + limits, rows))
    parts.append("<h2>Metrics: 5 % · median · 95 %</h2>")
    rows = [[html.escape(g.profile), html.escape(g.controller)] + [
        " · ".join(_fmt(q) for q in g.quantiles[m]) if m in g.quantiles else "" for m in rep.metrics] for g in rep.groups]
    parts.append(_table(["profile", "controller"] + rep.metrics, rows))
    parts.append("<h2>Sensitivity (Spearman rank correlation of each metric to each parameter)</h2>")
    for g in rep.groups:
        numeric = list(next(iter(g.sensitivity.values()), {}))
        if not numeric:
            continue
        parts.append(f"<h3>{html.escape(g.profile)} · {html.escape(g.controller)}</h3>")
        parts.append(_table(["metric"] + numeric, [[m] + [_fmt(g.sensitivity[m][p]) for p in numeric]
                                                    for m in rep.metrics if m in g.sensitivity]))
    parts.append("<h2>Worst points</h2>")
    parts.append(_table(["profile", "controller", "limit", "value", "result", "reproduce"], [
        [html.escape(w.profile), html.escape(w.controller), html.escape(w.limit), _fmt(w.value),
         {True: "<span class='PASS'>PASS</span>", False: "<span class='FAIL'>FAIL</span>"}.get(w.passed, ""),
         f"<code>{html.escape(w.command)}</code>"] for w in rep.worst]))
    for name, data in images:
        parts.append(f"<h2>{html.escape(name.replace('_', ' '))}</h2>"
                     f"<img alt='{html.escape(name)}' src='data:image/png;base64,{base64.b64encode(data).decode()}'>")
    parts.append(f"<h2>Study file</h2><pre>{html.escape(rep.meta.get('study', ''))}</pre></body></html>")
    return "\n".join(parts)

