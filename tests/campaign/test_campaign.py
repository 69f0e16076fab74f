"""``edge campaign``: the spec's grid, the criteria, the Parquet table (streamed, resumable), the report
and its reproducing commands, and ONE small campaign on Ray with a worker killed mid-run.

Not in the emulated-Pi lanes (tests/hil, apps…): ray is the campaign extra, a workstation's only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from edge.errors import EdgeValueError
from hil_sim.campaign import criteria
from hil_sim.campaign.engine import done_run_ids, run_campaign
from hil_sim.campaign.report import write_report
from hil_sim.campaign.runner import _parser, execute
from hil_sim.campaign.spec import Campaign, FaultSpec, RunSpec, expand_group, load_campaign
from hil_sim.faults import parse_fault

REPO = Path(__file__).resolve().parents[2]


# ---- the spec --------------------------------------------------------------------------------------------
def test_all_faults_expand_to_the_kinds_of_each_apps_devices_times_onsets_and_seeds():
    group = {"apps": ["van", "balancer"], "faults": "all", "onsets_s": [1.0, 2.0], "durations_s": [0.5], "no_fault": True}
    runs = expand_group(group, seeds=[1, 2, 3], duration_s=4.0)
    kinds = {(r.app, r.fault.kind if r.fault else None) for r in runs}
    assert kinds == {("van", k) for k in ("can_frame_loss", "can_delay", "bus_off", None)} | \
        {("balancer", k) for k in ("camera_freeze", "black_frames", "camera_corrupt", None)}
    assert len(runs) == 2 * (3 * 2 + 1) * 3
    fusion = expand_group({**group, "apps": ["balancer"], "params": {"estimator": ["fusion"]}}, [1], 4.0)
    assert {r.fault.kind for r in fusion if r.fault} >= {"sensor_off", "brown_out", "camera_freeze"}
    assert {r.fault.magnitude for r in runs if r.fault and r.fault.kind == "can_delay"} == {0.05}


def test_a_sample_draws_distinct_runs_of_the_grid_repeatably():
    group = {"apps": ["van"], "faults": "all", "onsets_s": [1.0, 2.0, 3.0], "sample": 4, "sample_seed": 3}
    a, b = expand_group(group, [1, 2], 6.0), expand_group(group, [1, 2], 6.0)
    assert a == b and len({r.run_id for r in a}) == 4


def test_each_runs_argv_is_an_edge_run_command_the_real_parser_takes():
    run = RunSpec("tyre-load", (("speed-kmh", 8.0),), FaultSpec("can_delay", 1.5, 0.5, 0.05), 3, None)
    args = _parser().parse_args(run.argv())
    assert args.app == "tyre-load" and args.sim and args.seed == 3 and args.speed_kmh == 8.0 and args.duration is None
    assert args.fault == ["can_delay:1.5:0.5:0.05"]
    assert run.command() == "edge run tyre-load --sim --seed 3 --speed-kmh 8.0 --fault can_delay:1.5:0.5:0.05"
    assert run.run_id == dataclasses.replace(run).run_id != dataclasses.replace(run, seed=4).run_id


def test_a_spec_without_groups_or_with_an_unknown_app_is_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    with pytest.raises(EdgeValueError, match=r"\[\[group\]\]"):
        load_campaign(bad)
    bad.write_text('[[group]]\napps = ["toaster"]\n')
    with pytest.raises(EdgeValueError, match="unknown app 'toaster'"):
        load_campaign(bad)


def test_a_fault_on_a_device_the_app_lacks_is_refused():
    with pytest.raises(EdgeValueError, match="acts on the imu"):
        parse_fault("sensor_off:1:0.5", {"camera": "camera"})
    with pytest.raises(EdgeValueError, match="KIND:ONSET_S:DURATION_S"):
        parse_fault("can_delay:soon", {"can": "VAN_IMU"})
    fault = parse_fault("bus_off:1:0.5", {"can": "VAN_IMU", "bus_off": "van_ecu"})
    assert (fault.target, fault.onset_s, fault.end_s, fault.magnitude) == ("van_ecu", 1.0, 1.5, 1.0)


# ---- the criteria -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ev_run():
    """One real ev-brake run with a frame loss (rig and result), judged as the campaign judges it."""
    run = RunSpec("ev-brake", (), FaultSpec("can_frame_loss", 1.0, 0.5, 1.0), 1, 3.0)
    from edge.cli.run_cmd import APPS, app_command

    return run, app_command(APPS["ev-brake"][0]).simulate(_parser().parse_args(run.argv()), lambda r, res: res)


def test_a_real_faulted_run_passes_and_each_broken_output_fails_its_criterion(ev_run):
    run, result = ev_run
    assert criteria.judge_can(run, None, result)["failed"] == []
    first_valid = int(np.argmax(result.valid))

    def broken(**changes):
        return criteria.judge_can(run, None, dataclasses.replace(result, **changes))["failed"]

    wire = result.wire.copy()
    wire[first_valid, 0] = math.inf
    assert broken(wire=wire) == ["finite_outputs"]
    lost = np.flatnonzero(~result.valid & (result.t_s > 1.2) & (result.t_s < 1.5))[0]
    wire = result.wire.copy()
    wire[lost] = (1.0, 1.0)                         # an invalid cycle's frame claiming to be valid
    assert broken(wire=wire) == ["output_flags_invalid"]
    valid = result.valid.copy()
    valid[lost] = True                              # an estimate still "valid" while its input is gone
    assert "stale_flagged" in broken(valid=valid, estimate=np.nan_to_num(result.estimate))
    valid = result.valid.copy()
    valid[-1] = False                               # invalid after the recovery allowance (and said so)
    slot, wire = result.slot.copy(), result.wire.copy()
    slot[-1, -1] = wire[-1, -1] = 0.0
    assert broken(valid=valid, slot=slot, wire=wire) == ["valid_outside_fault"]
    assert broken(estimate=result.estimate + 0.2) == ["error_bound"]


def test_motors_off_reads_the_ordered_pin_log():
    ev = lambda t, pin, state: SimpleNamespace(t_s=t, pin=f"GPIO{pin}", state=state)  # noqa: E731
    pins = ((1, 2, 3),)
    events = [ev(0.0, 3, 1.0), ev(0.0, 1, 1.0), ev(0.5, 1, 0.0), ev(0.8, 2, 1.0), ev(0.9, 3, 0.0)]
    # driving from 0 to 0.5 (IN1 high), braked at 0.5 (IN1 = IN2 low), driving back at 0.8, coasting at 0.9
    times = np.array([-0.1, 0.0, 0.4, 0.5, 0.8, 0.9])
    assert criteria.motors_off_within(events, pins, times).tolist() == [True, False, False, True, False, True]
    # within 0.15 s: the brake at 0.5 counts for 0.4, the coast at 0.9 for 0.8; nothing stops 0.0 by 0.15
    assert criteria.motors_off_within(events, pins, times, 0.15).tolist() == [True, False, True, True, True, True]
    # a stop and a drive at one instant: the stop counts (event by event)
    blip = [ev(0.0, 3, 1.0), ev(0.0, 1, 1.0), ev(0.1, 1, 0.0), ev(0.1, 1, 1.0)]
    assert criteria.motors_off_within(blip, pins, np.array([0.05]), 0.06).tolist() == [True]
    assert criteria.motors_off_within(blip, pins, np.array([0.05]), 0.04).tolist() == [False]


# ---- the engine, the table, the report -------------------------------------------------------------------
def test_serial_campaign_streams_parts_resumes_and_prints_each_failing_rows_command(tmp_path, capsys):
    good = RunSpec("ev-brake", (), FaultSpec("bus_off", 1.0, 0.5, 1.0), 2, 3.0)
    broken = RunSpec("van", (("manoeuvre", "no_such_manoeuvre"),), None, 1, 2.0)   # raises in the rig
    campaign = Campaign("unit", (good, broken))
    summary = run_campaign(campaign, tmp_path, engine="serial", batch_rows=1, progress=lambda line: None)
    assert summary["ran"] == 2 and summary["failing"] == 1
    assert len(list((tmp_path / "parts").glob("part-*.parquet"))) == 2          # one part per batch of one
    rows = {r["run_id"]: r for r in pq.read_table(summary["table"]).to_pylist()}
    assert rows[good.run_id]["verdict"] == "pass" and rows[good.run_id]["bundle_sha256"]
    assert rows[broken.run_id]["verdict"] == "no_exception" and "no_such_manoeuvre" in rows[broken.run_id]["error"]
    again = run_campaign(campaign, tmp_path, engine="serial", progress=lambda line: None)
    assert again["ran"] == 0 and again["skipped"] == 2 and done_run_ids(tmp_path) == set(rows)
    report = write_report(summary["table"], tmp_path)
    page = Path(report["html"]).read_text()
    assert broken.command() in page and good.command() not in page.split("Worst runs")[0]
    assert report["summary"]["failures_by_criterion"] == {"no_exception": 1}
    assert (tmp_path / "pass_rate.png").read_bytes()[:4] == b"\x89PNG"


def test_a_failing_rows_command_reruns_it_alone_to_the_same_verdict(ev_run):
    run, _ = ev_run
    row = execute(run)
    from edge.cli import main

    argv = row["command"].split()[1:]               # after "edge"
    assert main(argv + ["--json"]) == 0
    again = execute(RunSpec(run.app, run.params, run.fault, run.seed, run.duration_s))
    assert (again["verdict"], again["error_value"]) == (row["verdict"], row["error_value"])


def test_smoke_campaign_on_ray_survives_a_killed_worker_and_loses_no_row(tmp_path):
    """The suite's one Ray campaign: campaigns/smoke.toml on 2 CPUs; the worker running the first run
    kills itself (SIGKILL) on its first attempt: Ray retries the run, every row lands once."""
    campaign = load_campaign(REPO / "campaigns" / "smoke.toml")
    victim, marker = campaign.runs[0].run_id, tmp_path / "killed"

    def kill_once(run, name):
        from hil_sim.campaign.runner import execute as real

        if run.run_id == victim and not marker.exists():
            marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return real(run, name)

    out = tmp_path / "out"
    summary = run_campaign(campaign, out, engine="ray", num_cpus=2, max_in_flight=2, batch_rows=2,
                           run_function=kill_once, progress=lambda line: None)
    rows = pq.read_table(summary["table"]).to_pylist()
    assert marker.exists()
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in campaign.runs)
    killed = next(r for r in rows if r["run_id"] == victim)
    assert killed["pid"] != int(marker.read_text())                 # it ran again, in another worker
    assert [r["verdict"] for r in rows] == ["pass"] * len(rows), [(r["command"], r["failed_criteria"]) for r in rows]
    assert {json.loads(r["metrics"])["simulated_s"] for r in rows} == {3.0}


def test_the_command_face_imports_neither_ray_nor_pyarrow_nor_hil_sim_until_it_runs():
    import subprocess
    import sys

    code = ("import sys, edge.cli, edge.cli.campaign_cmd as c, argparse; c.add_arguments(argparse.ArgumentParser()); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'ray', 'pyarrow', 'hil_sim', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}).stdout
    assert out.strip() == "[]"


def test_the_balancer_may_fall_only_under_a_fault_that_takes_its_input_away():
    """A 0.5 s camera freeze makes the camera estimator stop its motors, and fall: allowed. A 30° push
    without a fault makes it fall too: that fall is the criterion ``upright`` failing."""
    frozen = execute(RunSpec("balancer", (), FaultSpec("camera_freeze", 1.0, 0.5, 1.0), 1, 2.5))
    assert frozen["fell"] and frozen["verdict"] == "pass", frozen["failed_criteria"]
    assert 0 < frozen["flag_latency_s"] <= 0.035 + 0.01                  # stale after max_estimate_age_s, same cycle
    pushed = execute(RunSpec("balancer", (("push", "1:30"),), None, 1, 2.5))
    assert pushed["fell"] and pushed["failed_criteria"] == "upright"


def test_rows_finished_before_an_interruption_are_written(tmp_path):
    runs = tuple(RunSpec("ev-brake", (), FaultSpec("bus_off", 1.0, 0.5, 1.0), seed, 2.0) for seed in (1, 2))

    def second_is_interrupted(run, name):
        if run.seed == 2:
            raise KeyboardInterrupt
        return execute(run, name)

    with pytest.raises(KeyboardInterrupt):
        run_campaign(Campaign("cut", runs), tmp_path, engine="serial", batch_rows=16, run_function=second_is_interrupted,
                     progress=lambda line: None)
    assert done_run_ids(tmp_path) == {runs[0].run_id}
