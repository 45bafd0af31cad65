"""The results table: one Parquet file per study, written as points finish, completed by ``--resume``.

Finished points go to small part files beside the table (``TABLE.parquet.parts/``), each one complete
and renamed into place, so a study killed at any moment keeps every part it wrote; closing the study
merges the parts into ``TABLE.parquet``. The schema metadata holds the study file and its digest, so
a resume refuses a table written by a different study, and a report knows the fixed values.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..metrics import Metrics
from .errors import StudyError
from .model import Study, profile_to_dict

FLUSH_S = 2.0  # at most this much finished work is only in memory
META_PREFIX = "ema_bench."

_BASE = [("point_id", pa.string()), ("sample", pa.int64()), ("profile", pa.string()), ("controller", pa.string()),
         ("seed", pa.int64()), ("version", pa.string()), ("worker", pa.string()), ("error", pa.string()),
         ("passed", pa.bool_()), ("wall_time_s", pa.float64()), ("sim_time_s", pa.float64()),
         ("finished_ns", pa.int64())]


def schema_for(study: Study, kind: str, extra: list[tuple[str, pa.DataType]] = (),
               more_params: dict[str, object] | None = None) -> pa.Schema:
    """The table's columns; ``more_params``: values set by some rows only (a tune baseline's), by name."""
    fields = list(_BASE) + list(extra)
    fields += [(f"param.{s.name}", pa.string() if s.is_text else pa.float64()) for s in study.parameters]
    names = {s.name for s in study.parameters}
    fields += [(f"param.{k}", pa.string() if isinstance(v, str) else pa.float64())
               for k, v in (more_params or {}).items() if k not in names]
    fields += [(f"metric.{f.name}", pa.float64()) for f in dataclasses.fields(Metrics)]
    limits = dict.fromkeys(m for p in study.profiles.values() for m in p.limits)
    fields += [(f"pass.{m}", pa.bool_()) for m in limits]
    meta = {"kind": kind, "study": study.source_text, "study_path": str(study.path), "digest": study.digest,
            "fixed": json.dumps(study.fixed), "sample_rate_hz": repr(study.sample_rate_hz),
            "profiles": json.dumps({n: profile_to_dict(p) for n, p in study.profiles.items()}),
            "profile_sources": json.dumps({n: p.source for n, p in study.profiles.items()})}
    return pa.schema(fields, metadata={META_PREFIX + k: v for k, v in meta.items()})


def metadata(table: pa.Table | pa.Schema) -> dict[str, str]:
    schema = table.schema if isinstance(table, pa.Table) else table
    raw = schema.metadata or {}
    return {k.decode()[len(META_PREFIX):]: v.decode() for k, v in raw.items() if k.decode().startswith(META_PREFIX)}


def parts_dir(path: Path) -> Path:
    return path.with_name(path.name + ".parts")


class TableWriter:
    """Collects finished rows and writes them out as complete part files; :meth:`close` merges them."""

    def __init__(self, path: Path, schema: pa.Schema, resume: bool, force: bool):
        self.path, self.schema = Path(path), schema
        self.parts = parts_dir(self.path)
        self._pending: list[dict] = []
        self._last_flush = time.monotonic()
        self._n_parts = 0
        exists = self.path.exists() or self.parts.exists()
        if exists and force:
            self.path.unlink(missing_ok=True)
            shutil.rmtree(self.parts, ignore_errors=True)
        elif exists and not resume:
            raise StudyError(f"{self.path} exists; add --resume to complete it, or --force to replace it")
        self.done = self._read_done() if resume and exists else set()
        self.parts.mkdir(parents=True, exist_ok=True)
        self._n_parts = len(list(self.parts.glob("part-*.parquet")))

    def _read_done(self) -> set[str]:
        done: set[str] = set()
        digest = metadata(self.schema)["digest"]
        sources = ([self.path] if self.path.exists() else []) + sorted(self.parts.glob("part-*.parquet"))
        for src in sources:
            try:
                table = pq.read_table(src, columns=["point_id"])
                theirs = metadata(pq.read_schema(src)).get("digest")
            except (OSError, pa.ArrowInvalid) as err:
                raise StudyError(f"{src}: not a readable results table ({err}); remove it or use --force") from err
            if theirs != digest:
                raise StudyError(f"{src} was written by a different study (digest {theirs}, this study {digest});"
                                 f" use another --out, or --force to replace it")
            done.update(table.column("point_id").to_pylist())
        return done

    def add(self, rows: list[dict]) -> list[dict]:
        """Queue finished rows; returns those that were new."""
        # a batch recomputed after a lost worker can arrive twice; the table holds each point once
        fresh = [r for r in rows if r["point_id"] not in self.done]
        self.done.update(r["point_id"] for r in fresh)
        self._pending.extend(fresh)
        if time.monotonic() - self._last_flush >= FLUSH_S:
            self.flush()
        return fresh

    def flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        table = pa.Table.from_pylist(self._pending, schema=self.schema)
        name = self.parts / f"part-{self._n_parts:06d}.parquet"
        tmp = name.with_suffix(".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, name)  # a part is either complete or absent
        self._n_parts += 1
        self._pending.clear()

    def close(self) -> pa.Table:
        """Flush and merge everything into the table file (sorted by point); returns the merged table."""
        self.flush()
        tables = [pq.read_table(self.path)] if self.path.exists() else []
        tables += [pq.read_table(p) for p in sorted(self.parts.glob("part-*.parquet"))]
        merged = pa.concat_tables([t.cast(self.schema) for t in tables]) if tables else self.schema.empty_table()
        merged = merged.replace_schema_metadata(self.schema.metadata).sort_by("point_id")
        tmp = self.path.with_name(self.path.name + ".tmp")
        pq.write_table(merged, tmp)
        os.replace(tmp, self.path)
        shutil.rmtree(self.parts, ignore_errors=True)
        return merged


def read(path: str | Path) -> pa.Table:
    """A results table, with the parts of an interrupted study merged in (without changing the files)."""
    path = Path(path)
    tables = []
    try:
        if path.exists():
            tables.append(pq.read_table(path))
        tables += [pq.read_table(p) for p in sorted(parts_dir(path).glob("part-*.parquet"))]
    except (OSError, pa.ArrowInvalid) as err:
        raise StudyError(f"{path}: not a readable results table: {err}") from err
    if not tables:
        raise StudyError(f"no results table at {path} (nor its parts); run `bench sweep STUDY.toml --out {path}` first")
    if not metadata(tables[0]).get("digest"):
        raise StudyError(f"{path}: not a table written by bench sweep or bench tune (no study in its metadata)")
    schema = tables[0].schema
    return pa.concat_tables([t.cast(schema) for t in tables]).sort_by("point_id")
