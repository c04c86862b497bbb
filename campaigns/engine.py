"""Running a campaign on Dask distributed: cases out, rows back, written as they arrive.

* Cluster: by default an embedded :class:`distributed.LocalCluster` with one single-threaded
  worker *process* per core (``workers``), bound to 127.0.0.1; or an existing cluster at
  ``scheduler`` (``tcp://HOST:8786``; ``dask scheduler`` / ``dask worker`` on the hosts).
* Every worker process runs :func:`campaigns.cases.warm_up` once when it starts (a
  :class:`distributed.WorkerPlugin`): imports and kernel compile/cache-load are paid per
  worker, not per case.
* Results: each finished row goes into ``<out>/parts/part-NNNNNN.parquet`` (a batch at a time,
  written atomically: temp file + rename), so a Ctrl-C or a crash keeps every finished case.
  A re-run reads the parts and skips the cases whose key is there (resume). At the end the
  parts are merged into ``<out>/results.parquet`` (atomic).
* Failure isolation: a case that raises is a row with ``status = "error"`` (see
  :mod:`campaigns.cases`); a worker that dies has its running cases re-run elsewhere by the
  scheduler (``distributed.scheduler.allowed-failures``); a case that kills worker after
  worker is recorded as an error (``KilledWorker``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tiltsil.atomic_io import atomic_open

PARTS = "parts"
RESULTS = "results.parquet"


class WarmUp:
    """Worker plugin: :func:`campaigns.cases.warm_up` in every worker process, once."""

    name = "tiltsil-warm-up"
    idempotent = True

    def setup(self, worker=None):
        from .cases import warm_up

        self.seconds = warm_up()

    def teardown(self, worker=None):
        pass


def _warmed() -> bool:
    """Run on every worker after the plugin's registration: the warm-up happened there."""
    from .cases import warm_up  # noqa: F401  (imported: the plugin's setup has run)

    return True


def _plugin():
    from distributed import WorkerPlugin

    class _P(WarmUp, WorkerPlugin):
        pass

    return _P()


@dataclass
class RunStats:
    total: int
    skipped: int
    done: int = 0
    failed: int = 0
    wall_s: float = 0.0
    interrupted: bool = False
    workers: int = 0


def finished_rows(out: Path) -> list[dict]:
    """Rows already written in ``out`` (parts and merged results), one per key (last wins).
    When ``results.parquet`` is at least as new as every part (a finished campaign's merge), it
    alone is read: a resume with nothing to run reads one file, not one per batch."""
    import pyarrow.parquet as pq

    rows: dict[str, dict] = {}
    files = sorted((out / PARTS).glob("part-*.parquet")) if (out / PARTS).is_dir() else []
    res = out / RESULTS
    if res.is_file() and (not files or res.stat().st_mtime_ns >= max(f.stat().st_mtime_ns for f in files)):
        files = [res]
    for f in files:
        try:  # (one file: ParquetFile, not read_table, whose dataset layer imports pandas, ~0.4 s)
            for r in pq.ParquetFile(f).read().to_pylist():
                rows[r["key"]] = r
        except Exception:  # a part from another writer that is not a Parquet file: ignore it
            continue
    return list(rows.values())


def _write_part(out: Path, rows: list[dict], seq: int) -> Path:
    import pyarrow.parquet as pq

    d = out / PARTS
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"part-{seq:06d}-{os.getpid()}.parquet"
    table = _table(rows)
    with atomic_open(p, "wb") as f:
        pq.write_table(table, f)
    return p


def _table(rows: list[dict]):
    """A pyarrow table over the union of the rows' keys (rows of failed cases lack results)."""
    import pyarrow as pa

    keys: dict[str, None] = {}
    for r in rows:
        keys.update(dict.fromkeys(r))
    cols = {}
    for k in keys:
        vals = [r.get(k) for r in rows]
        if any(isinstance(v, str) for v in vals) and not all(isinstance(v, str) or v is None for v in vals):
            vals = [None if v is None else str(v) for v in vals]
        cols[k] = vals
    return pa.table(cols)


def merge_results(out: Path, rows: list[dict] | None = None) -> Path:
    """Merge the parts into ``results.parquet`` (atomically), ordered by case index (``rows``:
    :func:`finished_rows` if the caller has them). Nothing to do when ``results.parquet`` is
    already newer than every part."""
    import pyarrow.parquet as pq

    p = out / RESULTS
    files = sorted((out / PARTS).glob("part-*.parquet")) if (out / PARTS).is_dir() else []
    if p.is_file() and (not files or p.stat().st_mtime_ns >= max(f.stat().st_mtime_ns for f in files)):
        return p
    rows = sorted(finished_rows(out) if rows is None else rows, key=lambda r: r.get("case", 0))
    with atomic_open(p, "wb") as f:
        pq.write_table(_table(rows), f)
    return p


def open_client(scheduler: str | None, workers: int | None):
    """(client, cluster or None): a LocalCluster of single-threaded worker processes, or a
    client of the cluster at ``scheduler``."""
    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="10s"), None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                           silence_logs=50)
    return Client(cluster), cluster


def todo_count(cases, out: Path, retry_failed: bool = False, rows: list[dict] | None = None) -> tuple[int, int]:
    """(cases still to run, cases finished in ``out``) without any cluster: a resume with
    nothing left starts none. ``rows``: :func:`finished_rows` if the caller has them."""
    keep = _keep(out, retry_failed, rows)
    todo = sum(1 for c in cases if (c if isinstance(c, str) else c.key) not in keep)  # cases, or their keys
    return todo, len(cases) - todo


def _keep(out: Path, retry_failed: bool, rows: list[dict] | None = None) -> set:
    rows = finished_rows(out) if rows is None else rows
    return {r["key"] for r in rows if r.get("status") == "ok" or not retry_failed}


def run_cases(cases, out: Path, *, client, retry_failed: bool = False, on_row: Callable | None = None, batch_s: float = 2.0,
              extra: dict | None = None, window: int | None = None) -> RunStats:
    """Submit the cases not finished in ``out`` to ``client``; write rows as they arrive.
    ``cases`` is any sequence (a lazy :class:`campaigns.spec.CaseList`): it is streamed, with
    at most ``window`` cases (default 8 per worker, at least 32) submitted and not yet back, so
    memory does not grow with the campaign. ``extra``: per-case-index extra payload keys
    (tests: ``{"crash": "..."}``)."""
    import itertools

    from distributed import as_completed

    from .cases import run_case

    out.mkdir(parents=True, exist_ok=True)
    keep = _keep(out, retry_failed)
    stats = RunStats(total=len(cases), skipped=0)
    client.wait_for_workers(1, timeout=600)
    try:
        client.register_plugin(_plugin(), name=WarmUp.name)
        client.run(_warmed)  # returns once every worker has finished its warm-up (not campaign time)
    except Exception as e:  # a worker that cannot import or fly tiltsil: nothing can run there
        from tiltsil.errors import TiltsilError

        raise TiltsilError(f"worker warm-up failed ({type(e).__name__}: {e}); is tiltsil installed on every worker?") from None
    stats.workers = len(client.scheduler_info().get("workers", {}))
    window = window or max(32, 8 * max(1, stats.workers))
    t0 = time.perf_counter()
    seq = len(list((out / PARTS).glob("part-*.parquet"))) if (out / PARTS).is_dir() else 0
    pending: list[dict] = []
    last_write = time.perf_counter()
    live: dict = {}  # future key -> (future, case): the cases in flight only

    def todo():
        for c in cases:
            if c.key in keep:
                stats.skipped += 1
                continue
            yield c

    def submit(c):
        p = c.payload()
        if extra and c.index in extra:
            p.update(extra[c.index])
        f = client.submit(run_case, p, key=f"tiltsil-case-{c.key}", pure=False)
        live[f.key] = (f, c)
        return f

    it = todo()
    ac = as_completed([submit(c) for c in itertools.islice(it, window)])
    try:
        for fut in ac:
            c = live.pop(fut.key)[1]
            nxt = next(it, None)
            if nxt is not None:
                ac.add(submit(nxt))
            try:
                row = fut.result()
            except Exception as e:  # KilledWorker after repeated worker deaths, lost scheduler state
                row = {"key": c.key, "case": c.index, **{f"axis.{k}": v for k, v in c.point.items()}, "status": "error",
                       "error": f"{type(e).__name__}: {e}", "wall_s": float("nan"), "worker": ""}
            stats.done += 1
            if row.get("status") != "ok":
                stats.failed += 1
            pending.append(row)
            if on_row is not None:
                on_row(row, stats)
            if time.perf_counter() - last_write >= batch_s:
                _write_part(out, pending, seq)
                seq += 1
                pending = []
                last_write = time.perf_counter()
    except KeyboardInterrupt:
        stats.interrupted = True
    finally:
        if pending:
            _write_part(out, pending, seq)
        stats.wall_s = time.perf_counter() - t0
        if stats.interrupted:
            client.cancel([f for f, _ in live.values()])
    if not stats.interrupted:
        stats.skipped = stats.total - stats.done
    return stats
