"""The results store: every run and plan run indexed in one SQLite file in the output folder.

One row per run (its log's path and SHA-256, unit, time, profile, controller, verdict, end cause), one row
per metric of it (the log's metrics recomputed, plus what the analysis derives: backlash width,
bandwidth), one row per plan run. SQLite through the standard library: one file, no server, safe for
several readers and one writer at a time (docs/HISTORY.md has the measurement behind the choice).
A log is indexed from the file alone, so runs made before the store existed are indexed the same way.
"""

from __future__ import annotations

import datetime
import hashlib
import math
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

from .errors import BenchError

STORE_NAME = "history.sqlite"
SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL UNIQUE,
    started TEXT,
    unit_serial TEXT, part_number TEXT, batch TEXT,
    plan TEXT, plan_run TEXT, step TEXT,
    profile TEXT, controller TEXT, backend TEXT,
    end_cause TEXT, passed INTEGER,
    software_version TEXT, operator TEXT
);
CREATE INDEX IF NOT EXISTS runs_unit ON runs (unit_serial, started);
CREATE INDEX IF NOT EXISTS runs_profile ON runs (profile, started);
CREATE TABLE IF NOT EXISTS metrics (
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    value REAL,
    PRIMARY KEY (run_id, name)
);
CREATE TABLE IF NOT EXISTS plan_runs (
    id TEXT PRIMARY KEY,
    plan TEXT, unit_serial TEXT, part_number TEXT, batch TEXT,
    started TEXT, finished TEXT, passed INTEGER, stopped_at TEXT, folder TEXT, operator TEXT
);
"""
RUN_COLUMNS = ("path", "sha256", "started", "unit_serial", "part_number", "batch", "plan", "plan_run", "step",
               "profile", "controller", "backend", "end_cause", "passed", "software_version", "operator")


@dataclass
class RunRecord:
    values: dict[str, object]
    metrics: dict[str, float | None] = field(default_factory=dict)


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# Profiles whose record needs the telemetry itself: what bench/derived.py measures from it.
DERIVING_KINDS = ("triangle", "chirp")


def record_of(path: str | Path, measured: tuple[dict, bool] | None = None) -> RunRecord:
    """What the store keeps of one log, read from the log alone.

    ``measured``: the metrics and verdict the runner has just computed from the same telemetry, so that
    indexing a run as it ends reads only the log's metadata (a 60 s log's telemetry takes 0.5 s to read
    again); a triangle or a chirp is still read (streamed, bench/runsummary.py), for the backlash width or
    the bandwidth.
    """
    from .mcaplog import read
    from .rundata import profile_of

    def summarize(path):  # streamed: a long log indexed in bounded memory; imported only for the runs that need it
        from .runsummary import summarize

        return summarize(path)

    path = Path(path).resolve()
    if measured is None:
        run = summarize(path)
        log, profile, controller = run.log, run.profile, run.controller
        metrics, verdicts = run.metrics()
        numbers = metrics.as_dict()
        passed = all(v.passed is not False for v in verdicts)
    else:
        log = read(path, topics={"/events"})
        profile = profile_of(log, log.metadata.get("run", {}).get("profile", ""), path)
        controller = log.metadata.get("run", {}).get("controller", "?")
        numbers, passed = measured
        run = summarize(path) if profile.reference.kind in DERIVING_KINDS else None
    meta = log.metadata
    info, unit = meta.get("run", {}), meta.get("unit", {})
    values = {
        "path": str(path), "sha256": sha256(path), "started": info.get("started"),
        # a run made outside a plan names no unit: the EMA's own serial number stands for it
        "unit_serial": unit.get("serial") or meta.get("ema_identity", {}).get("serial_number"),
        "part_number": unit.get("part_number"), "batch": unit.get("batch"),
        "plan": unit.get("plan"), "plan_run": unit.get("plan_run"), "step": unit.get("step"),
        "profile": profile.name, "controller": controller, "backend": info.get("backend"),
        "end_cause": log.end_cause, "passed": None if log.end_cause != "complete" else int(passed),
        "software_version": info.get("software_version"), "operator": info.get("operator"),
    }
    numbers = {k: v for k, v in numbers.items() if v is not None}
    if run is not None:
        from .derived import derived_metrics  # numpy's analyses (a step's index at a run's end needs none)

        numbers.update(derived_metrics(run))
    return RunRecord(values, numbers)


class Store:
    """The SQLite file; a context manager. Writes are transactions: a crash leaves the file whole."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path, timeout=10.0)
            self.db.execute("PRAGMA foreign_keys = ON")
            self.db.executescript(SCHEMA)
        except (OSError, sqlite3.Error) as err:
            raise BenchError(f"cannot open the results store '{self.path}': {err}") from err

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    def add(self, record: RunRecord) -> bool:
        """Index one run; False if a log with the same content is there already."""
        v = record.values
        try:
            with self.db:
                cur = self.db.execute(
                    f"INSERT OR IGNORE INTO runs ({', '.join(RUN_COLUMNS)}) VALUES ({', '.join('?' * len(RUN_COLUMNS))})",
                    [v.get(c) for c in RUN_COLUMNS])
                if cur.rowcount == 0:
                    return False
                self.db.executemany("INSERT INTO metrics (run_id, name, value) VALUES (?, ?, ?)",
                                    [(cur.lastrowid, k, _number(x)) for k, x in record.metrics.items()])
        except sqlite3.Error as err:
            raise BenchError(f"cannot write the results store '{self.path}': {err}") from err
        return True

    def add_plan_run(self, values: dict[str, object]) -> None:
        cols = ("id", "plan", "unit_serial", "part_number", "batch", "started", "finished", "passed", "stopped_at",
                "folder", "operator")
        try:
            with self.db:
                self.db.execute(f"INSERT OR REPLACE INTO plan_runs ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                [values.get(c) for c in cols])
        except sqlite3.Error as err:
            raise BenchError(f"cannot write the results store '{self.path}': {err}") from err

    def runs(self, unit: str | None = None, profile: str | None = None, since: str | None = None,
             plan_run: str | None = None) -> list[dict]:
        """Runs (oldest first) with their metrics as a dict, filtered."""
        where, args = [], []
        for column, value in (("unit_serial", unit), ("profile", profile), ("plan_run", plan_run)):
            if value is not None:
                where.append(f"{column} = ?")
                args.append(value)
        if since is not None:
            where.append("started >= ?")
            args.append(since)
        sql = f"SELECT id, {', '.join(RUN_COLUMNS)} FROM runs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        rows = self.db.execute(sql + " ORDER BY started, id", args).fetchall()
        out = []
        for row in rows:
            rec = dict(zip(("id",) + RUN_COLUMNS, row))
            rec["metrics"] = dict(self.db.execute("SELECT name, value FROM metrics WHERE run_id = ?", (rec["id"],)))
            out.append(rec)
        return out

    def plan_runs(self, unit: str | None = None) -> list[dict]:
        sql, args = "SELECT * FROM plan_runs", []
        if unit is not None:
            sql, args = sql + " WHERE unit_serial = ?", [unit]
        cur = self.db.execute(sql + " ORDER BY started", args)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row)) for row in cur.fetchall()]


def _number(x) -> float | None:
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else float(x)


def store_path(output_dir: str | Path) -> Path:
    return Path(output_dir) / STORE_NAME


def index_folder(folder: str | Path, store: Store) -> tuple[int, int, list[str]]:
    """Index every MCAP log under ``folder``: (added, already there, 'path: reason' of logs that could not be)."""
    added = known = 0
    problems = []
    for path in sorted(Path(folder).rglob("*.mcap")):
        try:
            rec = record_of(path)
        except Exception as err:  # one unreadable log must not stop the indexing of the others
            problems.append(f"{path}: {str(err).splitlines()[0] if str(err) else type(err).__name__}")
            continue
        if store.add(rec):
            added += 1
        else:
            known += 1
    return added, known, problems


# --- drift from a unit's own first acceptance

@dataclass(frozen=True)
class Drift:
    unit: str
    path: str  # the run whose value drifted
    metric: str
    baseline: float
    value: float
    tolerance: float  # relative

    @property
    def change(self) -> float:
        return (self.value - self.baseline) / abs(self.baseline) if self.baseline else math.inf

    @property
    def flagged(self) -> bool:
        return abs(self.change) > self.tolerance


def drifts(runs: list[dict], tolerances: dict[str, float]) -> list[Drift]:
    """For each run's metric with a tolerance: its change from the same unit's first value of that metric
    (the first acceptance: the earliest complete run that measured it)."""
    first: dict[tuple[str, str], float] = {}
    out = []
    for run in runs:
        if run["end_cause"] != "complete" or not run["unit_serial"]:
            continue
        for metric, tol in tolerances.items():
            value = run["metrics"].get(metric)
            if value is None:
                continue
            key = (run["unit_serial"], metric)
            if key not in first:
                first[key] = value
                continue
            out.append(Drift(run["unit_serial"], run["path"], metric, first[key], value, tol))
    return out


def parse_since(text: str) -> str:
    """A date or date-time (ISO 8601) as the store's timestamps compare: one line if it is not one."""
    try:
        when = datetime.datetime.fromisoformat(text)
    except ValueError as err:
        raise BenchError(f"expected a date like 2026-12-01 or 2026-12-01T08:00, but got '{text}'") from err
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return when.astimezone(datetime.timezone.utc).isoformat(timespec="milliseconds")
