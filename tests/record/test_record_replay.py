"""Record a lockstep HIL run, replay it bit-identically; foreign CAN log formats; kill, rotation, budget."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("mcap")
can = pytest.importorskip("can")

from edge.apps.van_estimator import DEFAULT_BUNDLE, open_van_estimator  # noqa: E402
from edge.record import Recorder, open_log, replay_can_app  # noqa: E402
from edge.record.reading import read_recording  # noqa: E402
from edge.record.recorder import finished_chunks  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BUNDLE = os.path.join(ROOT, DEFAULT_BUNDLE)
VAN_MAPPING = os.path.join(ROOT, "hil_sim", "data", "van.mapping.json")


@pytest.fixture(scope="module")
def van_recording(tmp_path_factory):
    from hil_sim.rigs.van import run_van_sim

    directory = tmp_path_factory.mktemp("rec") / "van"
    live = run_van_sim(BUNDLE, duration_s=2.0, record=directory)
    return live, str(directory)


def test_replayed_van_estimates_are_bit_identical_to_the_live_run(van_recording):
    live, directory = van_recording
    rec = open_log(directory)
    assert len(rec.cycles) == len(live.t_s) and rec.unfinished == 0
    result = replay_can_app(open_van_estimator, BUNDLE, rec)
    assert result.identical == len(live.t_s)
    np.testing.assert_array_equal(result.valid, live.valid)
    assert result.valid.sum() > 50
    # the published values, bit for bit (held ones included: NaN before the first valid cycle)
    np.testing.assert_array_equal(result.values[result.valid], live.estimate[live.valid])
    # truth from the mapping's targets (VAN_REFERENCE): the 1e-4 rad DBC resolution of the plant's truth
    assert np.abs(result.truth[result.valid] - live.truth[live.valid]).max() <= 0.5e-4 + 1e-9
    assert result.metrics()["roll_rad"]["samples"] == int(live.valid.sum())


def test_replay_tells_a_different_model_from_the_recorded_one(van_recording):
    _, directory = van_recording
    result = replay_can_app(open_van_estimator, BUNDLE, open_log(directory), backend="onnx-fp32")
    assert result.identical < result.valid.sum()   # the live run was INT8 TFLite: FP32 ONNX differs


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".trc"])
def test_a_users_can_log_replays_in_each_format(van_recording, tmp_path, suffix):
    live, directory = van_recording
    frames = open_log(directory).frames
    path = str(tmp_path / f"drive{suffix}")
    with can.Logger(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    log = open_log(path)
    result = replay_can_app(open_van_estimator, BUNDLE, log, mapping=VAN_MAPPING)
    t_s = result.t_s + (frames[0].timestamp - log.frames[0].timestamp)   # ASC and BLF count from their start
    # cycles at 50 Hz from the log's own timestamps: the same frames per cycle as live, give or take the
    # format's time resolution, so the estimates match the live ones to far under the INT8 step
    assert result.valid.sum() >= live.valid.sum() - 2
    at = np.searchsorted(np.round(live.t_s, 4), np.round(t_s, 4))   # the live cycle of each replayed one
    assert np.array_equal(np.round(live.t_s[at], 4), np.round(t_s, 4))
    both = result.valid & live.valid[at]
    assert both.sum() > 50
    assert np.abs(result.values[both] - live.estimate[at][both]).max() < 1e-3


def test_a_missing_log_says_what_to_give(tmp_path):
    from edge.errors import EdgeValueError

    with pytest.raises(EdgeValueError, match="no recording or CAN log"):
        open_log(tmp_path / "nothing.blf")
    with pytest.raises(EdgeValueError, match="no finished chunk"):
        open_log(tmp_path)


CHILD = r"""
import sys, time, can
from edge.record import Recorder
rec = Recorder(sys.argv[1], chunk_bytes=4096)
k = 0
while True:
    rec.can_frame(can.Message(arbitration_id=0x120, data=bytes(8)), k * 0.01)
    rec.cycle(k * 0.01, {"index": k})
    k += 1
    time.sleep(0.0005)
"""


def test_a_killed_recorder_leaves_every_finished_chunk_readable(tmp_path):
    directory = str(tmp_path / "killed")
    child = subprocess.Popen([sys.executable, "-c", CHILD, directory], env={**os.environ, "PYTHONPATH": ROOT})
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if os.path.isdir(directory) and len(finished_chunks(directory)) >= 3:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the child wrote no three chunks in 60 s")
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    rec = read_recording(directory)
    # the chunk being written when the kill came; none when it landed between a chunk's rename and
    # the next one's mkdir (seen once on a loaded machine)
    assert rec.unfinished <= 1
    index = [c.record["index"] for c in rec.cycles]
    assert index == list(range(len(index))) and len(index) > 10
    assert all(len(c.frames) == 1 and c.frames[0].arbitration_id == 0x120 for c in rec.cycles)


def test_rotation_keeps_the_disk_budget(tmp_path):
    directory = str(tmp_path / "budget")
    with Recorder(directory, chunk_bytes=4096, budget_bytes=3 * 8192) as rec:
        for k in range(3000):
            rec.cycle(k * 0.01, {"index": k, "pad": "x" * 40})
            if k % 200 == 0:
                time.sleep(0.01)
    chunks = finished_chunks(directory)
    total = sum(os.path.getsize(os.path.join(c, n)) for c in chunks for n in os.listdir(c))
    assert rec.chunks_deleted > 0 and total <= 3 * 8192
    index = [c.record["index"] for c in read_recording(directory).cycles]
    assert index[-1] == 2999 and index == list(range(index[0], 3000))   # the newest kept, none missing


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    rec = Recorder(str(tmp_path / "drops"), queue_size=1)
    try:
        started = time.perf_counter()
        for k in range(20000):
            rec.cycle(k * 0.01, {"index": k})
        assert time.perf_counter() - started < 5.0   # no put blocked on the writer (a generous bound)
    finally:
        rec.close()
    assert rec.drops["/cycle"] > 0
    assert rec.drops["/cycle"] + len(read_recording(str(tmp_path / "drops")).cycles) == 20000


def test_recording_a_rig_run_on_a_foreign_mapping_is_refused_before_anything_runs(tmp_path):
    # A recording carries the rig's own mapping and DBC; a foreign mapping (several DBCs) would be recorded with
    # the wrong attachments and replay wrong, so the rig refuses it up front and writes nothing.
    from edge.errors import EdgeValueError
    from hil_sim.rigs.van import VanRig

    foreign = os.path.join(os.path.dirname(__file__), "..", "..", "hil_sim", "data", "van_vw_pq.mapping.json")
    with pytest.raises(EdgeValueError, match="record= with another mapping") as err:
        VanRig().run(DEFAULT_BUNDLE, duration_s=0.2, record=tmp_path / "rec", mapping=foreign)
    assert "edge record" in str(err.value)
    assert not (tmp_path / "rec").exists()
