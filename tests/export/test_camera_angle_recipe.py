"""The camera leaning-angle recipe and the bundles it ships.

- The data path: stored training frames are exactly what the device's Preprocessor gives; the
  metrics split errors by |θ| band as documented.
- A tiny end-to-end run of the recipe (a few hundred frames, one epoch, a narrow network) exports
  a bundle with its held-out metrics and provenance recorded.
- The guard of the shipped models: each bundle in models/ loads through edge.runtime, its TFLite
  INT8 artifact has int8 I/O, and on freshly rendered rooms whose seeds the recipe never uses, fed
  through the device's preprocessing, its lean error stays under the stated bound.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from export.recipes import camera_angle as recipe_mod
from export.recipes.camera_angle import (
    GUARD_SCENE_BASE,
    TEST_SCENE_BASE,
    TRAIN_SCENE_BASE,
    VAL_SCENE_BASE,
    Recipe,
    angle_metrics,
    device_preprocessor,
    render_frames,
    to_model_input,
)

ROOT = Path(__file__).resolve().parents[2]
# Bounds on the shipped bundles' INT8 MAE (degrees) on 200 frames of never-used rooms, leans uniform in
# ±30°, random camera conditions. The measured figures (models/README.md) sit well below them; the
# bounds leave room for the sampling error of 200 frames, not for a worse model.
SHIPPED_MAE_BOUND_DEG = {64: 1.5, 96: 1.5}  # measured on these 200 frames: 1.11° (64 px), 1.00° (96 px)


def test_stored_frames_are_exactly_the_preprocessor_output():
    from hil_sim.devices.camera import Augment, render

    rng = np.random.default_rng(3)
    pre = device_preprocessor(64)
    for k in range(3):
        image = render(math.radians(rng.uniform(-30, 30)), 128, scene_seed=GUARD_SCENE_BASE + 50 + k, augment=Augment.random(rng))
        want = pre(image).copy()
        stored = np.rint(want * 255).astype(np.uint8)
        assert np.array_equal(to_model_input(stored), want)  # bit for bit
    frames = render_frames(6, 64, GUARD_SCENE_BASE + 60, 3, np.random.default_rng(0))
    assert frames.frames.shape == (6, 64, 64, 3) and frames.frames.dtype == np.uint8
    assert list(frames.scene_seed) == [GUARD_SCENE_BASE + 60] * 3 + [GUARD_SCENE_BASE + 61] * 3
    assert np.all(np.abs(np.degrees(frames.lean_rad)) <= 30)


def test_scene_seed_ranges_never_overlap():
    r = Recipe()
    train_end = TRAIN_SCENE_BASE + math.ceil(r.train_frames / r.frames_per_scene)
    val_end = VAL_SCENE_BASE + math.ceil(r.val_frames / r.eval_frames_per_scene)
    test_end = TEST_SCENE_BASE + math.ceil(r.test_frames / r.eval_frames_per_scene)
    assert train_end <= VAL_SCENE_BASE and val_end <= TEST_SCENE_BASE and test_end <= GUARD_SCENE_BASE


def test_angle_metrics_by_band():
    true = np.radians([1.0, -3.0, 7.0, 15.0, -25.0, 30.0])
    err = np.array([0.5, -0.5, 1.0, 2.0, -1.0, 3.0])
    m = angle_metrics(true + np.radians(err), true)
    assert m["overall"]["n"] == 6
    assert m["overall"]["mae_deg"] == pytest.approx(np.mean(np.abs(err)))
    assert m["overall"]["bias_deg"] == pytest.approx(np.mean(err))
    assert m["overall"]["sigma_deg"] == pytest.approx(np.std(err))
    assert m["bands"]["0-5"]["n"] == 2 and m["bands"]["0-5"]["bias_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["bands"]["5-10"]["mae_deg"] == pytest.approx(1.0)
    assert m["bands"]["10-20"]["mae_deg"] == pytest.approx(2.0)
    assert m["bands"]["20-30"]["n"] == 2  # 30° belongs to the last band
    assert m["bands"]["20-30"]["bias_deg"] == pytest.approx(1.0)


@pytest.mark.slow
def test_training_is_deterministic_for_a_seed():
    r = Recipe(size=64, width_mult=0.25, last_channels=32, train_frames=96, val_frames=32, test_frames=32,
               calibration_frames=32, parity_frames=16, epochs=1, batch_size=32, frames_per_scene=12)
    runs = []
    for _ in range(2):
        data = recipe_mod.make_datasets(r)
        module, history = recipe_mod.train(r, data["train"], data["val"])
        runs.append((data["train"].frames, {k: v.clone() for k, v in module.state_dict().items()}, history["val_mae_deg"]))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[0][1].keys() == runs[1][1].keys()
    assert all(np.array_equal(runs[0][1][k].numpy(), runs[1][1][k].numpy()) for k in runs[0][1])
    assert runs[0][2] == runs[1][2]


@pytest.mark.slow
def test_recipe_end_to_end_tiny(tmp_path):
    pytest.importorskip("onnx2tf")
    import edge.runtime
    from edge.bundle import read_bundle

    r = Recipe(size=64, width_mult=0.25, last_channels=64, train_frames=320, val_frames=96, test_frames=96,
               calibration_frames=64, parity_frames=48, epochs=1, batch_size=32)
    out = tmp_path / "camera_angle_tiny.edgebundle"
    result = recipe_mod.build(r, out, cache_dir=tmp_path / "cache", command="python -m export.recipes.camera_angle (tiny test)",
                              edgetpu="off", gates={"int8_rmse_rel": 0.5})  # one epoch: INT8 need not track torch yet
    assert result.path == out and out.exists()
    manifest = read_bundle(out).manifest.raw
    assert manifest["inputs"][0]["shape"] == [1, 64, 64, 3] and manifest["inputs"][0]["layout"] == "NHWC"
    assert manifest["outputs"][0]["name"] == "lean_rad" and manifest["outputs"][0]["units"] == ["rad"]
    assert manifest["provenance"]["command"] == "python -m export.recipes.camera_angle (tiny test)"
    assert manifest["provenance"]["module"] == "export.models.cnn:mobilenet_v2_angle"
    assert manifest["training"]["recipe"]["train_frames"] == 320
    ev = manifest["training"]["evaluation"]
    assert set(ev) == set(recipe_mod.ARTIFACTS)
    for file in recipe_mod.ARTIFACTS:
        assert ev[file]["overall"]["n"] == 96
        assert set(ev[file]["bands"]) == {"0-5", "5-10", "10-20", "20-30"}
    # The stored metric is what the runtime gives on the same test frames.
    data = recipe_mod.make_datasets(r, tmp_path / "cache")  # read back from the cache: the same frames
    model = edge.runtime.load(out, artifact="model_int8.tflite", num_threads=1)
    x = to_model_input(data["test"].frames)
    pred = np.array([float(model(x[i:i + 1])[0, 0]) for i in range(len(x))])
    again = angle_metrics(pred, data["test"].lean_rad)
    assert again["overall"]["mae_deg"] == pytest.approx(ev["model_int8.tflite"]["overall"]["mae_deg"], abs=1e-9)
    table = recipe_mod.format_table([manifest])
    assert "| camera_angle_64 | INT8 |" in table and "0-5° MAE" in table


def _int8_io(tflite_bytes: bytes) -> list:
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_content=tflite_bytes)
    return [d["dtype"] for d in it.get_input_details() + it.get_output_details()]


@pytest.mark.parametrize("size", [64, 96])
def test_shipped_bundle_holds_its_accuracy_on_unseen_rooms(size):
    pytest.importorskip("ai_edge_litert")
    import edge.runtime
    from edge.bundle import read_bundle
    from hil_sim.devices.camera import Augment, render

    path = ROOT / "models" / f"camera_angle_{size}.edgebundle"
    bundle = read_bundle(path)
    manifest = bundle.manifest.raw
    assert manifest["inputs"][0]["shape"] == [1, size, size, 3]
    assert manifest["inputs"][0]["normalisation"] == {"kind": "standard", "mean": [0.5] * 3, "std": [0.25] * 3}
    assert manifest["provenance"]["command"].startswith(f"python -m export.recipes.camera_angle --size {size} ")
    assert _int8_io(bundle.file("model_int8.tflite")) == [np.int8, np.int8]
    assert path.stat().st_size < 8_000_000

    model = edge.runtime.load(path, num_threads=1)  # what the device loads: auto picks the INT8 TFLite on a CPU
    assert model.selection.artifact == "model_int8.tflite"
    pre = device_preprocessor(size)
    rng = np.random.default_rng(2024)
    n = 200
    true = np.radians(rng.uniform(-30, 30, n))
    pred = np.empty(n)
    for i in range(n):
        frame = render(float(true[i]), 128, scene_seed=GUARD_SCENE_BASE + i // 2, augment=Augment.random(rng))
        pred[i] = recipe_mod._lean_of(model(pre(frame)))   # one output, or (lean, log-variance)
    m = angle_metrics(pred, true)
    assert m["overall"]["mae_deg"] < SHIPPED_MAE_BOUND_DEG[size], m["overall"]
    assert abs(m["overall"]["bias_deg"]) < 0.5, m["overall"]
    assert np.corrcoef(pred, true)[0, 1] > 0.99  # the plant's sign: positive lean, positive output


@pytest.mark.slow
def test_recipe_with_photos_and_a_variance_exports_two_int8_outputs(tmp_path):
    pytest.importorskip("onnx2tf")
    from export import photos

    if not photos.available(photos.TRAINING):
        pytest.skip(photos.TRAINING.apt_line)
    import edge.runtime
    from edge.apps.balancer.inference import variance_output_for
    from edge.bundle import read_bundle

    r = Recipe(size=64, width_mult=0.25, last_channels=64, train_frames=160, val_frames=64, test_frames=64,
               calibration_frames=64, parity_frames=48, epochs=1, batch_size=32, photo_frames=96, photo_val_frames=32,
               variance=True)
    out = tmp_path / "camera_angle_var.edgebundle"
    recipe_mod.build(r, out, cache_dir=tmp_path / "cache", command="python -m export.recipes.camera_angle (tiny variance)",
                     edgetpu="off", gates={"int8_rmse_rel": 0.5})
    bundle = read_bundle(out)
    manifest = bundle.manifest.raw
    assert [o["name"] for o in manifest["outputs"]] == ["lean_rad", "lean_log_variance"]
    assert manifest["training"]["data"]["photos"]["train"]["frames"] == 96
    assert "sigma_scale" in manifest["training"]["history"]
    assert _int8_io(bundle.file("model_int8.tflite")) == [np.int8, np.int8, np.int8]   # full-integer, both outputs
    model = edge.runtime.load(out, num_threads=1)
    assert variance_output_for(model) == (1, True)
    lean, log_var = model(np.full((1, 64, 64, 3), 0.5, np.float32))
    assert np.isfinite(float(lean[0, 0])) and np.isfinite(float(log_var[0, 0]))
