"""Units, sign bits and foreign DBCs in the CAN mapping: pint conversions, opendbc's real DBCs (strict
and non-strict loading, their failure messages, extended ids, CAN FD, multiplexing), `edge can check`."""

from __future__ import annotations

import glob
import json
import os

import can
import numpy as np
import pytest

from edge.drivers.can_check import check_mapping
from edge.drivers.can_mapping import LOAD_FAILURES, SignalMapping, load_database, load_mapping, strict_problems
from edge.drivers.can_source import CanSource
from edge.drivers.can_units import conversion
from edge.errors import EdgeValueError
from hil_sim.clock import SimClock
from hil_sim.devices.can_node import DATA_DIR

opendbc = pytest.importorskip("opendbc")
OPENDBC = os.path.join(os.path.dirname(opendbc.__file__), "dbc")
VW_PQ = os.path.join(OPENDBC, "vw_pq.dbc")


def _bus(name):
    return can.Bus(interface="virtual", channel=name, receive_own_messages=False)


@pytest.mark.parametrize("unit, target, gain", [
    ("km/h", "m/s", 1 / 3.6), ("kph", "m/s", 1 / 3.6), ("g", "m/s^2", 9.80665), ("m/s2", "m/s^2", 1.0),
    ("Grad/sec", "rad/s", np.pi / 180), ("deg/sek", "rad/s", np.pi / 180), ("Â°Grad", "rad", np.pi / 180),
    ("degrees", "rad", np.pi / 180), ("rpm", "rad/s", 2 * np.pi / 60), ("kPa", "bar", 0.01), ("MPa", "bar", 10.0),
    ("%", "", 0.01), ("Unit_KiloMeterPerHour", "m/s", 1 / 3.6)])
def test_dbc_unit_spellings_convert(unit, target, gain):
    k, b = conversion(unit, target)
    assert k == pytest.approx(gain) and b == 0.0


@pytest.mark.parametrize("unit, target", [("%", "rad"), ("bar", "m/s"), ("furlongs per blorp", "m/s"), ("", "m/s")])
def test_incompatible_units_are_refused(unit, target):
    with pytest.raises(EdgeValueError):
        conversion(unit, target)


def test_vw_pq_sign_bits_and_units_reach_the_model_in_si():
    db = load_database(VW_PQ, strict=False)
    mapping = SignalMapping.from_dict({"features": {
        "yaw_rate_rads": {"signal": "Bremse_5.BR5_Giergeschw", "sign": "BR5_Vorzeichen"},
        "vx_mps": "Kombi_1.Geschwindigkeit__Kombi_1_", "ay_mps2": "Bremse_2.Querbeschleunigung"}})
    units = {"yaw_rate_rads": "rad/s", "vx_mps": "m/s", "ay_mps2": "m/s^2"}
    tx, rx = _bus("pq"), _bus("pq")
    src = CanSource(rx, db, mapping, clock=SimClock(), units=units)
    b5 = db.get_message_by_name("Bremse_5")
    for negative in (1, 0):
        values = {s.name: 0 for s in b5.signals}
        values.update(BR5_Giergeschw=12.5, BR5_Vorzeichen=negative)
        tx.send(can.Message(arbitration_id=b5.frame_id, data=b5.encode(values, strict=False), is_extended_id=False))
        src.poll()
        assert src.value("yaw_rate_rads").value == pytest.approx((-1 if negative else 1) * np.radians(12.5), abs=1e-9)
    k1 = db.get_message_by_name("Kombi_1")
    tx.send(can.Message(arbitration_id=k1.frame_id, is_extended_id=False,
                        data=k1.encode({**{s.name: 0 for s in k1.signals}, "Geschwindigkeit__Kombi_1_": 90.0},
                                       strict=False)))
    b2 = db.get_message_by_name("Bremse_2")  # multiplexed: Querbeschleunigung rides page 0 of Querbeschl__TimerTic
    tx.send(can.Message(arbitration_id=b2.frame_id, is_extended_id=False,
                        data=b2.encode({**{s.name: 0 for s in b2.signals}, "Querbeschleunigung": 0.5}, strict=False)))
    src.poll()
    assert src.value("vx_mps").value == pytest.approx(25.0, abs=1e-6)
    assert src.value("ay_mps2").value == pytest.approx(0.5 * 9.80665, abs=1e-6)
    tx.shutdown(), rx.shutdown()


@pytest.mark.parametrize("negative_when", [1, 0])
def test_publish_writes_a_negative_output_as_magnitude_and_sign_bit_in_the_dbcs_units(negative_when):
    """An output whose DBC signal is a magnitude in deg/s (VW PQ's Bremse_5.BR5_Giergeschw, unsigned)
    with its sign in a separate bit (BR5_Vorzeichen): the app's publish path (CanSource.publish, what
    every CAN estimator calls) on a virtual bus, the frame decoded by cantools on the other end."""
    db = load_database(VW_PQ, strict=False)
    mapping = SignalMapping.from_dict({"features": {}, "outputs": {"yaw_rate_rads": {
        "signal": "Bremse_5.BR5_Giergeschw", "sign": {"signal": "BR5_Vorzeichen", "negative_when": negative_when}}}})
    tx, rx = _bus(f"pq-publish-{negative_when}"), _bus(f"pq-publish-{negative_when}")
    try:
        src = CanSource(tx, db, mapping, clock=SimClock(), units={"yaw_rate_rads": "rad/s"})
        b5 = db.get_message_by_name("Bremse_5")
        for yaw_rate_rads in (-0.2, 0.35):
            assert src.publish({"yaw_rate_rads": yaw_rate_rads})
            frame = rx.recv(timeout=1.0)
            assert frame is not None and frame.arbitration_id == b5.frame_id
            decoded = db.decode_message(frame.arbitration_id, frame.data, decode_choices=False)
            assert decoded["BR5_Giergeschw"] == pytest.approx(abs(np.degrees(yaw_rate_rads)), abs=0.005 + 1e-9)
            assert decoded["BR5_Vorzeichen"] == (negative_when if yaw_rate_rads < 0 else 1 - negative_when)
    finally:
        tx.shutdown(), rx.shutdown()


def test_an_unconvertible_unit_is_an_error_at_start_up_naming_entry_signal_and_units():
    db = load_database(VW_PQ, strict=False)
    mapping = SignalMapping.from_dict({"features": {"vx_mps": "Bremse_5.BR5_Bremsdruck"}})
    with pytest.raises(EdgeValueError) as err:
        CanSource(_bus("bad"), db, mapping, clock=SimClock(), units={"vx_mps": "m/s"})
    message = str(err.value)
    assert all(part in message for part in ("'vx_mps'", "Bremse_5.BR5_Bremsdruck", "'bar'", "'m/s'", "Fix:"))
    check = check_mapping(mapping, db, units={"vx_mps": "m/s"}, rate_hz=50)
    assert len(check.errors) == 1 and "'bar'" in check.errors[0]


@pytest.mark.slow  # 58 DBCs loaded twice: about 35 s
def test_opendbc_strict_and_non_strict_counts_and_every_failure_is_explained():
    files = sorted(glob.glob(os.path.join(OPENDBC, "*.dbc")))
    loaded = {True: 0, False: 0}
    for path in files:
        for strict in (True, False):
            try:
                load_database(path, strict=strict)
                loaded[strict] += 1
            except EdgeValueError as exc:
                said = str(exc)
                assert any(advice.split(".")[0][:40] in said for _, advice in LOAD_FAILURES), said
    assert (len(files), loaded[True], loaded[False]) == (58, 36, 46)
    problems = strict_problems(load_database(VW_PQ, strict=False))
    assert any("Slave_1" in p and "overlapping" in p for p in problems)
    assert strict_problems(load_database(os.path.join(OPENDBC, "ford_lincoln_base_pt.dbc"))) == []


def test_extended_id_can_fd_frames_decode_and_send():
    db = load_database(os.path.join(OPENDBC, "ford_lincoln_base_pt.dbc"))
    message = next(m for m in db.messages if m.is_extended_frame and m.is_fd
                   and any(s.length > 1 and s.multiplexer_signal is None for s in m.signals))
    signal = next(s for s in message.signals if s.length > 1 and s.multiplexer_signal is None)
    mapping = SignalMapping(features={"x": f"{message.name}.{signal.name}"})
    tx, rx = _bus("fd"), _bus("fd")
    sender = CanSource(tx, db, SignalMapping(features={}), clock=SimClock())
    receiver = CanSource(rx, db, mapping, clock=SimClock())
    lo, hi = signal.minimum or signal.offset, signal.maximum or signal.offset + 3 * signal.scale
    value = round(((lo + hi) / 2 - signal.offset) / signal.scale) * signal.scale + signal.offset
    assert sender.send(message.name, {s.name: (value if s is signal else (s.minimum or 0)) for s in message.signals})
    frame_seen = rx.recv(1.0)
    assert frame_seen.is_extended_id and frame_seen.is_fd and len(frame_seen.data) == message.length
    receiver.handle(frame_seen)
    assert receiver.value("x").value == pytest.approx(value, abs=abs(signal.scale))
    tx.shutdown(), rx.shutdown()


def test_a_mapping_can_name_a_multiplexed_signal():
    db = load_database(os.path.join(OPENDBC, "hyundai_2015_ccan.dbc"))
    message = next(m for m in db.messages if m.is_multiplexed())
    muxed = next(s for s in message.signals if s.multiplexer_ids and s.length > 1)
    check = check_mapping(SignalMapping(features={"x": f"{message.name}.{muxed.name}"}), db)
    assert check.errors == [] and muxed.multiplexer_signal in check.rows[0].mux


def test_shipped_vw_pq_copy_is_opendbc_s_and_the_van_mapping_checks_clean():
    with open(VW_PQ, "rb") as a, open(os.path.join(DATA_DIR, "vw_pq.dbc"), "rb") as b:
        assert a.read() == b.read()
    mapping = load_mapping(os.path.join(DATA_DIR, "van_vw_pq.mapping.json"))
    db = load_database(mapping.dbc, strict=mapping.strict)
    units = {"ax_mps2": "m/s^2", "ay_mps2": "m/s^2", "roll_rate_rads": "rad/s", "yaw_rate_rads": "rad/s",
             "road_wheel_angle_rad": "rad", "vx_mps": "m/s", "roll_rad": "rad", "sideslip_rad": "rad"}
    check = check_mapping(mapping, db, units=units, rate_hz=50, stale_after_s=0.05)
    assert check.errors == [] and check.ignored
    with pytest.raises(EdgeValueError, match="are overlapping"):
        load_database(mapping.dbc, strict=True)


def test_edge_can_check_prints_the_table_and_fails_on_a_mismatch(tmp_path, capsys):
    from edge.cli import main

    good = os.path.join(DATA_DIR, "van_vw_pq.mapping.json")
    assert main(["can", "check", good, "--bundle", "models/roll_sideslip.edgebundle"]) == 0
    out = capsys.readouterr().out
    assert "Grad/sec -> rad/s" in out and "BR5_Vorzeichen=1" in out and "0 errors" in out
    data = json.load(open(good))
    data["features"]["vx_mps"] = {"signal": "Bremse_5.BR5_Bremsdruck"}
    data["dbc"] = [os.path.join(DATA_DIR, f) for f in data["dbc"]]
    bad = tmp_path / "bad.mapping.json"
    bad.write_text(json.dumps(data))
    assert main(["can", "check", str(bad), "--bundle", "models/roll_sideslip.edgebundle"]) == 1
    assert "error: features['vx_mps']" in capsys.readouterr().out
