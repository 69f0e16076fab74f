"""``edge campaign SPEC``: a HIL campaign on Ray (workstation only; the ``campaign`` extra).

The spec (TOML, :mod:`hil_sim.campaign.spec`) expands to ``edge run APP --sim ...`` runs; each runs
through the same code as that command, is judged by the app's criteria
(:mod:`hil_sim.campaign.criteria`), and lands as one row of ``OUT/runs.parquet`` (streamed as
``OUT/parts/*.parquet``: a rerun skips the rows already there). ``OUT/report.html`` follows, with
the command that reruns each failing row alone. Like ``--sim``, this face is the one place that
reaches ``hil_sim``, lazily; ray is imported only when the Ray engine starts.

Example::

    edge campaign campaigns/smoke.toml --out out/smoke              # Ray on every local core
    edge campaign campaigns/faults.toml --address ray://head:10001  # join a cluster
    edge campaign campaigns/smoke.toml --engine serial              # one process, for debugging
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the campaign's TOML (see hil_sim.campaign.spec; campaigns/ holds the shipped ones)")
    p.add_argument("--out", default=None, help="directory of the table and the report (default campaign_out/NAME)")
    p.add_argument("--engine", choices=("ray", "serial"), default="ray",
                   help="ray: one task per run (default); serial: every run in this process")
    p.add_argument("--address", default=None, help="join the Ray cluster at ADDR instead of starting one locally")
    p.add_argument("--num-cpus", type=int, default=None, help="local Ray: the CPUs to use (default every core)")
    p.add_argument("--max-in-flight", type=int, default=None,
                   help="Ray: the most runs pending at once (default twice the cluster's CPUs)")
    p.add_argument("--batch-rows", type=int, default=16, help="finished rows per Parquet part file (default 16)")
    p.add_argument("--no-report", action="store_true", help="write the table only")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil_sim.campaign.engine import run_campaign
    from hil_sim.campaign.report import write_report
    from hil_sim.campaign.spec import load_campaign

    campaign = load_campaign(args.spec)
    out = Path(args.out) if args.out else Path("campaign_out") / campaign.name
    options = {} if args.engine == "serial" else {"address": args.address, "num_cpus": args.num_cpus,
                                                  "max_in_flight": args.max_in_flight}
    summary = run_campaign(campaign, out, engine=args.engine, batch_rows=args.batch_rows, **options)
    if args.no_report:
        return 0 if summary["failing"] == 0 else 4
    report = write_report(summary["table"], out)
    print(report["summary_text"])
    print(f"table: {summary['table']}\nreport: {report['html']}")
    return 0 if report["failing"] == 0 else 4     # 4: the table holds failing rows (a finding, not a crash)
