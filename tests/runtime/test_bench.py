"""edge bench: consistent figures, exact miss counts with an injected slow backend, CLI outputs."""

from __future__ import annotations

import json

import pytest

from edge.cli import main
from edge.runtime.bench import format_table, measure
from hil_sim.clock import SimClock


class SlowModel:
    """A model whose latency is set per call, spent on a simulated clock."""

    def __init__(self, clock, latencies_s):
        self.clock = clock
        self.latencies_s = latencies_s
        self.calls = 0

    def __call__(self, *arrays):
        self.clock.spend(self.latencies_s[self.calls % len(self.latencies_s)])
        self.calls += 1


def test_back_to_back_counts_every_call_over_budget():
    clock = SimClock()
    lat = [0.002] * 9 + [0.015]  # every 10th call takes 15 ms against a 10 ms budget
    result = measure(SlowModel(clock, lat), [()], rate_hz=100, runs=1000, warmup=0, clock=clock)
    assert result.runs == 1000
    assert result.deadline_misses == 100
    assert result.min_ms <= result.p50_ms <= result.p90_ms <= result.p99_ms <= result.p99_9_ms <= result.max_ms
    assert result.p50_ms == pytest.approx(2.0)
    assert result.max_ms == pytest.approx(15.0)
    assert not result.fits and "does NOT fit 100 Hz" in result.verdict()


def test_paced_mode_runs_at_the_rate_and_counts_lateness():
    clock = SimClock()
    lat = [0.001] * 199 + [0.025]  # one 25 ms call per 200: it and nothing else misses (skipped periods)
    model = SlowModel(clock, lat)
    result = measure(model, [()], rate_hz=100, mode="paced", runs=1000, warmup=0, clock=clock)
    assert result.deadline_misses == 5
    # Paced: 1000 calls take 1000 periods of simulated time plus the 2 skipped after each overrun.
    assert clock.now() == pytest.approx(1010 * 0.01, abs=0.011)
    assert result.fits  # p99 is 1 ms: the budget holds for 99 % of calls


def test_duration_mode_stops_on_time():
    clock = SimClock()
    result = measure(SlowModel(clock, [0.004]), [()], rate_hz=50, duration_s=1.0, warmup=2, clock=clock)
    assert result.runs == 250
    assert result.deadline_misses == 0
    assert result.budget_use_p99 == pytest.approx(0.2)
    assert "fits 50 Hz with 80.0 % headroom" in result.verdict()


def test_table_has_ratio_rows_when_comparing():
    clock = SimClock()
    a = measure(SlowModel(clock, [0.002]), [()], rate_hz=100, runs=10, warmup=0, clock=clock, name="a")
    b = measure(SlowModel(clock, [0.001]), [()], rate_hz=100, runs=10, warmup=0, clock=clock, name="b")
    table = format_table([a, b])
    assert "p50 / a" in table and "0.50x" in table


def test_cli_bench_writes_json_and_plot(mlp_bundle, tmp_path, capsys):
    path, _ = mlp_bundle
    out_json = tmp_path / "bench.json"
    out_png = tmp_path / "bench.png"
    code = main(["bench", str(path), "--runs", "300", "--warmup", "5", "--compare", "onnx,tflite-fp32,tflite-int8",
                 "--json", str(out_json), "--plot", str(out_png)])
    assert code == 0
    text = capsys.readouterr().out
    assert "p99" in text and "fits 50 Hz" in text
    data = json.loads(out_json.read_text())
    assert [r["name"] for r in data["results"]] == ["onnx-fp32", "tflite-fp32", "tflite-int8"]
    for r in data["results"]:
        assert r["runs"] == 300 and len(r["latencies_ms"]) == 300
        assert r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert r["period_ms"] == pytest.approx(20.0)
        assert r["peak_rss_mb"] > 0
    assert data["environment"]["backends"]["onnx"].startswith("onnxruntime")
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_fail_over_budget_exits_nonzero(mlp_bundle):
    # A 1 MHz budget (1 µs) cannot be met by any Python call.
    assert main(["bench", str(mlp_bundle[0]), "--runs", "50", "--rate", "1000000", "--fail-over-budget", "--quiet"]) == 3


def test_cli_bench_paced(mlp_bundle, capsys):
    assert main(["bench", str(mlp_bundle[0]), "--runs", "100", "--rate", "1000", "--mode", "paced"]) == 0
    assert "paced" in capsys.readouterr().out


def test_cli_errors_are_one_clear_line(tmp_path, capsys):
    missing = tmp_path / "nope.edgebundle"
    assert main(["bench", str(missing)]) == 1
    assert "no such bundle file" in capsys.readouterr().err
    assert main(["bench", str(missing), "--compare", "onnx,cuda"]) == 1


def test_cli_info_table_and_json(mlp_bundle, capsys):
    assert main(["info", str(mlp_bundle[0])]) == 0
    text = capsys.readouterr().out
    assert "test_mlp 0.0.1" in text and "f5" in text and "model_int8.tflite" in text
    assert main(["info", str(mlp_bundle[0]), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["model"]["name"] == "test_mlp"
