"""SQLite (the standard library) against DuckDB over Parquet for the results store, side by side.

A fleet's history: N runs of 20 metrics each (units, profiles, times). Measures, for each engine, adding
the runs one at a time as a bench does (one transaction per run), then the two questions the history asks:
one unit's runs with their metrics, and one metric's values across all units. DuckDB is measured only if
it is installed (`pip install duckdb`); it is not a dependency.

    python benchmarks/history_store.py [--runs 10000]
"""

from __future__ import annotations

import argparse
import random
import tempfile
import time
from pathlib import Path

METRICS = [f"metric_{i}" for i in range(20)]


def fleet(n: int):
    rng = random.Random(1)
    for i in range(n):
        yield ({"path": f"/runs/{i}.mcap", "sha256": f"{i:064x}", "started": f"2026-{1 + i % 12:02d}-01T00:00:{i % 60:02d}",
                "unit_serial": f"SN-{i % 200}", "profile": ("step", "chirp", "triangle")[i % 3], "passed": i % 7 != 0},
               {m: rng.random() for m in METRICS})


def sqlite_store(folder: Path, n: int) -> dict[str, float]:
    from bench.history import RunRecord, Store

    store = Store(folder / "h.sqlite")
    t0 = time.perf_counter()
    for values, metrics in fleet(n):
        store.add(RunRecord(values, metrics))
    t1 = time.perf_counter()
    unit = store.runs(unit="SN-7")
    t2 = time.perf_counter()
    rows = store.db.execute("SELECT r.unit_serial, m.value FROM metrics m JOIN runs r ON r.id = m.run_id"
                            " WHERE m.name = 'metric_3'").fetchall()
    t3 = time.perf_counter()
    store.close()
    assert len(unit) == n // 200 and len(rows) == n
    return {"add one run": (t1 - t0) / n, "one unit's runs": t2 - t1, "one metric, all units": t3 - t2}


def duckdb_store(folder: Path, n: int) -> dict[str, float] | None:
    try:
        import duckdb
    except ImportError:
        return None
    db = duckdb.connect(str(folder / "h.duckdb"))
    db.execute("CREATE TABLE runs (id INTEGER, path TEXT, sha256 TEXT, started TEXT, unit_serial TEXT, profile TEXT,"
               " passed BOOLEAN)")
    db.execute("CREATE TABLE metrics (run_id INTEGER, name TEXT, value DOUBLE)")
    t0 = time.perf_counter()
    for i, (values, metrics) in enumerate(fleet(n)):
        db.execute("BEGIN")
        db.execute("INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?, ?)", [i] + [values[k] for k in
                   ("path", "sha256", "started", "unit_serial", "profile", "passed")])
        db.executemany("INSERT INTO metrics VALUES (?, ?, ?)", [(i, k, v) for k, v in metrics.items()])
        db.execute("COMMIT")
    t1 = time.perf_counter()
    unit = db.execute("SELECT r.*, m.name, m.value FROM runs r JOIN metrics m ON m.run_id = r.id"
                      " WHERE r.unit_serial = 'SN-7' ORDER BY started").fetchall()
    t2 = time.perf_counter()
    rows = db.execute("SELECT r.unit_serial, m.value FROM metrics m JOIN runs r ON r.id = m.run_id"
                      " WHERE m.name = 'metric_3'").fetchall()
    t3 = time.perf_counter()
    db.close()
    assert len(unit) == n // 200 * len(METRICS) and len(rows) == n
    return {"add one run": (t1 - t0) / n, "one unit's runs": t2 - t1, "one metric, all units": t3 - t2}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10_000)
    n = ap.parse_args().runs
    with tempfile.TemporaryDirectory() as tmp:
        a = sqlite_store(Path(tmp), n)
        b = duckdb_store(Path(tmp), n)
    print(f"{n} runs x {len(METRICS)} metrics")
    print(f"{'':24s} {'SQLite':>12s} {'DuckDB':>12s} {'DuckDB/SQLite':>14s}")
    for key in a:
        if b is None:
            print(f"{key:24s} {a[key] * 1e3:10.3f} ms {'not installed':>12s}")
        else:
            print(f"{key:24s} {a[key] * 1e3:10.3f} ms {b[key] * 1e3:10.3f} ms {b[key] / a[key]:14.1f}")


if __name__ == "__main__":
    main()
