"""The brake-pressure recipe: what the CAN wire does to the training signals matches cantools, and
(slow) the tiny recipe builds a bundle whose manifest the device app can run from."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cantools")


def test_can_quantiser_matches_a_cantools_round_trip():
    from export.recipes.brake_pressure import SIGNALS, can_quantiser
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    db, mapping = load_vehicle_db(), vehicle_mapping("ev_dyno")
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-1, 13, 200), rng.uniform(-100, 4000, 200), rng.uniform(-60, 150, 200),
                  rng.uniform(290, 360, 200), rng.uniform(-50, 130, 200), rng.uniform(-5, 105, 200)], axis=1)
    q = can_quantiser()(x)
    for row, qrow in zip(x, q, strict=True):
        frames: dict[str, dict[str, float]] = {}
        for name, v in zip(SIGNALS, row, strict=True):
            msg, _, sig = mapping.features[name].partition(".")
            signal = db.get_message_by_name(msg).get_signal_by_name(sig)
            frames.setdefault(msg, {})[sig] = float(np.clip(v, signal.minimum, signal.maximum))
        decoded = {}
        for msg, values in frames.items():
            m = db.get_message_by_name(msg)
            full = {s.name: values.get(s.name, 0.0) for s in m.signals}
            decoded |= {f"{msg}.{k}": v for k, v in m.decode(m.encode(full, scaling=True, strict=True)).items()}
        np.testing.assert_allclose(qrow, [decoded[mapping.features[n]] for n in SIGNALS], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_tiny_recipe_builds_a_bundle_the_device_app_accepts(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx2tf")
    import can

    import edge.runtime
    from edge.apps.brake_estimator import BrakeEstimator
    from edge.drivers.can_source import CanSource
    from export.recipes.brake_pressure import FEATURE_NAMES, RecipeConfig, build
    from hil_sim.devices.can_node import load_vehicle_db, vehicle_mapping

    out = tmp_path / "brake_tiny.edgebundle"
    result = build(RecipeConfig.tiny(), out)
    manifest = result.manifest
    assert manifest["inputs"][0]["feature_names"] == list(FEATURE_NAMES)
    assert manifest["inputs"][0]["normalisation"]["kind"] == "minmax"
    held = manifest["training"]["evaluation"]["held_out_cycles"]
    for art in ("torch_fp32", "model.onnx", "model_int8.tflite"):
        assert set(held[art]) == {"all", "braking"} and held[art]["all"]["samples"] == held["samples"] > 0
    model = edge.runtime.load(out, backend="onnx", num_threads=1)
    bus = can.Bus(interface="virtual", channel="evb-tiny")
    try:
        app = BrakeEstimator(model, CanSource(bus, load_vehicle_db(), vehicle_mapping("ev_dyno")))
        assert app.features.names == FEATURE_NAMES and app.features.layout.longest_window == 50
        app.close()
    finally:
        bus.shutdown()
