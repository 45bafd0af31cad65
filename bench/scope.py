"""The scope of a run, host side: the ``[scope]`` table or ``--scope SPEC`` checked, the capture configured
before ARM, and after the run uploaded block by block, a block lost on the way asked for again.

A capture that cannot be uploaded whole is reported (an event in the log, the run's ``scope.error``,
and the run does not pass), never handed on short.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers import scope
from drivers.errors import DeviceError, DriverError, ProtocolError
from drivers.scope_client import ScopeClient
from drivers.scope_transfer import BlockTransferError
from profiles.model import SCOPE_KEYS, Profile

from .errors import BenchError
from .scope_data import Capture

ATTEMPTS = 3  # requests per block before the upload is reported failed
BLOCK_TIMEOUT_S = 3.0  # one block (at most 4 kB) takes well under 0.1 s on any medium we run on; a loaded host longer


@dataclass(frozen=True)
class ScopeSpec:
    channels: tuple[str, ...]
    length_samples: int
    pretrigger_samples: int = 0
    decimation: int = 1
    trigger: str = "start"
    trigger_channel: str = "i_q_a"
    trigger_level: float = 0.0
    trigger_time_s: float = 0.0
    controller: str | None = None  # the run's: its two terms are named as frame D names them (s1_rad, ...)

    def describe(self) -> str:
        from .schemas import logged_name

        named = [logged_name(c, self.controller) for c in self.channels]
        trigger_channel = logged_name(self.trigger_channel, self.controller)
        what = {"start": "on START", "fault": "on a fault", "time": f"at t = {self.trigger_time_s:g} s",
                "rising": f"{trigger_channel} rising through {self.trigger_level:g}",
                "falling": f"{trigger_channel} falling through {self.trigger_level:g}"}[self.trigger]
        return (f"{'+'.join(named)}, {self.length_samples} samples ({self.pretrigger_samples} before the"
                f" trigger) every {self.decimation} current-loop period(s), trigger {what}")


def parse_option(text: str) -> dict:
    """``--scope channels=i_q_a+u_q_v,length_samples=4096,trigger=fault,pretrigger_samples=2048`` as the
    ``[scope]`` table it stands for (profiles.model checks the table's keys and types)."""
    table: dict = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in SCOPE_KEYS:
            raise BenchError(f"--scope expects KEY=VALUE items separated by commas, keys {', '.join(SCOPE_KEYS)},"
                             f" but got '{item}'")
        kind = SCOPE_KEYS[key]
        try:
            table[key] = ([c.strip() for c in value.split("+")] if kind is list else
                          int(value) if kind is int else float(value) if kind is float else value.strip())
        except ValueError:
            raise BenchError(f"--scope {key} expects {'a whole number' if kind is int else 'a number'},"
                             f" but got '{value}'") from None
    if not table:
        raise BenchError("--scope needs at least channels=..., e.g. --scope channels=i_q_a+u_q_v")
    return table


def spec_of(profile: Profile, controller: str | None = None) -> ScopeSpec | None:
    """The profile's scope, checked against what the DSP can hold; None when it asks for none. The controller's
    two terms may be named as the DBC's scope table does (ctrl_a, ctrl_b) or as frame D and the log name them
    for ``controller`` (default: the profile's), e.g. s1_rad for the CNFTSMC."""
    table = profile.scope
    if not table:
        return None
    from .schemas import TERMS, term_names

    controller = controller or profile.controller
    where = f"{profile.source or profile.name}: [scope]"
    codes = scope.channel_codes()
    generic = dict(zip(term_names(controller), TERMS))  # s1_rad -> ctrl_a, for this controller
    names = [*codes, *(n for n in generic if n not in codes)]
    raw = tuple(table.get("channels", ()))
    if not 1 <= len(raw) <= scope.MAX_CHANNELS:
        raise BenchError(f"{where} channels: expected 1 to {scope.MAX_CHANNELS} channels, but got {len(raw)}")
    for name in (*raw, table.get("trigger_channel", raw[0])):
        if name not in names:
            raise BenchError(f"{where}: expected a channel among {', '.join(names)} (controller {controller}),"
                             f" but got '{name}'")
    channels = tuple(generic.get(c, c) for c in raw)
    if len(set(channels)) != len(channels):
        raise BenchError(f"{where} channels: a channel is named twice: {', '.join(channels)}")
    room = scope.CAPACITY_WORDS // len(channels)
    length = table.get("length_samples", room)
    if not 1 <= length <= room:
        raise BenchError(f"{where} length_samples: {len(channels)} channel(s) of int16 fit {room} samples in the"
                         f" DSP's {scope.CAPACITY_WORDS}-word buffer, but got {length}")
    pre = table.get("pretrigger_samples", 0)
    if not 0 <= pre < length:
        raise BenchError(f"{where} pretrigger_samples: expected 0 to {length - 1} (below length_samples), but got {pre}")
    decimation = table.get("decimation", 1)
    if not 1 <= decimation <= scope.MAX_DECIMATION:
        raise BenchError(f"{where} decimation: expected 1 to {scope.MAX_DECIMATION}, but got {decimation}")
    trigger = table.get("trigger", "start")
    if trigger not in scope.trigger_codes():
        raise BenchError(f"{where} trigger: expected one of {', '.join(scope.trigger_codes())}, but got '{trigger}'")
    needs = {"time": ("trigger_time_s",), "rising": ("trigger_level",), "falling": ("trigger_level",)}.get(trigger, ())
    for key in needs:
        if key not in table:
            raise BenchError(f"{where}: trigger '{trigger}' needs {key}")
    time_s = table.get("trigger_time_s", 0.0)
    if trigger == "time" and not 0 <= time_s < profile.duration_s:
        raise BenchError(f"{where} trigger_time_s: expected a time from 0 to the run's {profile.duration_s:g} s,"
                         f" but got {time_s!r}")
    trigger_channel = table.get("trigger_channel", raw[0])
    return ScopeSpec(channels, length, pre, decimation, trigger, generic.get(trigger_channel, trigger_channel),
                     float(table.get("trigger_level", 0.0)), float(time_s), controller)


def fields(spec: ScopeSpec) -> list[tuple[int, float]]:
    """The SCOPE_SET sequence of a spec, in the order docs/protocol.md gives: channels off first (so that
    no intermediate state exceeds the buffer), then length, pre-trigger, decimation, trigger, channels."""
    f, codes = scope.field_enum(), scope.channel_codes()
    slots = (f.CHANNEL_0, f.CHANNEL_1, f.CHANNEL_2, f.CHANNEL_3)
    seq = [(slot, float(scope.NO_CHANNEL)) for slot in slots]
    seq += [(f.LENGTH_SAMPLES, float(spec.length_samples)), (f.PRETRIGGER_SAMPLES, float(spec.pretrigger_samples)),
            (f.DECIMATION, float(spec.decimation)), (f.TRIGGER_KIND, float(scope.trigger_codes()[spec.trigger])),
            (f.TRIGGER_CHANNEL, float(codes[spec.trigger_channel])), (f.TRIGGER_LEVEL, spec.trigger_level),
            (f.TRIGGER_TIME_S, spec.trigger_time_s)]
    seq += [(slot, float(codes[name])) for slot, name in zip(slots, spec.channels)]
    return seq


@dataclass(frozen=True)
class Outcome:
    capture: Capture | None
    error: str | None
    attempts: int

    def as_json(self, controller: str | None = None) -> dict:
        """For the run's JSON: the channels as the log names them for ``controller`` (s1_rad, ...)."""
        if self.capture is None:
            return {"error": self.error, "attempts": self.attempts}
        from .schemas import logged_name

        c = self.capture
        return {"channels": [logged_name(n, controller) for n in c.channels], "samples": c.samples, "sample_rate_hz": c.sample_rate_hz,
                "trigger": c.trigger, "trigger_t_s": c.trigger_t_s, "attempts": self.attempts, "error": None}


class Session:
    """The scope for one run: configured (or cleared) before ARM, collected after the devices are safe."""

    def __init__(self, link, spec: ScopeSpec | None, *, timeout_s: float = 0.5, event=lambda kind, detail: None):
        """``event(kind, detail)``: the runner's host events (a retried block, a failed upload)."""
        self.spec = spec
        self.event = event
        self.client = ScopeClient(link, timeout_s=timeout_s)

    def configure(self) -> None:
        """The spec's fields, or a clear (no capture left over from another run); a refusal is a DriverError."""
        if self.spec is None:
            self.client.clear()
        else:
            self.client.configure(fields(self.spec))

    def collect(self) -> Outcome:
        """Every block of the capture, each asked for up to ATTEMPTS times; an Outcome with an error when not whole."""
        attempts = 0
        try:
            status = self.client.status()
            if status.state == "untriggered":
                return Outcome(None, f"the scope's trigger never fired ({self.spec.describe()})", attempts)
            if status.state != "complete":
                return Outcome(None, f"the scope holds no capture (state {status.state})", attempts)
            blocks = []
            for index in range(status.blocks):
                block, tries = self._block(index, status.blocks)
                attempts += tries
                blocks.append(block)
            return Outcome(_assemble(blocks, status.samples, attempts), None, attempts)
        except _Lost as err:
            return Outcome(None, str(err), attempts + err.attempts)
        except DriverError as err:
            return Outcome(None, f"scope upload failed: {err}", attempts)

    def _block(self, index: int, count: int):
        last = ""
        for attempt in range(1, ATTEMPTS + 1):
            try:
                return self.client.upload_block(index, BLOCK_TIMEOUT_S), attempt
            except (BlockTransferError, ProtocolError, DeviceError) as err:
                last = str(err)
                self.event("scope_retry", f"block {index + 1} of {count}, attempt {attempt}: {last}")
        raise _Lost(f"scope block {index + 1} of {count} not received whole in {ATTEMPTS} attempts: {last}", ATTEMPTS)

    def close(self) -> None:
        self.client.close()


class _Lost(DriverError):
    def __init__(self, message: str, attempts: int):
        super().__init__(message)
        self.attempts = attempts


def _assemble(blocks, samples: int, attempts: int) -> Capture:
    """The blocks as one capture, after checking that they are one capture, in order and complete."""
    first = blocks[0][0]
    parts, expected_first = [], 0
    for header, data in blocks:
        same = (header.samples, header.n_channels, header.channels, header.scales, header.first_period,
                header.trigger_index, header.decimation, header.block_count)
        if same != (first.samples, first.n_channels, first.channels, first.scales, first.first_period,
                    first.trigger_index, first.decimation, first.block_count):
            raise ProtocolError(f"scope block {header.block_index} belongs to another capture than block 0")
        if header.first_sample != expected_first:
            raise ProtocolError(f"scope block {header.block_index} starts at sample {header.first_sample},"
                                f" expected {expected_first}")
        parts.append(np.frombuffer(data, dtype="<i2").reshape(header.block_samples, header.n_channels))
        expected_first += header.block_samples
    if expected_first != first.samples or first.samples != samples:
        raise ProtocolError(f"the scope's blocks hold {expected_first} samples, but the capture has {samples}")
    n = first.n_channels
    kinds = {code: name for name, code in scope.trigger_codes().items()}
    return Capture(tuple(scope.channel_name(c) for c in first.channels[:n]), tuple(first.scales[:n]),
                   np.concatenate(parts).astype(np.int16), first.current_loop_hz / first.decimation,
                   first.first_period / first.current_loop_hz, kinds.get(first.trigger_kind, str(first.trigger_kind)),
                   first.trigger_index, first.decimation, attempts)
