"""Each recipe's export sets come from one function: its build hands the export exactly what
``export_sets(cfg, data)`` returns, and its ``--requantize`` regenerates them through that same function
from the config the bundle records (read back by ``from_record`` / ``config_from_record``). No training,
no simulation: the data are small synthetic arrays and the export is a spy."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from export.recipes import brake_pressure, hybrid_estimator, roll_sideslip, shared, traction_loss
from export.recipes.shared import config_from_record, jsonable, requantize_recipe
from export.train import Trained

MODELS = Path(__file__).resolve().parents[2] / "models"


def _regression_data(module, shape: tuple[int, ...], targets: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(400, *shape))
    y = rng.normal(size=(400, targets))
    return module.Datasets(x[:300], y[:300], x[300:], y[300:], {}, {"sha256": "0", "sha256_inputs_targets": "0"})


def _traction_data(seed: int = 0) -> traction_loss.Datasets:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(500, 20, 29)).astype(np.float32)
    y = rng.integers(0, 6, 500)
    return traction_loss.Datasets(x[:300], y[:300], x[300:420], y[300:420], x[420:], y[420:], np.zeros(80, int),
                                  {"sha256": "0"})


def _spy_export(monkeypatch, module) -> list[dict]:
    calls: list[dict] = []

    def export_trained(_module, _weights, _spec, calibration, evaluation, out, **_kwargs):
        calls.append({"calibration": calibration, "evaluation": evaluation, "out": Path(out)})
        return SimpleNamespace(manifest={"model": {}})

    monkeypatch.setattr(module, "export_trained", export_trained)
    return calls


def _assert_same_sets(got: tuple, want: tuple) -> None:
    for g, w in zip(got, want, strict=True):
        assert sorted(g) == sorted(w)
        for key in w:
            assert g[key].dtype == w[key].dtype and np.array_equal(g[key], w[key]), key


def _requantize_sets(monkeypatch, module, path, **kwargs):
    """What ``module.requantize(path)`` hands :func:`requantize_recipe`: (config read back, export sets)."""
    seen = {}

    def spy(path, recipe_module, config_of, export_sets, *, progress):
        recorded = json.loads(json.dumps(jsonable(seen["cfg"].to_dict())))
        cfg = config_of(recorded)
        seen["sets"] = export_sets(cfg)
        seen["module"] = recipe_module
        return Path(path)

    monkeypatch.setattr(module, "requantize_recipe", spy)
    return seen


@pytest.mark.parametrize("module, cfg, shape, targets", [
    (roll_sideslip, roll_sideslip.RecipeConfig(calibration_samples=50, parity_samples=40), (22,), 2),
    (brake_pressure, brake_pressure.RecipeConfig(calibration_samples=50, parity_samples=40), (18,), 1),
    (hybrid_estimator, hybrid_estimator.RecipeConfig(calibration_samples=50, parity_samples=40, window=8), (8, 7), 2),
    (hybrid_estimator, hybrid_estimator.RecipeConfig(task="tyre_load", calibration_samples=50, parity_samples=40,
                                                     window=8), (8, 6), 1),
], ids=["roll_sideslip", "brake_pressure", "hybrid_vehicle", "hybrid_tyre_load"])
def test_regression_build_and_requantize_take_export_sets_output(monkeypatch, tmp_path, module, cfg, shape, targets):
    pytest.importorskip("torch")
    data = _regression_data(module, shape, targets)
    # the recipe's build and requantize are its RegressionRecipe's, from its own steps
    monkeypatch.setattr(module.RECIPE, "build_datasets", lambda c, progress=None: data)
    monkeypatch.setattr(module.RECIPE, "train", lambda c, d, progress=None: Trained(None, {}, {}, {}, 0, 0.0))
    calls = _spy_export(monkeypatch, shared)
    want = module.export_sets(cfg, data)
    module.build(cfg, tmp_path / "b.edgebundle")
    assert len(calls) == 1
    _assert_same_sets((calls[0]["calibration"], calls[0]["evaluation"]), want)

    seen = _requantize_sets(monkeypatch, shared, tmp_path / "b.edgebundle")
    seen["cfg"] = cfg
    module.requantize(tmp_path / "b.edgebundle")
    assert seen["module"] == module.__name__
    _assert_same_sets(seen["sets"], want)


def test_traction_builds_and_requantize_take_export_sets_output_per_role(monkeypatch, tmp_path):
    pytest.importorskip("torch")
    cfg = traction_loss.RecipeConfig(calibration_samples=50, parity_samples=40)
    data = _traction_data()
    simulated = []
    monkeypatch.setattr(traction_loss, "build_datasets", lambda c, progress=None: simulated.append(c) or data)

    def train_classifier(name, _cfg, _x, _y, _x_val, _y_val, classes, _norm, _progress, **_kwargs):
        return traction_loss.Trained(name, None, {}, tuple(classes), {}, 0, 0.0, [1.0] * len(classes))

    monkeypatch.setattr(traction_loss, "train_classifier", train_classifier)
    monkeypatch.setattr(traction_loss, "torch_logits", lambda t, x: np.zeros((len(x), len(t.classes))))
    calls = _spy_export(monkeypatch, traction_loss)
    traction_loss.build(cfg, tmp_path)
    by_bundle = {c["out"].name: c for c in calls}
    for role, file in traction_loss.BUNDLES.items():
        want = traction_loss.export_sets(cfg, data, role)
        _assert_same_sets((by_bundle[file]["calibration"], by_bundle[file]["evaluation"]), want)
        assert "labels" in want[1]  # the F1 check runs against ground truth

    # --requantize: each bundle's role from its model name, one simulation for the three of one config
    simulated.clear()
    cache: dict = {}
    for role, file in traction_loss.BUNDLES.items():
        bundle = shutil.copy(MODELS / file, tmp_path / f"shipped_{file}")
        seen = _requantize_sets(monkeypatch, traction_loss, bundle)
        seen["cfg"] = cfg
        traction_loss.requantize(bundle, datasets=cache)
        _assert_same_sets(seen["sets"], traction_loss.export_sets(cfg, data, role))
    assert len(simulated) == 1


@pytest.mark.parametrize("cfg", [roll_sideslip.RecipeConfig(), roll_sideslip.RecipeConfig.tiny(),
                                 brake_pressure.RecipeConfig(), brake_pressure.RecipeConfig.tiny(),
                                 hybrid_estimator.RecipeConfig(), hybrid_estimator.RecipeConfig.tiny("tyre_load"),
                                 traction_loss.RecipeConfig(), traction_loss.RecipeConfig.tiny()],
                         ids=lambda c: f"{type(c).__module__.rsplit('.', 1)[-1]}-{c.version}")
def test_configs_read_back_from_their_recorded_json(cfg):
    recorded = json.loads(json.dumps(jsonable(cfg.to_dict())))
    back = type(cfg).from_record(recorded)
    assert json.loads(json.dumps(jsonable(back.to_dict()))) == recorded


@pytest.mark.parametrize("file", ["roll_sideslip.edgebundle", "brake_pressure.edgebundle",
                                  "hybrid_estimator.edgebundle", "hybrid_tyre_load.edgebundle",
                                  "traction_gru.edgebundle"])
def test_shipped_configs_read_back(file):
    from edge.bundle import read_bundle

    recipe = read_bundle(MODELS / file).manifest.raw["provenance"]["recipe"]
    module = {m.__name__: m for m in (roll_sideslip, brake_pressure, hybrid_estimator, traction_loss)}[recipe["module"]]
    cfg = module.RecipeConfig.from_record(recipe["config"])
    rebuilt = json.loads(json.dumps(jsonable(cfg.to_dict())))
    assert {k: rebuilt[k] for k in recipe["config"]} == recipe["config"]


def test_requantize_refuses_another_recipes_bundle_or_a_config_that_does_not_read_back(tmp_path):
    from export.errors import SpecError

    bundle = shutil.copy(MODELS / "brake_pressure.edgebundle", tmp_path / "b.edgebundle")
    before = Path(bundle).read_bytes()
    with pytest.raises(SpecError, match="not built by export.recipes.roll_sideslip"):
        requantize_recipe(bundle, "export.recipes.roll_sideslip", roll_sideslip.RecipeConfig.from_record,
                          lambda cfg: pytest.fail("no data for another recipe's bundle"))

    def other_seed(record):
        return config_from_record(brake_pressure.RecipeConfig, record, cycle_seed=record["cycle_seed"] + 1)

    with pytest.raises(SpecError, match=r"\['cycle_seed'\] differ"):
        requantize_recipe(bundle, "export.recipes.brake_pressure", other_seed,
                          lambda cfg: pytest.fail("no data from a config that is not the recorded one"))
    assert Path(bundle).read_bytes() == before


@pytest.mark.slow
def test_tiny_van_bundle_requantizes_from_its_recorded_config(tmp_path):
    """The whole path on a tiny grid: the recorded config (a non-default table) reads back, the data
    simulated again is the export's (the data check passes) and the rebuilt artifact meets the gates."""
    pytest.importorskip("onnx2tf")
    from edge.bundle import read_bundle

    out = tmp_path / "van.edgebundle"
    roll_sideslip.build(roll_sideslip.RecipeConfig.tiny(), out)
    before = read_bundle(out)
    roll_sideslip.requantize(out)
    after = read_bundle(out)
    assert after.manifest.raw["provenance"]["requantised"]["previous_sha256"] == before.manifest.artifact(
        "model_int8.onnx").sha256
    for name in before.files:
        if name not in ("model_int8.onnx", "probe.npz"):
            assert after.file(name) == before.file(name), name


@pytest.mark.slow
def test_tiny_traction_bundles_requantize_with_labels(tmp_path):
    pytest.importorskip("onnx2tf")
    from edge.bundle import read_bundle

    result = traction_loss.build(traction_loss.RecipeConfig.tiny(), tmp_path)
    cache: dict = {}
    for path in result.bundles.values():
        traction_loss.requantize(path, datasets=cache)
        parity = read_bundle(path).manifest.raw["parity"]["artifacts"]["model_int8.onnx"]["logits"]
        assert parity["f1_against"] == "labels"
    assert len(cache) == 1
