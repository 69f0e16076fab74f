"""``edge record`` itself: a CAN bus recorded by the command, in its own process, on the HIL's edge_sim bus."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("mcap")
can = pytest.importorskip("can")

from edge.record.reading import read_recording  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
VAN_MAPPING = os.path.join(ROOT, "hil_sim", "data", "van.mapping.json")


def test_edge_record_writes_every_frame_of_the_bus_with_the_mapping_and_dbc(tmp_path, can_root):
    from hil_sim.devices.can_bus import EdgeSimBus

    directory = str(tmp_path / "rec")
    env = {**os.environ, "PYTHONPATH": ROOT, "EDGE_SIM_CAN_DIR": can_root}
    child = subprocess.Popen([sys.executable, "-m", "edge", "record", directory, "--interface", "edge_sim",
                              "--channel", "car", "--mapping", VAN_MAPPING, "--duration", "4", "--format", "asc"],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    channel_dir = os.path.join(can_root, "car")
    deadline = time.monotonic() + 60
    while not (os.path.isdir(channel_dir) and os.listdir(channel_dir)):   # the recorder's bus is listening
        assert child.poll() is None and time.monotonic() < deadline, child.stderr.read() if child.poll() else "slow"
        time.sleep(0.02)
    sent = [can.Message(arbitration_id=0x120 + (k % 3), data=k.to_bytes(2, "little") * 4, is_extended_id=False)
            for k in range(300)]
    with EdgeSimBus("car", root=can_root) as bus:
        for msg in sent:
            bus.send(msg)
            time.sleep(0.001)
    out, err = child.communicate(timeout=120)
    assert child.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["frames"] == len(sent) and stats["drops"] == {}
    rec = read_recording(directory)
    assert rec.unfinished == 0
    assert [(m.arbitration_id, bytes(m.data)) for m in rec.frames] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    stamps = [m.timestamp for m in rec.frames]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] < 4.0
    with open(VAN_MAPPING, "rb") as fh:
        assert rec.attachments["mapping.json"] == fh.read()
    assert b"VAN_IMU" in rec.attachments["database.dbc"]     # the mapping's DBC, so the recording replays alone
    assert any(name.endswith(".asc") for chunk in os.listdir(directory) for name in os.listdir(os.path.join(directory, chunk)))
