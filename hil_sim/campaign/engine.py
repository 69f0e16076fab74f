"""Run a campaign's runs, serially or as Ray tasks, streaming finished rows to Parquet part files.

The table lives in ``OUT/parts/``: one part file per finished batch (written to a temporary name,
then renamed, so a killed driver leaves whole part files only), and ``OUT/runs.parquet``, the
merged table written at the end. A rerun reads the run ids of the parts already there and skips
them (resume). The driver holds at most ``batch_rows`` finished rows and ``max_in_flight`` pending
tasks: memory stays bounded whatever the campaign's size.

Ray: :func:`ray_engine` ``ray.init()`` locally on every core (``num_cpus``) or joins a cluster at
``address``; each run is one task with ``max_retries`` (a worker process that dies, killed or
crashed, has its run retried on another; rows already written are never lost). The serial engine
(:func:`serial_engine`) runs the same function in this process: for debugging and the benchmark.

Example::

    campaign = load_campaign("campaigns/smoke.toml")
    summary = run_campaign(campaign, "out/smoke", engine="ray", num_cpus=2)
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from edge.errors import EdgeValueError, import_optional
from hil_sim.campaign.runner import execute, row_schema
from hil_sim.campaign.spec import Campaign, RunSpec

RunFunction = Callable[[RunSpec, str], dict[str, Any]]


def _pyarrow() -> tuple[Any, Any]:
    pa = import_optional("pyarrow", "the campaign table (Parquet)", "campaign")
    import pyarrow.parquet as pq

    return pa, pq


def parts_dir(out: Path) -> Path:
    return out / "parts"


def done_run_ids(out: Path) -> set[str]:
    """The run ids the table in ``out`` already holds (its part files)."""
    _, pq = _pyarrow()
    ids: set[str] = set()
    for part in sorted(parts_dir(out).glob("part-*.parquet")):
        ids.update(pq.read_table(part, columns=["run_id"]).column("run_id").to_pylist())
    return ids


def write_part(out: Path, rows: list[dict[str, Any]]) -> Path | None:
    """One part file of ``rows`` (atomically: a temporary name, then renamed); None for no rows."""
    if not rows:
        return None
    pa, pq = _pyarrow()
    directory = parts_dir(out)
    directory.mkdir(parents=True, exist_ok=True)
    name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}.parquet"
    tmp = directory / f".{name}.tmp"
    pq.write_table(pa.Table.from_pylist(rows, schema=row_schema()), tmp)
    os.replace(tmp, directory / name)
    return directory / name


def merge_table(out: Path) -> Path:
    """``out/runs.parquet``: every part's rows, one per run id (the first written kept)."""
    pa, pq = _pyarrow()
    parts = sorted(parts_dir(out).glob("part-*.parquet"))
    table = pa.concat_tables([pq.read_table(p) for p in parts]) if parts else row_schema().empty_table()
    seen: set[str] = set()
    keep = []
    for i, run_id in enumerate(table.column("run_id").to_pylist()):
        if run_id not in seen:
            seen.add(run_id)
            keep.append(i)
    path = out / "runs.parquet"
    pq.write_table(table.take(pa.array(keep, type=pa.int64())), path)
    return path


def serial_engine(runs: Iterable[RunSpec], campaign: str, run_function: RunFunction = execute,
                  **_: Any) -> Iterator[dict[str, Any]]:
    """Each run in this process, in order."""
    for run in runs:
        yield run_function(run, campaign)


def ray_engine(runs: Iterable[RunSpec], campaign: str, run_function: RunFunction = execute, *,
               address: str | None = None, num_cpus: int | None = None, max_in_flight: int | None = None,
               max_retries: int = 3) -> Iterator[dict[str, Any]]:
    """Each run a Ray task (``max_retries`` on a worker's death), at most ``max_in_flight`` pending
    (default twice the cluster's CPUs); rows yielded as they finish. Starts Ray locally (every core,
    or ``num_cpus``) unless it is already up or ``address`` names a cluster to join."""
    ray = import_optional("ray", "the campaign engine", "campaign")
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(max_retries=max_retries)(run_function)
        limit = max_in_flight or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        pending: list[Any] = []
        for run in runs:
            if len(pending) >= limit:
                ready, pending = ray.wait(pending, num_returns=1)
                yield from ray.get(ready)
            pending.append(task.remote(run, campaign))
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield from ray.get(ready)
    finally:
        if started_here:
            ray.shutdown()


ENGINES = {"serial": serial_engine, "ray": ray_engine}


def run_campaign(campaign: Campaign, out: str | os.PathLike, *, engine: str = "ray", batch_rows: int = 16,
                 progress: Callable[[str], Any] | None = None, run_function: RunFunction = execute,
                 **engine_options: Any) -> dict[str, Any]:
    """Run the campaign's runs the table in ``out`` lacks on ``engine`` ("ray" or "serial"), a part
    file every ``batch_rows`` finished rows, then the merged table. Returns the counts and paths."""
    if engine not in ENGINES:
        raise EdgeValueError(f"campaign engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = done_run_ids(out)
    todo = [r for r in campaign.runs if r.run_id not in done]
    say = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    say(f"campaign {campaign.name}: {len(campaign.runs)} runs, {len(campaign.runs) - len(todo)} already in {out}, "
        f"{len(todo)} to run on {engine}")
    started = time.perf_counter()
    batch: list[dict[str, Any]] = []
    finished = failed = 0
    try:
        for row in ENGINES[engine](todo, campaign.name, run_function, **engine_options):
            batch.append(row)
            finished += 1
            failed += row["verdict"] != "pass"
            say(f"[{finished}/{len(todo)}] {row['verdict']:<20s} {row['wall_s']:5.1f} s  {row['command']}")
            if len(batch) >= batch_rows:
                write_part(out, batch)
                batch = []
    finally:   # interrupted or a run out of retries: the rows finished so far still land (a rerun resumes)
        write_part(out, batch)
    table = merge_table(out)
    wall = time.perf_counter() - started
    say(f"campaign {campaign.name}: {finished} runs in {wall:.1f} s, {failed} failing; table {table}")
    return {"runs": len(campaign.runs), "ran": finished, "skipped": len(campaign.runs) - len(todo),
            "failing": failed, "wall_s": wall, "table": str(table)}
