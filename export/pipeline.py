"""The export pipeline: a trained torch module -> one checked bundle.

Stages, each checked before the next (progress per stage; each stage's output captured in a log):

1. ``onnx``      — the module's export form (``export_form()`` when it has one, e.g. an unrolled GRU;
                   its parity with the trained module is measured first), traced with static shapes
                   and named inputs/outputs at the chosen opset; ``onnx.checker``; onnxruntime vs torch.
2. ``onnx_int8`` — ``onnxruntime.quantization.quantize_static``: QDQ, per-channel, calibration reader
                   over the calibration set.
3. ``tflite``    — onnx2tf -> SavedModel -> TensorFlow's converter: FP32 TFLite, and full-integer TFLite
                   (int8 I/O, every op integer, proved op by op) with a representative dataset drawn
                   from the calibration set; layouts: 2-D kept, 3-D (batch, time, features) kept,
                   4-D NCHW -> NHWC (the user-facing image layout).
4. ``edgetpu``   — ``edgetpu_compiler`` when on PATH (log kept, compiled model bundled); always a
                   compatibility report naming the first op that would fall back to the CPU.
5. ``parity``    — a provisional bundle is written and every artifact is run *through
                   ``edge.runtime.load``* (the device's code path) on the evaluation set held back
                   from calibration; metrics in output units against torch; gates; a miss fails the
                   export with no bundle written.
   ``evaluate``  — (when ``evaluate=`` is given) the task's own metrics, e.g. errors against ground
                   truth per held-out scenario, measured on the same runtime models; they become
                   the manifest's ``training.evaluation``.
6. ``bundle``    — manifest (sizes, op counts, MACs, parity, provenance, probe), probe.npz, final
                   bundle written and read back in the temporary directory, then moved into place.

Where the code lives: this module is the front (:class:`ExportOptions`, :class:`ExportResult`,
:func:`load_module`, :func:`export_bundle`, and ``_run``, which reads as the list of stages);
:mod:`export.pipeline_stages` holds one function per stage over one :class:`~export.pipeline_stages.ExportRun`
state (what flows between stages: sample sets, artifacts, files, manifest parts, runtime models);
:mod:`export.stages` holds the per-tool primitives the stages call; :mod:`export.provenance` the
manifest's provenance block.

Everything happens in a temporary directory beside the output; a failure never leaves a half
bundle, and the stage logs of a failed export are kept in ``<out>.export-logs/``.

Example::

    from export import export_bundle, ExportSpec
    result = export_bundle("export.models.mlp:roll_sideslip_mlp", ExportSpec.from_file("spec.json"),
                           calibration="calib.npz", out="models/roll_sideslip.edgebundle",
                           weights="roll_sideslip.safetensors")
    print(result.summary()["parity"])
"""

from __future__ import annotations

import importlib
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from edge.bundle import BUNDLE_SUFFIX
from edge.errors import missing_extra
from export.data import SampleSet, load_samples
from export.errors import CalibrationError, SpecError
from export.pipeline_stages import (
    Evaluate,
    ExportRun,
    Progress,
    manifest_skeleton,
    stage_bundle,
    stage_edgetpu,
    stage_onnx,
    stage_onnx_int8,
    stage_parity,
    stage_task_metrics,
    stage_tflite,
)
from export.provenance import file_sha256
from export.spec import ExportSpec, Gates
from export.stages import StageRecord

__all__ = ["Evaluate", "ExportOptions", "ExportResult", "Progress", "export_bundle", "file_sha256", "load_module"]


@dataclass
class ExportOptions:
    """Knobs of one export. Defaults suit the project's models."""

    opset: int = 17
    eval_fraction: float = 0.2  # of the calibration file, held back (the tail) when no eval set is given
    per_channel: bool = True
    activations: str = "int8"  # "int8" or "int16" (16-bit activations, 8-bit weights)
    min_calibration_samples: int = 32
    min_eval_samples: int = 16
    # evenly spaced over the calibration set; INT8 ONNX calibration time grows with it
    max_calibration_samples: int = 500
    probe_samples: int = 8
    edgetpu: str = "auto"  # "auto": compile when edgetpu_compiler is on PATH; "off": report only
    gates: Gates = field(default_factory=Gates)
    signing_key: Any = None  # an Ed25519 private key object or a PEM path
    keep_logs: Path | None = None  # copy the stage logs here, success or failure
    export_tolerance_abs: float = 1e-4  # ONNX/TFLite FP32 vs torch, model units, plus 1e-3 relative
    # Clip the quantisers' normalised calibration inputs to ±this (a standard normalisation: σ), so an
    # input's one INT8 scale resolves ordinary values when a few features have heavy tails (tails beyond
    # it saturate); None: the calibration set's own range. training_range and the envelope stay unclipped.
    calibration_clip: float | None = None

    def __post_init__(self) -> None:
        if self.activations not in ("int8", "int16"):
            raise SpecError(f"activations must be 'int8' or 'int16', got {self.activations!r}")
        if self.edgetpu not in ("auto", "off"):
            raise SpecError(f"edgetpu must be 'auto' or 'off', got {self.edgetpu!r}")
        if self.calibration_clip is not None and not self.calibration_clip > 0:
            raise SpecError(f"calibration_clip must be a positive bound in normalised units (or None), "
                            f"got {self.calibration_clip!r}")

    @property
    def quant_precision(self) -> str:
        return "int8" if self.activations == "int8" else "int16x8"


@dataclass
class ExportResult:
    """What an export produced: the bundle path, the manifest written, and per-stage timings."""

    path: Path
    manifest: dict[str, Any]
    stages: list[StageRecord]

    def summary(self) -> dict[str, Any]:
        arts = {}
        for a in self.manifest["artifacts"]:
            if a.get("role", "model") != "model":
                continue
            arts[a["file"]] = {k: a.get(k) for k in ("format", "precision", "size_bytes", "op_total", "macs")}
            arts[a["file"]]["parity"] = a.get("parity")
        return {
            "ok": True,
            "bundle": str(self.path),
            "model": self.manifest["model"],
            "stages": [{"name": s.name, "seconds": round(s.seconds, 3), "ok": s.ok} for s in self.stages],
            "artifacts": arts,
            "edgetpu": self.manifest["parity"].get("edgetpu"),
        }


# --------------------------------------------------------------------------------------------------
# Module loading
# --------------------------------------------------------------------------------------------------


def load_module(target: Any, weights: str | os.PathLike | None = None, factory_kwargs: Mapping[str, Any] | None = None):
    """A torch module from ``package.module:factory`` (called with ``factory_kwargs``) or as given,
    with ``weights`` (safetensors, or a state_dict file read with ``torch.load(weights_only=True)``,
    which refuses arbitrary pickled objects) loaded strictly."""
    try:
        import torch
    except ImportError as exc:
        raise missing_extra("torch", "export", exc) from exc
    if isinstance(target, str):
        if ":" not in target:
            raise SpecError(f"model {target!r}: expected 'package.module:factory'")
        mod_name, attr = target.split(":", 1)
        try:
            factory = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as exc:
            raise SpecError(f"model {target!r} could not be imported ({exc})") from exc
        module = factory(**dict(factory_kwargs or {}))
    else:
        module = target
    if not isinstance(module, torch.nn.Module):
        raise SpecError(f"model: expected a torch.nn.Module, got {type(module).__name__}")
    if weights is not None:
        path = Path(weights)
        if not path.exists():
            raise SpecError(f"weights file {path} does not exist")
        if path.suffix == ".safetensors":
            try:
                from safetensors.torch import load_file
            except ImportError as exc:
                raise missing_extra("safetensors", "export", exc) from exc
            state = load_file(str(path))
        else:
            try:
                state = torch.load(str(path), map_location="cpu", weights_only=True)
            except Exception as exc:
                raise SpecError(f"weights {path}: not a plain state_dict ({exc}); "
                                "save with safetensors or torch.save(state_dict)") from exc
        try:
            module.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise SpecError(f"weights {path} do not fit {type(module).__name__}: {exc}") from exc
    return module.eval()



# --------------------------------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------------------------------


def export_bundle(
    model: Any,
    spec: ExportSpec | Mapping[str, Any] | str | os.PathLike,
    calibration: Any,
    out: str | os.PathLike,
    *,
    weights: str | os.PathLike | None = None,
    factory_kwargs: Mapping[str, Any] | None = None,
    evaluation: Any = None,
    options: ExportOptions | None = None,
    progress: Progress | None = None,
    provenance: Mapping[str, Any] | None = None,
    evaluate: Evaluate | None = None,
) -> ExportResult:
    """Export ``model`` (a module, or ``package.module:factory``) to a bundle at ``out``.

    ``calibration``/``evaluation``: a .npy/.npz/.parquet path, an array or a dict of arrays, in
    physical units and the user-facing layout. Without ``evaluation``, the tail ``eval_fraction`` of
    the calibration samples is held back for parity. ``evaluate`` (optional) measures the task
    itself: once the gates pass it is called with ``{artifact file: edge.runtime Model}`` (each
    artifact loaded from the provisional bundle through the device runtime; a call returns reused
    buffers, copy them) and returns a JSON-able dict stored as the manifest's ``training.evaluation``
    (e.g. errors against ground truth per held-out scenario). Raises :class:`SpecError`,
    :class:`CalibrationError`, :class:`TraceError`, :class:`StageError` or :class:`ParityGateError`;
    in every case nothing is written at ``out``.
    """
    options = options or ExportOptions()
    if not isinstance(spec, ExportSpec):
        spec = ExportSpec.from_file(spec) if isinstance(spec, (str, os.PathLike)) else ExportSpec.from_dict(spec)
    out = Path(out)
    if out.suffix != BUNDLE_SUFFIX:
        raise SpecError(f"output {out}: expected a {BUNDLE_SUFFIX} file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _msg: None)

    # Checks that need no converter, before any work.
    calib, evalset = _sample_sets(spec, calibration, evaluation, options)
    module = load_module(model, weights, factory_kwargs)

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.export-", dir=out.parent))
    logdir = tmp / "logs"
    try:
        run = ExportRun(module, spec, calib, evalset, options, tmp, say, model_ref=model, weights=weights,
                        extra_provenance=provenance, evaluate=evaluate)
        result = _run(run, out)
        if options.keep_logs is not None:
            _copy_logs(logdir, Path(options.keep_logs))
        return result
    except BaseException:
        if logdir.exists():
            kept = (Path(options.keep_logs) if options.keep_logs is not None
                    else out.with_name(out.name + ".export-logs"))
            _copy_logs(logdir, kept)
            say(f"export failed; stage logs kept in {kept}")
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run(run: ExportRun, out: Path) -> ExportResult:
    """The stages in order (:mod:`export.pipeline_stages`), each checked before the next."""
    stage_onnx(run)
    stage_onnx_int8(run)
    stage_tflite(run)
    stage_edgetpu(run)
    manifest_skeleton(run)
    stage_parity(run)
    if run.evaluate is not None:
        stage_task_metrics(run)
    stage_bundle(run, out)
    run.say(f"[bundle] wrote {out} ({out.stat().st_size} bytes)")
    return ExportResult(out, run.bundle.manifest.to_dict(), run.records)


def _sample_sets(spec: ExportSpec, calibration: Any, evaluation: Any,
                 options: ExportOptions) -> tuple[SampleSet, SampleSet]:
    """(calibration, evaluation) sets, the evaluation one held back from calibration; the calibration
    set thinned evenly to ``max_calibration_samples``."""
    if evaluation is None:
        at_least = options.min_calibration_samples + options.min_eval_samples
        samples = load_samples(calibration, spec, "calibration", at_least)
        calib, evalset = samples.split_tail(options.eval_fraction)
    else:
        calib = load_samples(calibration, spec, "calibration", options.min_calibration_samples)
        evalset = load_samples(evaluation, spec, "evaluation", options.min_eval_samples)
    if len(calib) < options.min_calibration_samples or len(evalset) < options.min_eval_samples:
        raise CalibrationError(f"after holding back the evaluation set: {len(calib)} calibration and {len(evalset)} "
                               f"evaluation samples; need {options.min_calibration_samples} and "
                               f"{options.min_eval_samples}")
    if len(calib) > options.max_calibration_samples:
        pick = np.linspace(0, len(calib) - 1, options.max_calibration_samples).round().astype(int)
        calib = calib.take(pick)
    return calib, evalset


def _copy_logs(logdir: Path, dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(logdir, dest)
