"""A campaign's results: ``DIR/results/part-NNNNNN.parquet``, one row per run, appended as runs finish.

Rows are buffered and written as a new part file every ``flush_s`` seconds or ``flush_rows`` rows (and
when the campaign stops, Ctrl-C included), so a crash loses at most the last few seconds of finished runs,
and those are simply run again by ``--resume``, as are the runs whose row says ``failed`` or ``error``
(unless ``--no-retry``): a run written twice is read as its last row. A part is written under a
temporary name and renamed, so a half-written part never exists. ``DIR/campaign.json`` records the
campaign (its digest: ``--resume`` refuses another campaign's folder).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from shipsync.campaign.criteria import Criterion
from shipsync.campaign.execute import METRIC_COLUMNS
from shipsync.campaign.spec import Campaign
from shipsync.config.scenario import override_spec
from shipsync.errors import UserError

RESULTS = "results"
MANIFEST = "campaign.json"


def schema_for(c: Campaign) -> Any:
    """The rows' Parquet schema: the same for every part of a campaign."""
    import pyarrow as pa

    def typ(values: Iterable[Any]) -> Any:
        v = next(iter(values))
        if isinstance(v, bool):
            return pa.bool_()
        if isinstance(v, int):
            return pa.int64()
        if isinstance(v, float):
            return pa.float64()
        if isinstance(v, list | tuple):
            return pa.list_(pa.float64())
        return pa.string()

    names = {"float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}
    fields = [("run_id", pa.string()), ("status", pa.string()), ("error", pa.string()),
              ("scenario", pa.string()), ("seed", pa.int64()), ("faults", pa.string())]
    fields += [(f"param.{k}", typ(v)) for k, v in c.grid]
    fields += [(f"param.{k}", pa.int64() if override_spec(k)[0] is int else pa.float64())
               for k, _ in c.sample_ranges]
    fields += [(k, names[t]) for k, t in METRIC_COLUMNS.items()]
    fields += [(f"pass.{cr.name}", pa.bool_()) for cr in c.criteria] + [("pass", pa.bool_())]
    fields += [("run_wall_s", pa.float64()), ("run_cpu_s", pa.float64()), ("worker", pa.string()),
               ("shipsync_version", pa.string()), ("git_commit", pa.string()), ("command", pa.string()),
               ("spec", pa.string())]
    return pa.schema(fields)


class ResultStore:
    def __init__(self, out: Path, campaign: Campaign, *, resume: bool = False, flush_s: float = 2.0,
                 flush_rows: int = 200) -> None:
        self.out, self.campaign = out, campaign
        self.dir = out / RESULTS
        self.schema = schema_for(campaign)
        self.flush_s, self.flush_rows = flush_s, flush_rows
        self.buffer: list[dict[str, Any]] = []
        self.last_flush = time.monotonic()
        manifest = out / MANIFEST
        existing = sorted(self.dir.glob("part-*.parquet")) if self.dir.is_dir() else []
        if manifest.is_file():
            got = json.loads(manifest.read_text(encoding="utf-8")).get("digest")
            if got != campaign.digest:
                raise UserError(f"{out}: holds the results of another campaign (or of another version of this "
                                "one); give a new --out")
            if existing and not resume:
                raise UserError(f"{out}: already has results; --resume continues them, or give a new --out")
        elif existing:
            raise UserError(f"{out}: has result files but no {MANIFEST}; give a new --out")
        self.dir.mkdir(parents=True, exist_ok=True)
        manifest.write_text(json.dumps({"name": campaign.name, "path": campaign.path, "digest": campaign.digest,
                                        "runs": len(campaign.runs), "campaign": campaign.text}, indent=1),
                            encoding="utf-8")
        (out / "campaign.toml").write_text(campaign.text, encoding="utf-8")
        self.next_part = 1 + max((int(p.stem.split("-")[1]) for p in existing), default=0)

    def done(self, retry: bool = True) -> tuple[set[str], set[str]]:
        """(the run ids a resumed campaign skips, the ids whose last row is ``failed`` or ``error``). With
        ``retry`` the latter are not skipped: they run again, and their new row supersedes the old one."""
        if not any(self.dir.glob("part-*.parquet")):
            return set(), set()
        data = read_results(self.out, columns=["run_id", "status"])
        bad = {rid for rid, st in zip(data["run_id"], data["status"], strict=True) if st != "ok"}
        ids = set(data["run_id"])
        return (ids - bad if retry else ids), bad

    def add(self, row: dict[str, Any]) -> None:
        self.buffer.append(row)
        if len(self.buffer) >= self.flush_rows or time.monotonic() - self.last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        self.last_flush = time.monotonic()
        if not self.buffer:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = {f.name: [r.get(f.name) for r in self.buffer] for f in self.schema}
        table = pa.Table.from_pydict(cols, schema=self.schema)
        path = self.dir / f"part-{self.next_part:06d}.parquet"
        tmp = path.with_suffix(".tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)  # a part is there whole or not at all
        self.next_part += 1
        self.buffer.clear()


def read_results(out: Path, columns: Sequence[str] | None = None) -> dict[str, list[Any]]:
    """Every row of ``out``'s results as columns (a run written twice — resumed after a crash between its
    part and the next — is kept once, its last row)."""
    import pyarrow.parquet as pq

    d = out / RESULTS
    parts = sorted(d.glob("part-*.parquet")) if d.is_dir() else []
    if not parts:
        raise UserError(f"{out}: no campaign results (expected {d}/part-*.parquet)")
    tables = [pq.read_table(p, columns=list(columns) if columns else None) for p in parts]
    import pyarrow as pa

    t = pa.concat_tables(tables, promote_options="default")
    data = t.to_pydict()
    ids = data["run_id"]
    last = {rid: i for i, rid in enumerate(ids)}
    if len(last) != len(ids):
        keep = sorted(last.values())
        data = {k: [v[i] for i in keep] for k, v in data.items()}
    return data


def criteria_columns(criteria: Sequence[Criterion]) -> list[str]:
    return [f"pass.{c.name}" for c in criteria]
