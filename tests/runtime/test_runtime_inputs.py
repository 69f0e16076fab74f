"""The runtime's input path under bad inputs, shared threads and out-of-range values (issue 13 items 10,
11, 15), and a property suite (hypothesis): any input gives an answer or an InputError, nothing else."""

from __future__ import annotations

import logging
import os
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import edge.runtime as rt
from edge.errors import BundleError, EdgeError, EdgeValueError, InputError, OperationError
from tests.model_factory import reversioned_bundle

EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))
BACKENDS = [("onnx", None), ("tflite", "int8"), ("tflite", "fp32")]


@pytest.fixture(scope="module")
def models(mlp_bundle):
    path, _mlp = mlp_bundle
    loaded = {f"{b}-{p}": rt.load(path, backend=b, precision=p) for b, p in BACKENDS}
    yield loaded
    for m in loaded.values():
        m.close()


# -- item 10: bad inputs are InputError, a closed model an OperationError -----------------------------


@pytest.mark.parametrize("backend,precision", BACKENDS)
@pytest.mark.parametrize("bad", [
    pytest.param(["a", "b", "c", "d", "e", "f"], id="strings"),
    pytest.param([[1.0, 2.0], [1.0, 2.0, 3.0]], id="ragged"),
    pytest.param([10**400, 0, 0, 0, 0, 0], id="huge int"),
    pytest.param([1j, 0, 0, 0, 0, 0], id="complex"),
    pytest.param(np.str_("abc"), id="numpy string"),
    pytest.param([None] * 6, id="nones"),
])
def test_bad_inputs_are_input_errors_with_a_message(mlp_bundle, backend, precision, bad):
    with rt.load(mlp_bundle[0], backend=backend, precision=precision) as model:
        with pytest.raises(InputError, match="input 'features': expected"):
            model(bad)


@pytest.mark.parametrize("backend,precision", BACKENDS)
def test_a_call_after_close_is_an_operation_error(mlp_bundle, backend, precision):
    model = rt.load(mlp_bundle[0], backend=backend, precision=precision)
    model(np.zeros(6, np.float32))
    model.close()
    with pytest.raises(OperationError, match="closed"):
        model(np.zeros(6, np.float32))
    model.close()  # twice is fine


@pytest.mark.parametrize("value", ["abc", "0", "-2", "1.5"])
def test_a_bad_edge_num_threads_is_refused_saying_what_it_wants(mlp_bundle, monkeypatch, value):
    monkeypatch.setenv("EDGE_NUM_THREADS", value)
    with pytest.raises(EdgeValueError, match="EDGE_NUM_THREADS: expected a positive whole number"):
        rt.load(mlp_bundle[0], backend="onnx")


# -- item 11: one model, many threads -------------------------------------------------------------------


@pytest.mark.parametrize("backend,precision", BACKENDS)
def test_threads_sharing_a_model_each_get_their_own_answer(mlp_bundle, rng, backend, precision):
    path, mlp = mlp_bundle
    n_threads, n_calls = 4, 300
    with rt.load(path, backend=backend, precision=precision) as model:
        inputs = [mlp.sample_inputs(n_calls, np.random.default_rng(t)) for t in range(n_threads)]
        expected = [np.stack([model(x).copy() for x in xs]) for xs in inputs]  # one thread, one at a time
        wrong, errors = [0] * n_threads, []
        start = threading.Barrier(n_threads)

        def worker(t: int) -> None:
            try:
                start.wait(10)
                for i, x in enumerate(inputs[t]):
                    y = model(x)
                    # hold the result a moment, as a caller would, while the other threads call
                    if not np.array_equal(y, expected[t][i]):
                        wrong[t] += 1
            except Exception as exc:  # noqa: BLE001 - collected and reported below
                errors.append(exc)

        threads = [threading.Thread(target=worker, args=(t,)) for t in range(n_threads)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        assert not errors, errors
        assert wrong == [0] * n_threads
        assert model.calls == n_threads * n_calls * 2


# -- item 15: the range guard ---------------------------------------------------------------------------


def _with_training_range(mlp_bundle, tmp_path, low, high):
    def edit(manifest):
        manifest["inputs"][0]["training_range"] = {"min": list(low), "max": list(high)}

    return reversioned_bundle(mlp_bundle[0], tmp_path / "ranged.edgebundle", "0.0.2", edit=edit)


def test_the_range_guard_flags_inputs_outside_the_recorded_training_range(mlp_bundle, tmp_path, caplog):
    _path, mlp = mlp_bundle
    low, high = (mlp.mean - 2 * mlp.std).tolist(), (mlp.mean + 2 * mlp.std).tolist()
    bundle = _with_training_range(mlp_bundle, tmp_path, low, high)
    with rt.load(bundle, backend="tflite", precision="int8", range_guard="flag") as model:
        (r,) = model.input_ranges.values()
        assert r.source == "manifest training_range" and r.low == pytest.approx(low)
        inside = np.asarray(mlp.mean, np.float32)
        model(inside)
        assert not model.out_of_range and model.range_stats.calls_out_of_range == 0
        x = inside.copy()
        x[2] = 1e6  # a roll rate of 1e6: INT8 saturates silently, FP32 returns nonsense
        model(x)
        assert model.out_of_range and model.range_stats.calls_out_of_range == 1
        assert model.range_stats.by_feature == {"f2": 1}
        edge_of_margin = inside.copy()
        edge_of_margin[0] = high[0] + 0.05 * (high[0] - low[0])  # inside the default 10 % margin
        model(edge_of_margin)
        assert not model.out_of_range and model.range_stats.calls == 3
    with rt.load(bundle, backend="onnx", range_guard="raise") as model:
        with pytest.raises(InputError, match=r"feature\(s\) \['f2'\] outside the range"):
            model(x)
    with rt.load(bundle, backend="onnx", range_guard="warn") as model, caplog.at_level(logging.WARNING):
        model(x)
        model(x)
    warned = [rec for rec in caplog.records if "outside the range" in rec.getMessage()]
    assert len(warned) == 1 and "f2" in warned[0].getMessage()  # once per feature, not per call


def test_without_a_recorded_range_the_guard_uses_the_normalisation_and_says_so(mlp_bundle):
    path, mlp = mlp_bundle
    with rt.load(path, backend="onnx", range_guard="flag", range_margin=0.0) as model:
        (r,) = model.input_ranges.values()
        assert "standard normalisation" in r.source
        np.testing.assert_allclose(r.low, mlp.mean - 6 * mlp.std, rtol=1e-6)
        x = np.asarray(mlp.mean, np.float32).copy()
        x[1] = mlp.mean[1] + 7 * mlp.std[1]
        model(x)
        assert model.out_of_range
    with rt.load(path, backend="onnx") as model:  # the guard is opt-in: off, nothing counted
        model(x)
        assert not model.out_of_range and model.range_stats is None


def test_the_range_guard_options_are_checked(mlp_bundle, tmp_path):
    with pytest.raises(EdgeValueError, match="range_guard"):
        rt.load(mlp_bundle[0], backend="onnx", range_guard="loud")
    with pytest.raises(EdgeValueError, match="range_margin"):
        rt.load(mlp_bundle[0], backend="onnx", range_guard="flag", range_margin=-1)
    bad = _with_training_range(mlp_bundle, tmp_path, [1.0] * 6, [0.0] * 6)
    with pytest.raises(BundleError, match="training_range"):
        rt.load(bad, backend="onnx", range_guard="flag")


# -- stays fixed: any input gives an answer or an InputError ------------------------------------------

_scalars = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**500, 10**500),
                     st.text(max_size=3),
                     st.none(), st.booleans(), st.complex_numbers(max_magnitude=1e3), st.binary(max_size=3))
_inputs = st.one_of(
    _scalars,
    st.lists(_scalars, max_size=8),
    st.lists(st.lists(_scalars, max_size=7), max_size=3),
    st.recursive(_scalars, lambda inner: st.lists(inner, max_size=3) | st.tuples(inner, inner), max_leaves=10),
    hnp.arrays(st.sampled_from([np.float32, np.float64, np.float16, np.int8, np.int64, np.bool_, np.complex64]),
               hnp.array_shapes(max_dims=3, max_side=7)),
    hnp.arrays(object, st.sampled_from([(6,), (1, 6)]), elements=_scalars),
    hnp.arrays(np.float64, st.sampled_from([(6,), (1, 6)]), elements=st.floats(width=64)),
    hnp.arrays(np.float32, st.sampled_from([(6,), (1, 6)]), elements=st.floats(width=32)),
)


@pytest.mark.parametrize("name", [f"{b}-{p}" for b, p in BACKENDS])
def test_any_input_gives_an_answer_or_an_input_error(models, name):
    model = models[name]

    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(x=_inputs)
    def call(x):
        try:
            y = model(x)
        except InputError as exc:
            assert str(exc)
            return
        assert y.shape == (1, 2) and np.isfinite(y).all()

    call()
    assert isinstance(InputError("x"), EdgeError)
