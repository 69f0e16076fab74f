"""The van app, unchanged, on a real car's DBC: the HIL ECU encodes the plant into opendbc's vw_pq.dbc
(km/h, g, Grad/sec + sign bit, steering-wheel degrees + sign bit) plus van_addon.dbc, and the
estimates match the run on the project's own DBC to within the INT8 model's output resolution."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hil_sim.devices.can_node import DATA_DIR

pytest.importorskip("ai_edge_litert")
BUNDLE = "models/roll_sideslip.edgebundle"


def _int8_output_step_rad() -> np.ndarray:
    from ai_edge_litert.interpreter import Interpreter

    from edge.bundle import read_bundle

    bundle = read_bundle(BUNDLE)
    interpreter = Interpreter(model_content=bundle.file("model_int8.tflite"))
    scale = interpreter.get_output_details()[0]["quantization"][0]
    return scale * np.array(bundle.manifest.outputs[0].normalisation.scale)


def test_van_on_vw_pq_matches_the_own_dbc_run_within_int8_resolution():
    from hil_sim.rigs.van import run_van_sim

    own = run_van_sim(BUNDLE, duration_s=3.0, backend="tflite")
    pq = run_van_sim(BUNDLE, duration_s=3.0, backend="tflite", mapping=os.path.join(DATA_DIR, "van_vw_pq.mapping.json"))
    assert pq.artifact == own.artifact == "model_int8.tflite"
    valid = own.valid & pq.valid
    assert valid.sum() >= 120 and (own.valid == pq.valid).all()
    # Inputs: each within half a step of both DBCs' resolutions, in SI (0.01 g and 0.03125 m/s² on the VW bus).
    half_steps = 0.5 * np.array([0.001 + 0.03125, 0.001 + 0.0981, 1e-4 + np.radians(0.01), 1e-4 + np.radians(0.01),
                                 1e-4 + np.radians(0.04375) / 18, 0.01 + 0.01 / 3.6])
    assert (np.abs(own.features[valid] - pq.features[valid]).max(axis=0) <= half_steps + 1e-6).all()
    assert (pq.features[valid][:, 3] < 0).any() and (pq.features[valid][:, 3] > 0).any()  # the sign bit did work
    difference = np.abs(own.estimate[valid] - pq.estimate[valid])
    step = _int8_output_step_rad()
    assert (difference.max(axis=0) <= 2 * step + 1e-9).all(), (difference.max(axis=0), step)
    assert (difference.mean(axis=0) <= 0.5 * step).all(), (difference.mean(axis=0), step)
    # The estimate went back on the bus in the add-on DBC's degrees.
    sent = ~np.isnan(pq.wire[:, 0]) & pq.valid
    np.testing.assert_allclose(pq.wire[sent, :2], np.degrees(pq.estimate[sent]), atol=0.005 + 1e-9)


def test_frame_loss_on_a_foreign_dbc_drops_the_frames_that_carry_the_imu_features():
    """--frame-loss names the rig's own VAN_IMU; on vw_pq it must drop the frame that carries those
    features there (before: it silently dropped nothing, so a fault run passed for a robust app)."""
    from edge.errors import EdgeValueError
    from hil_sim.faults import FaultSchedule
    from hil_sim.rigs.can_rig import frame_loss_faults
    from hil_sim.rigs.van import VanRig, run_van_sim

    mapping = os.path.join(DATA_DIR, "van_vw_pq.mapping.json")
    target = VanRig.lost_message_under(mapping)
    assert target != "VAN_IMU" and target in {"Bremse_8", "ADDON_IMU", "Bremse_5", "Bremse_2"}
    run = run_van_sim(BUNDLE, duration_s=3.0, backend="tflite", mapping=mapping,
                      faults=frame_loss_faults("1.0:1.0", target=target))
    lost = (run.t_s > 1.1) & (run.t_s < 2.0)
    assert not run.valid[lost].any() and run.app_stats["reasons"].get("stale input", 0) > 0
    with pytest.raises(EdgeValueError) as refused:
        run_van_sim(BUNDLE, duration_s=0.5, backend="tflite", mapping=mapping,
                    faults=FaultSchedule(frame_loss_faults("0.1:0.1", target="VAN_IMU").faults))
    assert "does not send" in str(refused.value) and target in str(refused.value)
