"""The DSP's capture buffer, as its firmware keeps it: configuration, trigger, pre-trigger ring, int16 samples.

Fed with the simulation's log at the current-loop rate (one column per period), it keeps every
``decimation``-th period of up to four channels as int16 (the scales of drivers/scope.py), holds the
last ``pretrigger_samples`` in a ring until the trigger fires, then fills ``length_samples -
pretrigger_samples`` more. The protocol side (fields, upload) is sim_backend/virtual_scope.py.
"""

from __future__ import annotations

import math

import numpy as np

from drivers import scope

from .engine import COL

INT16 = (-32768, 32767)


def default_config() -> dict[int, float]:
    """What the DSP holds after boot or a clear: no channel, so no capture."""
    f, codes = scope.field_enum(), scope.channel_codes()
    return {f.CHANNEL_0: scope.NO_CHANNEL, f.CHANNEL_1: scope.NO_CHANNEL, f.CHANNEL_2: scope.NO_CHANNEL,
            f.CHANNEL_3: scope.NO_CHANNEL, f.LENGTH_SAMPLES: 4096, f.PRETRIGGER_SAMPLES: 0, f.DECIMATION: 1,
            f.TRIGGER_KIND: scope.trigger_codes()["start"], f.TRIGGER_CHANNEL: codes["i_q_a"],
            f.TRIGGER_LEVEL: 0.0, f.TRIGGER_TIME_S: 0.0}


def _whole(value: float, lo: int, hi: int) -> bool:
    return value == math.floor(value) and lo <= value <= hi


class Capture:
    def __init__(self) -> None:
        self.config = default_config()
        self.state = "off"
        self._reset_data()

    # --- configuration (idle, safe, fault)
    @property
    def channel_codes(self) -> list[int]:
        f = scope.field_enum()
        slots = (f.CHANNEL_0, f.CHANNEL_1, f.CHANNEL_2, f.CHANNEL_3)
        return [int(self.config[s]) for s in slots if self.config[s] != scope.NO_CHANNEL]

    def acceptable(self, field: int, value: float) -> bool:
        """Would ``field = value`` leave a configuration the DSP can hold? (Each set is checked against
        the others as they are: the host sets the channels last, docs/protocol.md.)"""
        if not math.isfinite(value):
            return False
        f = scope.field_enum()
        trial = {**self.config, field: value}
        n_channels = sum(1 for s in (f.CHANNEL_0, f.CHANNEL_1, f.CHANNEL_2, f.CHANNEL_3)
                         if trial[s] != scope.NO_CHANNEL)
        length, pre = trial[f.LENGTH_SAMPLES], trial[f.PRETRIGGER_SAMPLES]
        if field in (f.CHANNEL_0, f.CHANNEL_1, f.CHANNEL_2, f.CHANNEL_3):
            ok = value == scope.NO_CHANNEL or value in scope.channel_codes().values()
        elif field == f.LENGTH_SAMPLES:
            ok = _whole(value, 1, scope.CAPACITY_WORDS)
        elif field == f.PRETRIGGER_SAMPLES:
            ok = _whole(value, 0, scope.CAPACITY_WORDS)
        elif field == f.DECIMATION:
            ok = _whole(value, 1, scope.MAX_DECIMATION)
        elif field == f.TRIGGER_KIND:
            ok = value in scope.trigger_codes().values()
        elif field == f.TRIGGER_CHANNEL:
            ok = value in scope.channel_codes().values()
        elif field == f.TRIGGER_TIME_S:
            ok = value >= 0
        else:
            ok = field == f.TRIGGER_LEVEL
        return ok and n_channels * length <= scope.CAPACITY_WORDS and pre < length

    def set(self, field: int, value: float) -> None:
        self.config[field] = value
        self._reset_data()
        self.state = "configured" if self.channel_codes else "off"

    def clear(self) -> None:
        self.config = default_config()
        self._reset_data()
        self.state = "off"

    # --- a run
    def arm(self, controller: str, current_loop_hz: float) -> None:
        """ARM: an empty buffer, the trigger armed (a scope with no channel stays off)."""
        self._reset_data()
        codes = self.channel_codes
        if not codes:
            self.state = "off"
            return
        f = scope.field_enum()
        c = self.config
        self.names = [scope.channel_name(code) for code in codes]
        self.scales = [scope.scale_of(name, controller) for name in self.names]
        self.current_loop_hz = float(current_loop_hz)
        self.length, self.pretrigger = int(c[f.LENGTH_SAMPLES]), int(c[f.PRETRIGGER_SAMPLES])
        self.decimation = int(c[f.DECIMATION])
        self.trigger_kind = int(c[f.TRIGGER_KIND])
        kinds = scope.trigger_codes()
        self._kind = {v: k for k, v in kinds.items()}[self.trigger_kind]
        self._trigger_col = COL[scope.channel_name(int(c[f.TRIGGER_CHANNEL]))]
        self._level, self._time_s = float(c[f.TRIGGER_LEVEL]), float(c[f.TRIGGER_TIME_S])
        self._cols = [COL[name] for name in self.names]
        self._ring = np.zeros((self.pretrigger, len(codes)), dtype=np.int16)
        self._post = np.zeros((self.length - self.pretrigger, len(codes)), dtype=np.int16)
        self.state = "armed"

    @property
    def recording(self) -> bool:
        """Armed or triggered: the run loop logs every current-loop period and feeds them here."""
        return self.state in ("armed", "triggered")

    def feed(self, log: np.ndarray, k0: int) -> None:
        """Columns of the current-loop log, the first at period ``k0`` (the run loop calls this in order)."""
        if not self.recording or log.shape[1] == 0:
            return
        first = -k0 % self.decimation
        picked = log[:, first::self.decimation]
        if picked.shape[1] == 0:
            return
        periods = k0 + first + self.decimation * np.arange(picked.shape[1])
        raw = self._quantise(picked)
        start = 0
        if self.state == "armed":
            hit = self._trigger_in(picked)
            before = raw if hit is None else raw[:hit]
            self._hold(before)
            if hit is None:
                self._last = picked[self._trigger_col, -1]
                return
            self._fire(int(periods[hit]))
            start = hit
        self._append(raw[start:])

    def trigger_now(self, period: int) -> None:
        """A fault at current-loop period ``period``: the trigger of a fault capture (the caller feeds
        the fault's sample next; it is the trigger sample)."""
        if self.state == "armed" and self._kind == "fault":
            # the trigger sample is the first sampled period at or after the fault (decimation's grid)
            self._fire(-(-period // self.decimation) * self.decimation)

    def finish(self) -> None:
        """The run is over: a capture whose trigger fired is complete (its post-trigger part maybe cut short)."""
        if self.state == "triggered":
            self.state = "complete"
        elif self.state == "armed":
            self.state = "untriggered"

    # --- what the upload reads
    def samples(self) -> np.ndarray:
        """int16, (samples, channels), in time order: the pre-trigger samples, then the rest."""
        held = min(self._count, self.pretrigger)
        ring = np.roll(self._ring, -(self._count % self.pretrigger), axis=0)[self.pretrigger - held:] if held else \
            self._ring[:0]
        return np.concatenate([ring, self._post[:self._written]])

    @property
    def trigger_index(self) -> int:
        return self._trigger_index

    @property
    def first_period(self) -> int:
        return self._trigger_period - self._trigger_index * self.decimation

    # --- inside
    def _reset_data(self) -> None:
        self._count = 0  # samples that went through the pre-trigger ring
        self._written = 0  # samples after the trigger
        self._trigger_index = scope.NO_TRIGGER_INDEX
        self._trigger_period = 0
        self._last = math.nan  # the trigger channel's previous sample, for an edge
        self._ring = self._post = np.zeros((0, 1), dtype=np.int16)

    def _quantise(self, picked: np.ndarray) -> np.ndarray:
        values = picked[self._cols].T / np.asarray(self.scales)
        return np.clip(np.rint(values), *INT16).astype(np.int16)

    def _trigger_in(self, picked: np.ndarray) -> int | None:
        """Index of the first sample that fires the trigger, or None."""
        kind = self._kind
        if kind == "start":
            return 0
        if kind == "time":
            t = picked[COL["t_s"]]
            hits = np.nonzero(t >= self._time_s - 1e-12)[0]
        elif kind in ("rising", "falling"):
            x = picked[self._trigger_col]
            prev = np.concatenate([[self._last], x[:-1]])
            with np.errstate(invalid="ignore"):
                hits = np.nonzero((prev < self._level) & (x >= self._level) if kind == "rising"
                                  else (prev > self._level) & (x <= self._level))[0]
        else:  # fault: trigger_now
            return None
        return int(hits[0]) if hits.size else None

    def _hold(self, raw: np.ndarray) -> None:
        if self.pretrigger and raw.shape[0]:
            keep = raw[-self.pretrigger:]
            slots = (self._count + raw.shape[0] - keep.shape[0] + np.arange(keep.shape[0])) % self.pretrigger
            self._ring[slots] = keep
        self._count += raw.shape[0]

    def _fire(self, period: int) -> None:
        self._trigger_index = min(self._count, self.pretrigger)
        self._trigger_period = period
        self.state = "triggered"

    def _append(self, raw: np.ndarray) -> None:
        room = self._post.shape[0] - self._written
        n = min(room, raw.shape[0])
        self._post[self._written:self._written + n] = raw[:n]
        self._written += n
        if self._written == self._post.shape[0]:
            self.state = "complete"
