"""In lockstep the loop's clock is simulated (issue 13 item 14): the CAN apps' report labels the loop's
figures as simulated time and gives the app step's wall-clock execution time measured on this CPU;
the balancer's latency table says which rows are simulated and which measured."""

from __future__ import annotations

import json
import os
import re

from edge.cli import main

MODELS = os.path.join(os.path.dirname(__file__), "..", "..", "models")


def test_a_can_app_s_lockstep_report_gives_the_wall_clock_exec_time(can_root, monkeypatch, capsys):
    monkeypatch.setenv("EDGE_SIM_CAN_DIR", can_root)
    bundle = os.path.join(MODELS, "roll_sideslip.edgebundle")
    assert main(["run", "van", bundle, "--sim", "--duration", "1"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^  loop \(simulated clock\): ", out, re.M)
    found = re.search(r"^  wall-clock exec \(the app's step on this CPU\): mean ([0-9.]+) us p50 ([0-9.]+) us "
                      r"p99 ([0-9.]+) us max ([0-9.]+) us over (\d+) steps$", out, re.M)
    assert found, out
    mean, p50, p99, peak = (float(found.group(i)) for i in range(1, 5))
    assert 0 < p50 <= p99 <= peak and 0 < mean <= peak and int(found.group(5)) == 50


def test_the_json_summary_carries_the_wall_clock_exec_figures(can_root, monkeypatch, capsys):
    monkeypatch.setenv("EDGE_SIM_CAN_DIR", can_root)
    bundle = os.path.join(MODELS, "roll_sideslip.edgebundle")
    assert main(["run", "van", bundle, "--sim", "--duration", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    wall = summary["wall_clock_exec_us"]
    assert wall["steps"] == 50 and 0 < wall["p50"] <= wall["p99"] <= wall["max"]


def test_the_balancer_latency_table_says_lockstep_rows_are_simulated(capsys):
    assert main(["run", "balancer", "--sim", "--duration", "1", "--plot", "", "--progress-every", "0"]) == 0
    out = capsys.readouterr().out
    assert "simulated clock (lockstep): modelled, not measured" in out
    assert "wall-clock exec (this CPU)" in out and "CPU time" not in out
