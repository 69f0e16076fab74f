"""Real photographs for the camera recipe: the two sources are disjoint and say what to install,
the evaluation's metrics, the variance head's loss and output, and fine-tuning from a shipped bundle."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from export import photos
from export.recipes import camera_angle as recipe_mod
from export.recipes.camera_photos import Z90, photo_metrics

ROOT = Path(__file__).resolve().parents[2]
needs_test_photos = pytest.mark.skipif(not photos.available(photos.TEST), reason=photos.TEST.apt_line)
needs_training_photos = pytest.mark.skipif(not photos.available(photos.TRAINING), reason=photos.TRAINING.apt_line)


def test_training_and_test_sources_share_no_package_no_file_and_no_scene():
    train, test = photos.TRAINING, photos.TEST
    assert not set(train.apt_packages) & set(test.apt_packages)
    assert not {f for f, _, _ in train.files} & {f for f, _, _ in test.files}
    assert not {s for _, s, _ in train.files} & {s for _, s, _ in test.files}
    for source in (train, test):   # each has both kinds of scene, and one scene per photo
        assert any(up for _, _, up in source.files) and not all(up for _, _, up in source.files)
        assert len({s for _, s, _ in source.files}) == len(source.files)


def test_absent_photos_raise_with_the_install_line(tmp_path, monkeypatch):
    monkeypatch.setenv(photos.ROOT_ENV, str(tmp_path))
    with pytest.raises(photos.PhotosMissing) as info:
        photos.load(photos.TEST)
    assert photos.TEST.apt_line in str(info.value)
    assert not photos.available(photos.TEST)


def test_the_validation_scenes_are_training_source_scenes_held_out():
    split = recipe_mod.photo_split_scenes(recipe_mod.Recipe())
    assert split["photo_val"] and not set(split["photo_val"]) & set(split["photo_train"])
    assert set(split["photo_val"]) | set(split["photo_train"]) == {s for _, s, _ in photos.TRAINING.files}
    with pytest.raises(ValueError):
        recipe_mod.photo_split_scenes(recipe_mod.Recipe(photo_val_scenes="aitzgorri"))   # a TEST scene


@needs_test_photos
def test_test_photos_load_as_rgb_at_the_working_size():
    loaded = photos.load(photos.TEST, scenes=["sunset", "Picture_0B"])
    assert [p.scene for p in loaded] == ["sunset", "Picture_0B"]
    for p in loaded:
        assert p.image.dtype == np.uint8 and p.image.ndim == 3 and p.image.shape[2] == 3
        assert min(p.image.shape[:2]) == photos.WORKING_SHORT_SIDE_PX
    assert [p.shows_up for p in loaded] == [True, False]


class _Photo:
    def __init__(self, scene, shows_up):
        self.scene, self.shows_up = scene, shows_up


def test_photo_metrics_slope_bias_bands_and_coverage():
    rng = np.random.default_rng(0)
    true = np.radians(rng.uniform(-30, 30, 400))
    which = np.repeat([0, 1], 200)
    scenes = [_Photo("follows", True), _Photo("blank", False)]
    sigma = np.full(400, math.radians(2.0))
    pred = np.where(which == 0, 0.9 * true + math.radians(1.0), 0.0)
    pred = pred + rng.normal(0, 1, 400) * sigma * (which == 0)      # scene 0: errors drawn from its own σ
    m = photo_metrics(pred, true, which, scenes, sigma)
    follows, blank = m["scenes"]["follows"], m["scenes"]["blank"]
    assert follows["slope"] == pytest.approx(0.9, abs=0.03) and abs(blank["slope"]) < 1e-9
    assert follows["bias_deg"] == pytest.approx(1.0, abs=0.5)
    assert m["up"]["n"] == 200 and m["up"]["scenes"] == 1          # only the scene that shows up counts
    assert set(m["bands_up"]) == {"0-5", "5-15", "15-30"}
    assert sum(b["n"] for b in m["bands_up"].values()) == 200
    want = np.mean(np.abs(pred - true)[:200] <= Z90 * sigma[:200])
    assert follows["coverage90"] == pytest.approx(want) and blank["coverage90"] < 0.5


def test_variance_loss_learns_the_residual_and_leaves_the_mean_to_smooth_l1():
    import torch
    import torch.nn.functional as F

    r = recipe_mod.Recipe(variance=True)
    y = torch.tensor([[0.3]])
    mean = torch.tensor([[0.1]], requires_grad=True)
    z = torch.tensor([[0.0]], requires_grad=True)
    loss = recipe_mod.lean_loss(F, (mean, z), y, r)
    loss.backward()
    plain = torch.tensor([[0.1]], requires_grad=True)
    F.smooth_l1_loss(plain, y, beta=r.loss_beta).backward()
    assert mean.grad.item() == pytest.approx(plain.grad.item())     # the NLL does not move the mean
    # d/dz of 0.5·(e^{-2z}·res² + 2z)·w at z = 0: w·(1 − res²) > 0, so z falls towards log |res|
    assert z.grad.item() == pytest.approx(r.nll_weight * recipe_mod.LOG_VAR_STD * 0.5 * (1 - 0.2 ** 2), rel=1e-5)


def test_the_variance_output_is_named_with_its_units():
    spec = recipe_mod.spec_for(recipe_mod.Recipe(variance=True))
    names = [o["name"] for o in spec["outputs"]]
    assert names == ["lean_rad", "lean_log_variance"]
    var = spec["outputs"][1]
    assert var["units"] == ["ln(rad^2)"]
    assert var["normalisation"]["mean"] == [pytest.approx(2 * math.log(recipe_mod.LEAN_STD_RAD))]
    assert [o["name"] for o in recipe_mod.spec_for(recipe_mod.Recipe())["outputs"]] == ["lean_rad"]


def test_fine_tuning_starts_from_the_bundles_own_function():
    import edge.runtime

    base = ROOT / "models" / "camera_angle_64.edgebundle"
    module = recipe_mod.build_module(recipe_mod.Recipe(size=64, variance=True))
    recipe_mod.load_folded_weights(module, base)
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    lean, sigma = recipe_mod.predict_torch(module, frames, with_sigma=True)
    onnx = edge.runtime.load(base, artifact="model.onnx", num_threads=1)
    x = recipe_mod.to_model_input(frames)
    want = np.array([recipe_mod._lean_of(onnx(x[i:i + 1])) for i in range(4)])  # read at once: the buffer is reused
    assert np.max(np.abs(lean - want)) < 1e-5
    assert np.isfinite(sigma).all()
    with pytest.raises(ValueError):
        recipe_mod.load_folded_weights(recipe_mod.build_module(recipe_mod.Recipe(size=64, width_mult=0.25)), base)


def test_sigma_calibration_makes_the_90_percent_interval_cover_90_percent_of_the_validation_errors():
    r = recipe_mod.Recipe(size=64, width_mult=0.25, last_channels=32, variance=True)
    module = recipe_mod.build_module(r)
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (200, 64, 64, 3), dtype=np.uint8)
    val = recipe_mod.FrameSet(frames, np.radians(rng.uniform(-30, 30, 200)).astype(np.float32), np.zeros(200, np.int64))
    def coverage():
        lean, sigma = recipe_mod.predict_torch(module, frames, with_sigma=True)
        return np.mean(np.abs(lean - val.lean_rad) <= Z90 * sigma)
    before = coverage()
    scale = recipe_mod.calibrate_sigma(module, val)
    assert coverage() == pytest.approx(0.9, abs=0.02)
    assert (scale > 1) == (before < 0.9)


@needs_test_photos
def test_the_real_photo_figures_in_models_readme_are_what_the_command_measures():
    from export.recipes.camera_photos import evaluate_photos

    result = evaluate_photos(str(ROOT / "models" / "camera_angle_64.edgebundle"), artifacts=["model_int8.tflite"])
    m = result["artifacts"]["model_int8.tflite"]
    assert result["frames"] == 300 and m["up"]["n"] == 260 and m["up"]["scenes"] == 13
    # models/README.md, "Accuracy on real photographs": 11.78 / 17.02 / +0.12, min slope -0.90
    assert m["up"]["mae_deg"] == pytest.approx(11.78, abs=0.01)
    assert m["up"]["rmse_deg"] == pytest.approx(17.02, abs=0.01)
    assert m["up"]["min_scene_slope"] == pytest.approx(-0.90, abs=0.01)
    assert sum(s.get("slope", 0) >= 0.8 for s in m["scenes"].values() if s["shows_up"]) == 5
