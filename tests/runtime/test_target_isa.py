"""Target-ISA counts: the QEMU plugin builds, counts a known loop in the aarch64 guest exactly and
repeatably, and edge bench prints the guest rows. Skips when qemu-aarch64, gcc or the arm64 rootfs is
missing (.ci/aarch64.sh provides them; the rootfs is found at $EDGE_AARCH64_ROOTFS or its cache)."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import pytest

from edge.runtime.target_isa import Guest, build_plugin, parse_plugin_output, run_guest

REPO = Path(__file__).resolve().parents[2]


def _guest(tmp_path) -> Guest:
    if platform.machine() in ("aarch64", "arm64"):
        pytest.skip("already on aarch64 (e.g. the emulated lane itself): the counts are taken from an x86 host")
    guest = Guest(cache_dir=tmp_path / "plugin")
    why = guest.missing()
    if why is not None:
        pytest.skip(why)
    return guest


LOOP = """
import json
from edge.runtime.target_isa import count_calls
def f():
    pass
for _ in range(300):  # warm-up, not counted: the interpreter specialises the loop on its first runs
    f()
for n in (1000, 2000, 3000):
    count_calls(f, n)
print(json.dumps("counted"))
"""


def test_plugin_output_is_parsed_per_region():
    text = "region 12\ntb 4000a0 3 4\nregion 7\n"
    assert parse_plugin_output(text) == [{"insns": 12, "tbs": [(0x4000A0, 3, 4)]}, {"insns": 7, "tbs": []}]


def test_a_known_loop_counts_in_proportion_to_its_length_and_repeats_exactly(tmp_path):
    guest = _guest(tmp_path)
    assert build_plugin(guest).exists()
    first, stdout = run_guest(guest, "cortex-a72", ["-c", LOOP])
    assert json.loads(stdout) == "counted"
    counts = [r["insns"] for r in first]
    assert len(counts) == 3
    per_1000 = counts[1] - counts[0]
    # each 1000 more calls cost the same, but for the first region's one-off costs (~0.2 % here)
    assert counts[2] - counts[1] == pytest.approx(per_1000, rel=1e-2)
    assert 20_000 < per_1000 < 5_000_000  # tens to thousands of instructions per Python call
    again, _ = run_guest(guest, "cortex-a72", ["-c", LOOP])
    assert [r["insns"] for r in again] == counts  # deterministic: same process, same count


def test_translation_blocks_add_up_to_the_region(tmp_path):
    guest = _guest(tmp_path)
    regions, _ = run_guest(guest, "cortex-a72", ["-c", LOOP], tbs=True)
    for region in regions:
        assert sum(n * execs for _, n, execs in region["tbs"]) == region["insns"]


@pytest.mark.slow
def test_edge_bench_prints_guest_instructions_per_call(tmp_path, capsys):
    _guest(tmp_path)
    from edge.cli import main

    out_json = tmp_path / "bench.json"
    code = main(["bench", str(REPO / "models/roll_sideslip.edgebundle"), "--compare", "tflite-int8", "--runs", "20",
                 "--quiet", "--target-isa", "cortex-a72", "--json", str(out_json)])
    assert code == 0
    out = capsys.readouterr().out
    assert "guest insns/call cortex-a72" in out and "raw invoke cortex-a72" in out
    counts = json.loads(out_json.read_text())["target_isa"]["cortex-a72"]["model_int8.tflite"]
    assert 0 < counts["raw_insns_per_call"] < counts["edge_insns_per_call"]
