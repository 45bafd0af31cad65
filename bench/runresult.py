"""What a run yields: why it ended, its result (samples, metrics, verdicts), and the three forms the
result is told in: the CLI's JSON object, the log's ``result`` metadata and the listeners' RunEnd.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from profiles.model import Profile

from .listener import RunEnd
from .metrics import Metrics
from .judge import Verdict, verdicts_json


class EndCause(str, enum.Enum):
    COMPLETE = "complete"
    SOFT_LIMIT = "soft_limit"
    TELEMETRY_TIMEOUT = "telemetry_timeout"
    DEVICE_FAULT = "device_fault"
    DROPPED_SAMPLES = "dropped_samples"
    OPERATOR = "operator"  # Ctrl-C (SIGINT)
    TERMINATED = "terminated"  # SIGTERM, SIGHUP
    HOST_ERROR = "host_error"  # an exception in the host
    LOG_FAILED = "log_failed"  # the run log could not be written (no space, an I/O error, the writer gone)
    LINK_LOST = "link_lost"  # a transport failed under the run (a port gone, a bus off)
    REFUSED = "refused"  # the envelope check refused the profile: nothing moved


@dataclass
class RunResult:
    profile: Profile
    controller: str
    end_cause: EndCause
    detail: str
    mcap: str
    metrics: Metrics | None
    verdicts: list[Verdict]
    samples: int
    expected_samples: int
    dropped_samples: int
    wall_time_s: float
    readback: dict[str, float] = field(default_factory=dict)
    scope: dict = field(default_factory=dict)  # the capture asked for: what came (scope.Outcome.as_json), or why not

    @property
    def passed(self) -> bool:
        # a run with no metrics (every sample lost) measured nothing: it cannot pass; nor can one whose
        # capture was asked for and did not come whole
        return (self.end_cause == EndCause.COMPLETE and self.metrics is not None
                and all(v.passed is not False for v in self.verdicts) and not self.scope.get("error"))

    def as_json(self) -> dict:
        metrics = self.metrics.as_dict() if self.metrics is not None else {}
        return {
            "profile": self.profile.name, "controller": self.controller, "sim_time_s": self.profile.duration_s,
            "wall_time_s": self.wall_time_s, "metrics": metrics,
            "limits": verdicts_json(self.verdicts),
            "passed": self.passed, "mcap": self.mcap, "end_cause": self.end_cause.value, "detail": self.detail,
            "samples": self.samples, "dropped_samples": self.dropped_samples,
            **({"scope": self.scope} if self.scope else {}),
        }

    def as_metadata(self) -> dict:
        """The log's ``result`` record."""
        return {"end_cause": self.end_cause.value, "detail": self.detail, "passed": self.passed,
                "samples": self.samples, "expected_samples": self.expected_samples,
                "dropped_samples": self.dropped_samples, "wall_time_s": f"{self.wall_time_s:.3f}"}

    def as_end(self) -> RunEnd:
        """What the listeners are told at the end."""
        metrics = self.metrics.as_dict() if self.metrics is not None else {}
        return RunEnd(self.end_cause.value, self.detail, metrics, self.verdicts, self.passed)


def dropped(cause: EndCause, expected: int, received: int, dropped_on_the_way: int) -> int:
    """Samples lost: those the device's counter skipped, and for a whole run those missing at its end."""
    if cause == EndCause.COMPLETE:
        return dropped_on_the_way + max(expected - received - dropped_on_the_way, 0)
    return dropped_on_the_way
