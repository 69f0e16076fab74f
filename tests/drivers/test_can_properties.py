"""Properties of the CAN mapping and decode path (issue 13, "stays fixed"): whatever a mapping file,
a DBC text, a frame on the bus or a value to send holds, the driver answers with the project's error
classes (or counts and drops the frame), never another exception, never a hang, and without growing.

Fast by default (``EDGE_HYPOTHESIS_EXAMPLES``, 50 cases a property); a deep run sets it higher, e.g.
``EDGE_HYPOTHESIS_EXAMPLES=5000 pytest tests/drivers/test_can_properties.py``.
"""

from __future__ import annotations

import json
import math
import os
import tracemalloc

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.drivers.can_mapping import SignalMapping, encodable_values, find_signal, load_database, load_mapping
from edge.drivers.can_source import CanSource
from edge.errors import EdgeError
from hil_sim.clock import SimClock
from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping
from tests.drivers.test_can_source import MUX_DBC, MUX_MAPPING

EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))
PROPERTY = settings(
    max_examples=EXAMPLES,
    deadline=None,  # a loaded CI machine must not fail a case on time; the module's timeout catches a hang
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
pytestmark = pytest.mark.timeout(max(60, EXAMPLES // 10))

VAN_DB = load_vehicle_db()
MUX_DB = cantools.database.load_string(MUX_DBC, database_format="dbc")

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20,
)
# A name that sometimes resolves: real MESSAGE.Signal names of the DBC mixed with made-up ones.
real_names = [f"{m.name}.{s.name}" for db in (VAN_DB, MUX_DB) for m in db.messages for s in m.signals]
signal_names = st.sampled_from(real_names) | st.text(max_size=30)


@PROPERTY
@given(data=json_values | st.dictionaries(st.sampled_from(["features", "outputs", "targets", "dbc", "stale_after_s"]), json_values))
def test_a_mapping_of_any_json_is_a_mapping_or_an_edge_error(data):
    try:
        mapping = SignalMapping.from_dict(data)
    except EdgeError:
        return
    assert all(isinstance(v, str) and v.count(".") == 1 for v in mapping.features.values())


@PROPERTY
@given(raw=st.binary(max_size=300) | st.text(max_size=300).map(str.encode) | st.integers(1, 100_000).map(lambda n: b"[" * n))
def test_a_mapping_file_of_any_bytes_is_a_mapping_or_an_edge_error(raw, tmp_path):
    path = tmp_path / "m.json"
    path.write_bytes(raw)
    try:
        load_mapping(str(path))
    except EdgeError:
        pass


@PROPERTY
@given(names=st.dictionaries(st.text(max_size=10), signal_names, min_size=1, max_size=5), db=st.sampled_from([VAN_DB, MUX_DB]))
def test_a_source_over_any_mapping_starts_or_says_which_signal_is_missing(names, db):
    with can.Bus(interface="virtual", channel="prop-map") as bus:
        try:
            src = CanSource(bus, db, SignalMapping(names), clock=SimClock())
        except EdgeError:
            return
        assert len(src.features()[0]) == len(names)
    for qualified in names.values():
        find_signal(db, qualified)  # every mapped signal exists


@settings(PROPERTY, max_examples=max(10, EXAMPLES // 5))
@given(text=st.text(max_size=400) | st.sampled_from([MUX_DBC[:n] for n in range(0, len(MUX_DBC), 37)]))
def test_a_database_of_any_text_loads_or_is_an_edge_error(text, tmp_path):
    path = tmp_path / "x.dbc"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_database(str(path))
    except EdgeError:
        pass


def frames(db):
    ids = [m.frame_id for m in db.messages]
    return st.builds(
        lambda arb, ext, data, remote, error, fd: can.Message(
            arbitration_id=arb, is_extended_id=ext, data=data, is_remote_frame=remote, is_error_frame=error,
            is_fd=fd, check=False,
        ),
        st.sampled_from(ids) | st.integers(0, 0x1FFFFFFF),
        st.booleans(),
        st.binary(max_size=64),
        st.booleans(),
        st.booleans(),
        st.booleans(),
    )


def _source(db, mapping):
    return CanSource(can.Bus(interface="virtual", channel="prop-rx"), db, mapping, clock=SimClock())


@pytest.mark.parametrize("db, mapping", [(VAN_DB, vehicle_mapping("van")), (MUX_DB, MUX_MAPPING)], ids=["van", "mux"])
@PROPERTY
@given(data=st.data())
def test_any_frame_is_decoded_or_counted_and_the_table_stays_in_the_dbc_range(db, mapping, data):
    src = _source(db, mapping)
    try:
        batch = data.draw(st.lists(frames(db), max_size=30))
        for msg in batch:
            src.handle(msg)
        s = src.stats
        assert s.frames == len(batch)
        assert s.decoded + s.unknown_id + s.bad_dlc + s.decode_errors + s.error_frames == s.frames
        for name in src.feature_names:
            v = src.value(name).value
            message, signal = find_signal(db, mapping.features[name])
            lo = -math.inf if signal.minimum is None else signal.minimum
            hi = math.inf if signal.maximum is None else signal.maximum
            assert math.isnan(v) or lo <= v <= hi
    finally:
        src.bus.shutdown()


@settings(PROPERTY, max_examples=max(5, EXAMPLES // 10))
@given(data=st.data())
def test_decoding_does_not_grow_memory(data):
    src = _source(MUX_DB, MUX_MAPPING)
    try:
        batch = data.draw(st.lists(frames(MUX_DB), min_size=50, max_size=50))
        for msg in batch:  # warm up: first-use caches of cantools and numpy
            src.handle(msg)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(20):
            for msg in batch:
                src.handle(msg)
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        assert grown < 64 * 1024, f"1000 frames grew the heap by {grown} bytes"
    finally:
        src.bus.shutdown()


odd_values = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(-(10**400), 10**400)
    | st.text(max_size=8)
    | st.none()
    | st.booleans()
    | st.lists(st.floats(), max_size=2)
    | st.binary(max_size=4)
)


@PROPERTY
@given(
    message=st.sampled_from([m for db in (VAN_DB, MUX_DB) for m in db.messages]),
    values=st.dictionaries(st.sampled_from(["Page", "Speed", "Temp", "Always", "RollAngle", "AccelX", "x"]), odd_values),
)
def test_any_values_encode_within_the_dbc_range_or_raise_an_edge_error(message, values):
    full = {s.name: values.get(s.name, 0) for s in message.signals}
    try:
        clipped = encodable_values(message, full)
    except EdgeError:
        return
    for signal in message.signals:
        if signal.name in clipped:
            v = clipped[signal.name]
            assert math.isfinite(v)
            assert signal.minimum is None or v >= signal.minimum
            assert signal.maximum is None or v <= signal.maximum
    message.encode(clipped, scaling=True, strict=False)  # cantools takes what was let through


@PROPERTY
@given(outputs=st.dictionaries(st.sampled_from(["roll_rad", "sideslip_rad", "estimate_valid", "nope"]), odd_values, max_size=3))
def test_publish_of_any_outputs_sends_or_raises_an_edge_error(outputs):
    with can.Bus(interface="virtual", channel="prop-pub") as bus:
        src = CanSource(bus, VAN_DB, vehicle_mapping("van"), clock=SimClock())
        try:
            assert src.publish(outputs) in (True, False)
        except EdgeError:
            assert src.stats.sent == 0


def test_the_strategies_reach_both_outcomes():
    """A guard on the properties themselves: a valid mapping JSON and a real frame do get through."""
    assert SignalMapping.from_dict(json.loads('{"features": {"x": "VAN_IMU.AccelX"}}')).features == {"x": "VAN_IMU.AccelX"}
    src = _source(MUX_DB, MUX_MAPPING)
    try:
        src.handle(can.Message(arbitration_id=256, is_extended_id=False, data=bytes([1, 0x90, 0x01, 9, 0, 0, 0, 0])))
        assert src.stats.decoded == 1 and src.value("temp_c").value == pytest.approx(0.0)
    finally:
        src.bus.shutdown()
