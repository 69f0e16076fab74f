"""A campaign's report: the summary (the reliability figure), PNG plots and an HTML page.

From the merged table (``runs.parquet``): runs, passes, faulted runs survived, failures by
criterion; a heat map of the pass rate per fault kind × app; the error distributions (each run's
error over its app's bound, so apps share one axis) per app and scenario; the worst runs; and, for
every failing row, the one ``edge run APP --sim ...`` command that reruns it alone.
"""

from __future__ import annotations

import collections
import html
import json
import math
from pathlib import Path
from typing import Any

from hil_sim.rigs.can_rig import pyplot, save_figure

#: Rows in the worst-runs table.
WORST_ROWS = 15


def read_rows(table: str | Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(table).to_pylist()


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's reliability figure: runs, passes, faulted runs and how many survived, failures by criterion."""
    faulted = [r for r in rows if r["fault_kind"] != "none"]
    by_criterion = collections.Counter(c for r in rows for c in r["failed_criteria"].split(",") if c)
    by_kind: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    for r in faulted:
        by_kind[r["fault_kind"]][0] += 1
        by_kind[r["fault_kind"]][1] += r["verdict"] == "pass"
    return {"runs": len(rows), "passed": sum(r["verdict"] == "pass" for r in rows), "faulted_runs": len(faulted),
            "faults_survived": sum(r["verdict"] == "pass" for r in faulted),
            "failures_by_criterion": dict(by_criterion.most_common()),
            "by_fault_kind": {k: {"runs": v[0], "passed": v[1]} for k, v in sorted(by_kind.items())},
            "run_wall_s": sum(r["wall_s"] for r in rows)}


def summary_text(s: dict[str, Any]) -> str:
    lines = [f"runs {s['runs']}, passed {s['passed']}; faulted runs {s['faulted_runs']}, survived "
             f"{s['faults_survived']}; run time {s['run_wall_s']:.0f} s (sum over runs)"]
    lines += [f"  failed {name}: {n}" for name, n in s["failures_by_criterion"].items()]
    return "\n".join(lines)


def _ratio(r: dict[str, Any]) -> float:
    v, b = r["error_value"], r["error_bound"]
    return v / b if v is not None and b and math.isfinite(v) and math.isfinite(b) else math.nan


def app_label(r: dict[str, Any]) -> str:
    """The app, with the balancer's estimator when the run chose one (each its own column)."""
    estimator = json.loads(r["params"]).get("estimator")
    return f"{r['app']} ({estimator})" if estimator else r["app"]


def plot_heat_map(rows: list[dict[str, Any]], path: Path) -> str:
    """Pass rate per fault kind (rows) × app (columns), the run counts written in the cells."""
    import numpy as np

    apps = sorted({app_label(r) for r in rows})
    kinds = sorted({r["fault_kind"] for r in rows})
    rate = np.full((len(kinds), len(apps)), np.nan)
    count = np.zeros_like(rate)
    for i, k in enumerate(kinds):
        for j, a in enumerate(apps):
            cell = [r["verdict"] == "pass" for r in rows if r["fault_kind"] == k and app_label(r) == a]
            if cell:
                rate[i, j], count[i, j] = float(np.mean(cell)), len(cell)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(apps), 1.2 + 0.45 * len(kinds)))
    im = ax.imshow(rate, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
    for i in range(len(kinds)):
        for j in range(len(apps)):
            if count[i, j]:
                ax.text(j, i, f"{rate[i, j]:.0%}\n{int(count[i, j])}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(apps)), apps, fontsize=8)
    ax.set_yticks(range(len(kinds)), kinds, fontsize=8)
    fig.colorbar(im, ax=ax, label="pass rate")
    ax.set_title("pass rate per fault kind x app (runs in each cell)", fontsize=10)
    return save_figure(fig, path)


def plot_errors(rows: list[dict[str, Any]], path: Path) -> str:
    """Each run's error / its app's bound, per app and scenario (params), as box plots (1 = the bound)."""
    groups: dict[str, list[float]] = collections.defaultdict(list)
    for r in rows:
        ratio = _ratio(r)
        if math.isfinite(ratio):
            params = ", ".join(f"{k}={v}" for k, v in json.loads(r["params"]).items())
            groups[f"{r['app']} {r['error_metric']}" + (f"\n{params}" if params else "")].append(ratio)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(10, 1.5 + 0.5 * max(len(groups), 1)))
    names = sorted(groups)
    if names:
        data = [groups[n] for n in names]
        try:
            ax.boxplot(data, orientation="horizontal")      # matplotlib >= 3.10
        except TypeError:
            ax.boxplot(data, vert=False)
        ax.set_yticks(range(1, len(names) + 1), names)
    ax.axvline(1.0, color="tab:red", ls="--", lw=1, label="the app's bound")
    ax.set_xlabel("error outside the fault window / bound")
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=8)
    ax.set_title("error distributions per app and scenario", fontsize=10)
    return save_figure(fig, path)


def _table(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_cell(r[c]))}</td>" for c in columns) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_report(table: str | Path, out: str | Path) -> dict[str, Any]:
    """``out/report.html`` with its PNGs, from the merged ``table``; returns the summary and the paths."""
    out = Path(out)
    rows = read_rows(table)
    s = summarise(rows)
    heat = plot_heat_map(rows, out / "pass_rate.png") if rows else None
    errors = plot_errors(rows, out / "errors.png") if rows else None
    failing = [r for r in rows if r["verdict"] != "pass"]
    worst = sorted((r for r in rows if math.isfinite(_ratio(r))), key=_ratio, reverse=True)[:WORST_ROWS]
    columns = ("app", "params", "fault_kind", "fault_onset_s", "fault_duration_s", "fault_magnitude", "seed",
               "verdict", "error_metric", "error_value", "error_bound", "flag_latency_s", "recovery_s", "wall_s")
    commands = "".join(f"<li><b>{html.escape(r['failed_criteria'])}</b>"
                       + (f" ({html.escape(r['error'])})" if r["error"] else "")
                       + f"<br><code>{html.escape(r['command'])}</code></li>" for r in failing)
    name = html.escape(rows[0]["campaign"]) if rows else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>campaign {name}</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px}}code{{font-size:12px}}</style></head><body>
<h1>HIL campaign {name}</h1><pre>{html.escape(summary_text(s))}</pre>
<h2>Pass rate per fault kind x app</h2>{f'<img src="{Path(heat).name}">' if heat else ''}
<h2>Error distributions</h2>{f'<img src="{Path(errors).name}">' if errors else ''}
<h2>Failing rows ({len(failing)}): the command that reruns each alone</h2><ol>{commands}</ol>
<h2>Worst runs (error / bound)</h2>{_table(worst, columns)}
<p>Versions: {html.escape(json.dumps(sorted({(r['edge_version'], r['python_version']) for r in rows})))}; bundles:
{html.escape(json.dumps(sorted({(r['bundle'], r['bundle_sha256'][:16]) for r in rows})))}</p>
</body></html>"""
    path = out / "report.html"
    path.write_text(page)
    (out / "summary.json").write_text(json.dumps(s, indent=2))
    return {"html": str(path), "summary": s, "summary_text": summary_text(s), "failing": len(failing)}
