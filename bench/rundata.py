"""A recorded run, as the analysis needs it: telemetry arrays, the profile it ran, the parameters read back.

Everything comes from the MCAP file itself (the profile from its attachment, the parameters from
the ``parameters`` metadata), so a report needs nothing but the file.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from profiles import model
from profiles.model import Profile

from . import mcaplog, schemas
from .columns import TelemetryColumns
from .errors import BenchError
from .metrics import Metrics
from .judge import Verdict, judge, metrics_for_signals
from .scope_data import METADATA as SCOPE_METADATA
from .scope_data import TOPIC as SCOPE_TOPIC
from .scope_data import Capture, from_log, with_hf

TOPICS = {"/events", "/metrics"}  # kept as messages (a few); the telemetry is gathered into columns
TELEMETRY = ("/ema/telemetry", "/load_sim/telemetry", SCOPE_TOPIC)


def logged_plant(parameters: dict[str, float], name: str) -> float:
    """A plant parameter the DSP read back into the log (``gear_ratio``, ``alpha_rad``); its default if
    the log has none (a log from before the parameters were recorded)."""
    from drivers.dsp_params import DspParams

    return parameters.get(name, getattr(DspParams(), name))


@dataclass
class RunData:
    path: Path
    log: mcaplog.RunLog
    ema: dict[str, np.ndarray]
    load: dict[str, np.ndarray]
    profile: Profile
    controller: str
    parameters: dict[str, float]
    capture: Capture | None = None  # the DSP's scope, when the run had one

    @property
    def label(self) -> str:
        return f"{self.profile.name} · {self.controller} · {self.path.stem}"

    @property
    def samples(self) -> int:
        return int(self.ema["t_s"].size)

    @functools.cached_property
    def plots(self):
        """What the report's figures draw of it (bench/plotdata.py), as a streamed run's."""
        from .plotdata import of_columns

        return of_columns(self.ema)

    @property
    def sample_rate_hz(self) -> float:
        t = self.ema["t_s"]
        return 1.0 / float(np.median(np.diff(t))) if t.size > 1 else float("nan")

    gear_ratio = property(lambda self: logged_plant(self.parameters, "gear_ratio"))
    alpha_rad = property(lambda self: logged_plant(self.parameters, "alpha_rad"))

    def metrics(self) -> tuple[Metrics, list[Verdict]]:
        """Recomputed from the logged telemetry, judged against the profile's limits."""
        m = metrics_for_signals(self.profile, self.ema, self.gear_ratio, self.alpha_rad, self.sample_rate_hz)
        m = with_hf(m, self.capture)  # the high-frequency metrics from the scope, as the run computed them
        return m, judge(m, self.profile.limits)


def load_run(path: str | Path, keep_raw: bool = False) -> RunData:
    """The run in ``path``. Its telemetry is streamed into columns (bench/columns.py): memory is the
    columns' 8 bytes a field a sample, not a decoded message a sample. ``log`` keeps the events and
    metrics (everything else too, and the raw messages, with ``keep_raw``), not the telemetry."""
    path = Path(path)
    gather = {topic: TelemetryColumns() for topic in TELEMETRY}
    log = mcaplog.read(path, keep_raw=keep_raw, topics=None if keep_raw else TOPICS, handlers=gather)
    ema = schemas.sample_names(gather["/ema/telemetry"].columns())  # EmaSample's names, whatever the log's age
    if not ema or ema["t_s"].size < 2:
        raise BenchError(f"'{path}' holds no EMA telemetry; was the run refused before it started?")
    run = log.metadata.get("run", {})
    profile = profile_of(log, run.get("profile", ""), path)
    params = {k: float(v) for k, v in log.metadata.get("parameters", {}).items()}
    capture = from_log(log.metadata.get(SCOPE_METADATA, {}), gather[SCOPE_TOPIC].columns())
    return RunData(path, log, ema, gather["/load_sim/telemetry"].columns(), profile, run.get("controller", "?"), params,
                   capture)


def profile_of(log: mcaplog.RunLog, name: str, path: Path) -> Profile:
    """The profile a run ran, from its attachment, with the run's duration."""
    attachment = log.attachments.get(f"{name}.toml")
    if attachment is None:
        tomls = [a for n, a in log.attachments.items() if n.endswith(".toml") and n != "bench.toml"]
        if not tomls:
            raise BenchError(f"'{path}' has no profile attached; it was not written by bench run")
        attachment = tomls[0]
    where = f"{path}:{attachment.name}"
    prof = model.from_dict(model.parse_toml(bytes(attachment.data), where, BenchError), where)
    duration = float(log.metadata.get("run", {}).get("duration_s", prof.duration_s))
    return prof.with_duration(duration)
