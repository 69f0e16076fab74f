"""``edge run balancer --sim`` end to end through the CLI: progress, report, PNG and JSON figures."""

from __future__ import annotations

import json
import math

from edge.cli import main


def test_edge_run_balancer_sim_reports_and_plots(tmp_path, capsys):
    png, js = tmp_path / "run.png", tmp_path / "run.json"
    code = main(["run", "balancer", "--sim", "--duration", "3", "--push", "1.5:3", "--progress-every", "1",
                 "--plot", str(png), "--json", str(js)])
    out = capsys.readouterr().out
    assert code == 0
    assert out.count("true ") >= 2 and "est " in out                       # live progress lines
    for line in ("time balanced", "RMS tilt", "estimator MAE", "latency budget", "frame → PWM, end to end"):
        assert line in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    figures = json.loads(js.read_text())
    assert figures["balanced_s"] == 3.0 and not figures["fell"] and figures["estimator"] == "camera"
    assert 0 < figures["estimator_mae_deg"] < 3.0
    assert {r["stage"] for r in figures["latency"]} >= {"inference (model call)", "frame → PWM, end to end"}


def test_edge_run_balancer_sim_with_the_imu_estimator_needs_no_bundle(tmp_path, capsys):
    js = tmp_path / "imu.json"
    code = main(["run", "balancer", "--sim", "--estimator", "imu", "--duration", "2", "--bundle", str(tmp_path / "none"),
                 "--plot", "", "--json", str(js), "--progress-every", "0"])
    assert code == 0
    figures = json.loads(js.read_text())
    assert figures["estimator"] == "imu" and figures["estimator_mae_deg"] is None and math.isfinite(figures["rms_tilt_deg"])


def test_a_missing_bundle_is_a_clear_error(tmp_path, capsys):
    code = main(["run", "balancer", "--sim", "--duration", "1", "--bundle", str(tmp_path / "nope.edgebundle"), "--plot", ""])
    assert code == 1
    assert "no camera-angle bundle" in capsys.readouterr().err
