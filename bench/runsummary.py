"""A recorded run summarised for ``bench report`` and ``compare`` in two streaming passes over its log,
in memory bounded whatever the run's length: its metrics (bench/metrics_stream.py) and what its
figures draw (bench/plotdata.py), with the profile, parameters, events and scope capture as
bench/rundata.py reads them.

The first pass counts the samples and finds the run's first and last time and the phase plane's
ranges (a window such as the step's last quarter needs them); the second computes, a chirp's
frequency response too. Neither keeps the telemetry, except for a triangle: its backlash estimate
(bench/derived.py, medians of bins of the whole sweeps) takes the series it needs whole (5 of the
EMA's 17 fields and the load's torque), the one part that still grows with the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import mcaplog
from .analysis import FrequencyResponse
from .columns import TelemetryColumns
from .derived import chirp_of
from .errors import BenchError
from .judge import Verdict, judge
from .metrics import Metrics
from .metrics_stream import MetricsStream, Survey
from .ordered import Ordered
from .plotdata import PhaseRange, Plots
from .rundata import TOPICS, logged_plant, profile_of
from .scope_data import METADATA as SCOPE_METADATA
from .scope_data import TOPIC as SCOPE_TOPIC
from .scope_data import Capture, from_log, with_hf

EMA, LOAD = "/ema/telemetry", "/load_sim/telemetry"
KEPT = {"triangle": ("t_s", "sample_counter", "theta_rad", "theta_s_rad", "theta_s_ref_rad")}  # bench/derived.py's
KEPT_LOAD = {"triangle": ("sample_counter", "torque_meas_nm")}
COMPILED = {EMA, LOAD}  # the compiled decode: 3x faster than message by message, for numba's constant ~60 MB more


@dataclass
class RunSummary:
    path: Path
    log: mcaplog.RunLog
    profile: object
    controller: str
    parameters: dict[str, float]
    capture: Capture | None
    samples: int
    load_samples: int
    plots: Plots
    measured: Metrics
    late_samples: int = 0  # logged too far out of order to be put back in place (bench/ordered.py)
    response: FrequencyResponse | None = None  # a chirp's, measured as the log passed (bench/analysis.py)
    ema: dict[str, np.ndarray] = field(default_factory=dict)  # only what a triangle keeps (KEPT)
    load: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.profile.name} · {self.controller} · {self.path.stem}"

    gear_ratio = property(lambda self: logged_plant(self.parameters, "gear_ratio"))
    alpha_rad = property(lambda self: logged_plant(self.parameters, "alpha_rad"))

    def metrics(self) -> tuple[Metrics, list[Verdict]]:
        """As bench/rundata.py's RunData.metrics: recomputed from the log, judged against the profile's limits."""
        m = with_hf(self.measured, self.capture)
        return m, judge(m, self.profile.limits)


class _Keep:
    """Chosen columns of blocks, kept (a triangle's)."""

    def __init__(self, names):
        self.names, self.parts = names, {n: [] for n in names}

    def add(self, b) -> None:
        for n in self.names:
            self.parts[n].append(np.array(b[n]))

    def columns(self) -> dict[str, np.ndarray]:
        return {n: np.concatenate(p) for n, p in self.parts.items() if p}


def _pass(path: Path, ema_consumers, load_consumers=(), **read) -> tuple[mcaplog.RunLog, Ordered]:
    """One pass over the file: the EMA's blocks (and the load simulator's, if anything consumes them; else
    its messages are only counted) in counter order to each consumer."""
    def each(consumers):
        return lambda b: [c(b) for c in consumers]

    ema = Ordered(each(ema_consumers))
    streams = {EMA: ema}
    if load_consumers:
        streams[LOAD] = Ordered(each(load_consumers))
    log = mcaplog.read(path, blocks={t: s.add for t, s in streams.items()}, columns=COMPILED & streams.keys(), **read)
    for stream in streams.values():
        stream.finish()
    return log, ema


def summarize(path: str | Path) -> RunSummary:
    """The run in ``path``, summarised in two passes (see the module's docstring)."""
    path = Path(path)
    survey = Survey()
    phase = PhaseRange(uniform=False)  # only a grid's bounds: numpy's other formula differs by a rounding
    scope = TelemetryColumns()
    log, _ = _pass(path, [survey.add, phase.add], topics=TOPICS, handlers={SCOPE_TOPIC: scope})
    phase.finish()
    if survey.n < 2:
        raise BenchError(f"'{path}' holds no EMA telemetry; was the run refused before it started?")
    run = log.metadata.get("run", {})
    profile = profile_of(log, run.get("profile", ""), path)
    params = {k: float(v) for k, v in log.metadata.get("parameters", {}).items()}
    kind = profile.reference.kind
    # the second pass's consumers; the first pass's log keeps the events, metadata and attachments
    metrics = MetricsStream(survey, kind, profile.reference.params, params.get("gear_ratio", 30.0),
                            params.get("alpha_rad", 0.02))
    plots = Plots(survey.n, survey.uniform, (*phase.e.extent(), *phase.de.extent()))
    keep, keep_load = _Keep(KEPT.get(kind, ())), _Keep(KEPT_LOAD.get(kind, ()))
    consumers = [metrics.add, plots.add, keep.add]
    chirp = chirp_of(profile) if kind == "chirp" else None
    if chirp is not None:
        consumers.append(lambda b: chirp.add(b["t_s"], b["theta_s_rad"], b["theta_s_ref_rad"]))
    _, second = _pass(path, consumers, [keep_load.add] if keep_load.names else (), topics=set())
    capture = from_log(log.metadata.get(SCOPE_METADATA, {}), scope.columns())
    return RunSummary(path, log, profile, run.get("controller", "?"), params, capture, survey.n,
                      log.counts[LOAD],
                      plots.finish(), metrics.result(), second.late,
                      chirp.result(survey.t_first, survey.t_last) if chirp is not None else None,
                      keep.columns(), keep_load.columns())
