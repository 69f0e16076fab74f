"""The parity self-test: replay a bundle's ``probe.npz`` inputs and compare with the outputs the same
artifact gave at export, within the probe's tolerance. :class:`~edge.deploy.reload.ModelReloader` runs it
on every candidate model; ``edge flash`` users can run it on any loaded model::

    result = probe_check(edge.runtime.load("m.edgebundle"))
    assert result.passed, str(result)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.errors import EdgeValueError


@dataclass(frozen=True)
class ProbeResult:
    """Outcome of replaying a bundle's probe: max |difference| per output against its tolerance."""

    artifact: str  # whose expected outputs were compared
    samples: int
    max_abs_error: dict[str, float]
    tolerance: dict[str, float]
    note: str = ""

    @property
    def passed(self) -> bool:
        return all(self.max_abs_error[k] <= self.tolerance[k] for k in self.max_abs_error)

    def __str__(self) -> str:
        parts = [f"{k}: max |diff| {self.max_abs_error[k]:.3g} (tolerance {self.tolerance[k]:.3g})"
                 for k in self.max_abs_error]
        return (f"probe of {self.samples} samples vs {self.artifact}: " + "; ".join(parts)
                + (f" ({self.note})" if self.note else ""))


def _samples(array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray | None:
    """Probe samples as (N, *shape): stored either that way or stacked on a batch axis of 1."""
    array = np.asarray(array)
    if array.shape[1:] == tuple(shape):
        return array
    if shape and shape[0] == 1 and array.shape[1:] == tuple(shape[1:]):
        return array.reshape(-1, *shape)
    return None


def _default_tolerance(model: Any, index: int, expected: np.ndarray) -> float:
    spread = float(np.max(np.abs(expected))) if expected.size else 1.0
    if (model.selection.precision or "") != "int8":
        return 1e-4 + 1e-4 * spread
    # Two output quantisation steps (in output units), as kernels on another CPU may round differently.
    path = model._out[index]  # the runtime's folded dequantise: out = q * c + d, so c is one step
    return 2.0 * float(np.max(np.abs(path.c))) + 1e-6


def probe_check(model: Any, probe: dict[str, np.ndarray] | None = None) -> ProbeResult:
    """Replay the probe stored in ``model``'s bundle; raises :class:`EdgeValueError` when it cannot be run.

    Expected outputs are ``outputs/<artifact>/<output>`` of the artifact the model runs; an EdgeTPU
    artifact without its own is compared with the CPU INT8 artifact's. Tolerances come from the
    manifest's ``probe.tolerance[<artifact>][<output>]``, else 1e-4 (+1e-4 relative) for float
    artifacts and two output quantisation steps for INT8.
    """
    bundle = getattr(model, "bundle", None)
    if probe is None:
        probe = bundle.probe() if bundle is not None else None
    if probe is None:
        raise EdgeValueError("the bundle carries no probe (manifest.probe); rebuild it with `edge export`, which "
                             "stores probe.npz, or accept unprobed models with require_probe=False")
    compare, note = _compared_artifact(model, probe)
    inputs, expected, count = _probe_samples(model, probe, compare)
    manifest = model.manifest
    table = ((manifest.raw.get("probe") or {}).get("tolerance") or {}).get(compare, {}) if manifest is not None else {}
    errors = {spec.name: 0.0 for spec in model.outputs}
    for i in range(count):
        got = model(*[x[i] for x in inputs])
        got = got if isinstance(got, tuple) else (got,)
        for spec, g, exp in zip(model.outputs, got, expected, strict=True):
            err = float(np.max(np.abs(np.asarray(g, np.float64) - exp[i])))
            errors[spec.name] = max(errors[spec.name], err if np.isfinite(err) else float("inf"))
    tolerance = {}
    for j, spec in enumerate(model.outputs):
        given = table.get(spec.name) if isinstance(table, dict) else None
        tolerance[spec.name] = (float(given) if isinstance(given, (int, float))
                                else _default_tolerance(model, j, expected[j]))
    return ProbeResult(compare, count, errors, tolerance, note)


def _compared_artifact(model: Any, probe: dict[str, np.ndarray]) -> tuple[str, str]:
    """The artifact whose expected outputs the probe holds for ``model`` (its own, or for an EdgeTPU
    artifact without them the CPU artifact of its precision), and a note when it is not its own."""
    artifact = model.selection.artifact
    manifest = model.manifest
    candidates = [artifact]
    if manifest is not None:
        art = manifest.artifact(artifact)
        if art.raw.get("target") == "edgetpu" or artifact.endswith("_edgetpu.tflite"):
            candidates += [a.file for a in manifest.models if a.format == "tflite" and a.precision == art.precision
                           and a.file != artifact]
    compare = next((c for c in candidates if all(f"outputs/{c}/{o.name}" in probe for o in model.outputs)), None)
    if compare is None:
        raise EdgeValueError(f"the probe has no expected outputs for {artifact} (keys: {sorted(probe)[:8]}...); "
                             "rebuild the bundle with `edge export`")
    note = f"the EdgeTPU artifact {artifact} has no expected outputs of its own" if compare != artifact else ""
    return compare, note


def _probe_samples(model: Any, probe: dict[str, np.ndarray],
                   compare: str) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """The probe's inputs (float32) and ``compare``'s expected outputs as (N, *shape), and the N all share."""
    inputs = []
    count = None
    for spec in model.inputs:
        raw = probe.get(f"inputs/{spec.name}")
        arr = _samples(raw, spec.shape) if raw is not None else None
        if arr is None:
            raise EdgeValueError(f"probe input {spec.name!r}: expected samples of shape "
                                 f"(N, {', '.join(map(str, spec.shape))}), "
                                 f"got {None if raw is None else list(np.shape(raw))}")
        inputs.append(arr.astype(np.float32))
        count = len(arr) if count is None else min(count, len(arr))
    expected = []
    for spec in model.outputs:
        arr = _samples(probe[f"outputs/{compare}/{spec.name}"], spec.shape)
        if arr is None:
            raise EdgeValueError(f"probe output {compare}/{spec.name}: "
                                 f"expected (N, {', '.join(map(str, spec.shape))}), "
                                 f"got {list(np.shape(probe[f'outputs/{compare}/{spec.name}']))}")
        expected.append(arr)
        count = min(count, len(arr))
    if not count:
        raise EdgeValueError("the probe holds no samples")
    return inputs, expected, count
