"""The conversion stages: torch -> ONNX, ONNX -> INT8 ONNX, ONNX -> FP32 + full-INT8 TFLite.

Each stage takes *model-side* arrays (normalised, in the module's layout, batch stacked on axis 0)
and bytes, and returns bytes; the pipeline (:mod:`export.pipeline`) checks each result before the
next stage runs. Converters are imported lazily: a missing one is an ``UnavailableError`` naming the
``export`` extra. Every stage's stdout/stderr (onnx2tf and TensorFlow are noisy, partly from C++)
is captured at the file-descriptor level into the stage's log.

Example::

    with stage_log("onnx", logdir) as log:
        onnx_bytes = export_onnx(module, spec, example_inputs, opset=17)
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from edge.errors import EdgeError, missing_extra
from export.errors import SpecError, StageError, TraceError
from export.spec import ExportSpec, channels_last, layout_perm

# --------------------------------------------------------------------------------------------------
# Stage logging
# --------------------------------------------------------------------------------------------------


@dataclass
class StageRecord:
    name: str
    log_path: Path
    seconds: float = 0.0
    ok: bool = False
    info: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def note(self, message: str) -> None:
        """A progress line for the user; shown when the stage ends (stage output itself goes to the log)."""
        self.notes.append(message)


@contextlib.contextmanager
def stage_log(name: str, logdir: Path, records: list[StageRecord] | None = None,
              progress: Callable[[str], None] | None = None) -> Iterator[StageRecord]:
    """Run a stage with its output captured into ``logdir/<name>.log``; time it; turn a crash
    (any exception that is not already an edge error, or a converter's ``sys.exit``) into
    :class:`StageError` naming the stage and the log."""
    logdir.mkdir(parents=True, exist_ok=True)
    record = StageRecord(name, logdir / f"{name}.log")
    if records is not None:
        records.append(record)
    if progress:
        progress(f"[{name}] started")
    start = time.perf_counter()
    try:
        with _capture_output(record.log_path):
            yield record
    except EdgeError:
        record.seconds = time.perf_counter() - start
        if progress:
            for line in record.notes:
                progress(f"[{name}] {line}")
            progress(f"[{name}] failed after {record.seconds:.1f} s (log: {record.log_path})")
        raise
    except (Exception, SystemExit) as exc:
        record.seconds = time.perf_counter() - start
        if progress:
            progress(f"[{name}] crashed after {record.seconds:.1f} s (log: {record.log_path})")
        with open(record.log_path, "a") as fh:
            import traceback

            fh.write("\n--- edge export: stage crashed ---\n")
            traceback.print_exception(type(exc), exc, exc.__traceback__, file=fh)
        detail = f"{type(exc).__name__}: {exc}" if not isinstance(exc, SystemExit) else f"the converter exited (code {exc.code})"
        raise StageError(name, f"{detail}; last log lines:\n{_tail(record.log_path)}", record.log_path) from exc
    record.seconds = time.perf_counter() - start
    record.ok = True
    if progress:
        for line in record.notes:
            progress(f"[{name}] {line}")
        progress(f"[{name}] done in {record.seconds:.1f} s")


def _tail(path: Path, lines: int = 12) -> str:
    try:
        text = path.read_text(errors="replace").rstrip().splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line[:200] for line in text[-lines:])


@contextlib.contextmanager
def _capture_output(log_path: Path) -> Iterator[None]:
    """Send fd 1/2 and sys.stdout/sys.stderr into ``log_path`` for the duration, then restore."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    with open(log_path, "a", buffering=1) as fh:
        saved = []
        try:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(fh.fileno(), fd)
                except OSError:  # no such fd (embedded interpreters): Python-level capture still works
                    pass
            with contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
                yield
        finally:
            with contextlib.suppress(Exception):
                fh.flush()
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)


# --------------------------------------------------------------------------------------------------
# Stage 1: torch -> ONNX
# --------------------------------------------------------------------------------------------------


def torch_forward(module, spec: ExportSpec, feeds: Mapping[str, np.ndarray], batch: int = 256) -> list[np.ndarray]:
    """Run a torch module on model-side arrays (stacked samples), returning outputs in spec order."""
    import torch

    n = len(next(iter(feeds.values())))
    chunks: list[list[np.ndarray]] = []
    with torch.no_grad():
        for start in range(0, n, batch):
            args = [torch.from_numpy(np.ascontiguousarray(feeds[t.name][start:start + batch], dtype=np.float32)) for t in spec.inputs]
            out = module(*args)
            outs = list(out) if isinstance(out, (tuple, list)) else [out]
            if len(outs) != len(spec.outputs):
                raise SpecError(f"the module returns {len(outs)} output(s) but the spec lists {len(spec.outputs)} "
                                f"({[t.name for t in spec.outputs]}); make them match")
            if not all(isinstance(o, torch.Tensor) for o in outs):
                raise TraceError(f"the module returns {[type(o).__name__ for o in outs]}; forward() must return "
                                 "a tensor (or a tuple of tensors), one per spec output")
            chunks.append([o.detach().cpu().numpy().astype(np.float32) for o in outs])
    return [np.concatenate([c[j] for c in chunks], axis=0) for j in range(len(spec.outputs))]


def export_onnx(module, spec: ExportSpec, example: Mapping[str, np.ndarray], opset: int) -> bytes:
    """Trace ``module`` (its export form) to ONNX with static shapes and named inputs/outputs, then
    ``onnx.checker`` it. ``example`` holds one model-side sample per input (batch 1)."""
    try:
        import onnx
        import torch
    except ImportError as exc:
        raise missing_extra("torch and onnx", "export", exc) from exc
    args = tuple(torch.from_numpy(np.ascontiguousarray(example[t.name], dtype=np.float32)) for t in spec.inputs)
    buf = io.BytesIO()
    try:
        with torch.no_grad():
            torch.onnx.export(
                module, args, buf,
                input_names=[t.name for t in spec.inputs],
                output_names=[t.name for t in spec.outputs],
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,  # the TorchScript tracer: static shapes, no onnxscript needed
            )
    except Exception as exc:
        raise TraceError(
            f"torch.onnx.export could not trace {type(module).__name__} ({type(exc).__name__}: {str(exc)[:600]}). "
            "The module's forward must take only tensors of the spec's shapes and avoid data-dependent Python "
            "control flow; recurrent modules should provide export_form() (see export.models.recurrent)."
        ) from exc
    model_bytes = buf.getvalue()
    model = onnx.load_from_string(model_bytes)
    for kind, values, plans in (("input", model.graph.input, spec.inputs), ("output", model.graph.output, spec.outputs)):
        if len(values) != len(plans):
            raise SpecError(f"the ONNX graph has {len(values)} {kind}(s) {[v.name for v in values]} but the spec lists "
                            f"{[t.name for t in plans]}; an input the module ignores is dropped by the tracer")
        for value, plan in zip(values, plans, strict=True):
            dims = value.type.tensor_type.shape.dim
            if any(d.dim_param or d.dim_value <= 0 for d in dims):
                raise SpecError(f"ONNX {kind} {value.name!r} has dynamic shape {[d.dim_param or d.dim_value for d in dims]}; "
                                "the device graph must be static")
            got = tuple(d.dim_value for d in dims)
            want = plan.module_shape if kind == "input" else plan.shape
            if got != tuple(want):
                raise SpecError(f"ONNX {kind} {value.name!r} has shape {got}, the spec says {tuple(want)}")
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as exc:
        raise StageError("onnx", f"onnx.checker rejected the exported graph: {exc}") from exc
    return model_bytes


# --------------------------------------------------------------------------------------------------
# Stage 2: ONNX -> INT8 ONNX (QDQ, static)
# --------------------------------------------------------------------------------------------------


#: How the INT8 ONNX artifact is quantised, and why (recorded in the manifest's ``quantisation``).
#: U8U8: uint8 activations and uint8 (per-channel, asymmetric) weights. onnxruntime's x86-64 kernels
#: run U8S8 (and S8S8, shifted to U8S8) through VPMADDUBSW on AVX2 / AVX-512 hosts without VNNI,
#: whose int16 pair sums saturate: the camera CNN's INT8 ONNX then answered 0.0086 rad RMS away
#: from FP32 on an AVX2 host against 0.0035 without saturation, and its probe failed there. U8U8
#: widens to int16 before multiplying, so no kernel saturates: the integer sums are exact on AVX2,
#: AVX-512-VNNI, SSE4.1 and ARM alike, and the outputs were bit-identical on AVX2 and SSE4.1 (QEMU
#: ``-cpu Nehalem``). reduce_range (7-bit weights) also avoids the saturation but cost accuracy
#: (0.0051 rad). onnxruntime's quantisation docs name both remedies.
ONNX_INT8_SCHEME = {
    "scheme": "U8U8",
    "activations_dtype": "uint8",
    "weights_dtype": "uint8",
    "why": "no kernel saturates (x86 U8S8/S8S8 use VPMADDUBSW without VNNI, which can saturate): the same "
           "integer result on AVX2, AVX-512-VNNI and ARM",
}


def onnx_quantisation_record(activations: str) -> dict[str, Any]:
    """What the INT8 ONNX artifact's manifest entry says of its quantisation scheme (16-bit activations
    keep int8 weights: see :func:`quantize_onnx`)."""
    if activations == "int16":
        return {"scheme": "S16S8", "activations_dtype": "int16", "weights_dtype": "int8"}
    return dict(ONNX_INT8_SCHEME)


def measured_on() -> dict[str, str]:
    """The machine and integer-kernel class a parity figure was measured on (``parity.measured_on``)."""
    import platform

    from edge.runtime.cpu import kernel_class

    try:
        import onnxruntime

        ort_version = onnxruntime.__version__
    except ImportError:
        ort_version = "not installed"
    return {"machine": platform.machine(), "kernel_class": kernel_class(), "onnxruntime": ort_version}


def quantize_onnx(onnx_path: Path, out_path: Path, calib: Mapping[str, np.ndarray], per_channel: bool,
                  activations: str = "int8") -> bytes:
    """``onnxruntime.quantization.quantize_static`` in QDQ format, per-channel weights by default,
    MinMax calibration over ``calib`` (model-side arrays). 8-bit activations use
    :data:`ONNX_INT8_SCHEME` (U8U8, the same answer on every CPU kernel); 16-bit activations keep
    int8 weights (those Q/DQ pairs are not fused into integer kernels, so no VPMADDUBSW path exists)."""
    try:
        from onnxruntime.quantization import (
            CalibrationDataReader,
            CalibrationMethod,
            QuantFormat,
            QuantType,
            quantize_static,
        )
    except ImportError as exc:
        raise missing_extra("onnxruntime (quantization tools)", "export", exc) from exc

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            n = len(next(iter(calib.values())))
            self._it = iter({k: v[i:i + 1].astype(np.float32) for k, v in calib.items()} for i in range(n))

        def get_next(self):
            return next(self._it, None)

    extra: dict[str, Any] = {}
    act_type, weight_type = QuantType.QUInt8, QuantType.QUInt8
    if activations == "int16":
        act_type, weight_type = QuantType.QInt16, QuantType.QInt8
        extra["UseQDQContribOps"] = True  # 16-bit Q/DQ before opset 21 lives in the com.microsoft domain
    quantize_static(
        str(onnx_path), str(out_path), Reader(),
        quant_format=QuantFormat.QDQ,
        per_channel=per_channel,
        activation_type=act_type,
        weight_type=weight_type,
        calibrate_method=CalibrationMethod.MinMax,
        extra_options=extra,
    )
    return out_path.read_bytes()


# --------------------------------------------------------------------------------------------------
# Stage 3: ONNX -> TFLite through onnx2tf (SavedModel) and TensorFlow's converter
# --------------------------------------------------------------------------------------------------


@dataclass
class TfliteResult:
    fp32: bytes
    int8: bytes
    input_perm: dict[str, tuple[int, ...] | None]  # user-facing -> TFLite layout (outputs keep theirs)
    tflite_layout: dict[str, str]


def tflite_layouts(spec: ExportSpec) -> tuple[dict[str, str], list[str]]:
    """The TFLite input layout per input, and the inputs onnx2tf must keep exactly as they are.

    onnx2tf turns a channels-first rank-4 input (NCHW) into NHWC; every other input (2-D features,
    3-D (batch, time, features) sequences, or an image the module already takes as NHWC) is kept as
    it is with ``keep_shape_absolutely_input_names``, otherwise onnx2tf would treat a sequence as NCW."""
    layouts: dict[str, str] = {}
    keep: list[str] = []
    for t in spec.inputs:
        ml = t.module_layout
        if len(ml) == 4 and ml[1] == "C":
            layouts[t.name] = channels_last(ml)
        else:
            layouts[t.name] = ml
            keep.append(t.name)
    return layouts, keep


def convert_tflite(onnx_path: Path, spec: ExportSpec, calib_user: Mapping[str, np.ndarray], workdir: Path,
                   per_channel: bool, activations: str = "int8") -> TfliteResult:
    """onnx2tf -> SavedModel, then TensorFlow's converter twice: FP32 and full-integer (int8 I/O,
    TFLITE_BUILTINS_INT8 only, so an op with no integer kernel fails the conversion instead of
    silently staying float). ``calib_user`` is normalised but in the user-facing layout."""
    try:
        import onnx2tf
        import onnx2tf.onnx2tf as onnx2tf_module
        import tensorflow as tf
    except ImportError as exc:
        raise missing_extra("onnx2tf and TensorFlow (the TFLite converter)", "export", exc) from exc
    layouts, keep = tflite_layouts(spec)
    tfl_calib = {t.name: _permute(calib_user[t.name], layout_perm(t.layout, layouts[t.name])) for t in spec.inputs}

    # onnx2tf 1.x downloads sample images for any all-4-D 3-channel model, even with calibration
    # data given; hand it our own calibration images (NHWC float) so it never reaches the network.
    first = spec.inputs[0].name
    original = onnx2tf_module.download_test_image_data
    onnx2tf_module.download_test_image_data = lambda: np.array(tfl_calib[first][:20], dtype=np.float32)
    saved_dir = workdir / "saved_model"
    try:
        with contextlib.suppress(Exception):
            import tf_keras

            tf_keras.backend.clear_session()
        onnx2tf.convert(
            input_onnx_file_path=str(onnx_path),
            output_folder_path=str(saved_dir),
            output_signaturedefs=True,
            keep_shape_absolutely_input_names=keep or None,
            verbosity="info",
        )
    finally:
        onnx2tf_module.download_test_image_data = original
    if not (saved_dir / "saved_model.pb").exists():
        raise StageError("tflite", f"onnx2tf wrote no SavedModel into {saved_dir}")
    keys_in = _signature_input_keys(tf, saved_dir)
    input_key = {t.name: _match_key(t.name, keys_in, i) for i, t in enumerate(spec.inputs)}

    fp32 = _tf_converter(tf, saved_dir).convert()

    converter = _tf_converter(tf, saved_dir)
    n = len(next(iter(tfl_calib.values())))

    def representative():
        for i in range(n):
            yield {input_key[name]: arr[i:i + 1].astype(np.float32) for name, arr in tfl_calib.items()}

    converter.optimizations = [tf.lite.Optimize.DEFAULT]
    converter.representative_dataset = representative
    if activations == "int16":
        converter.target_spec.supported_ops = [tf.lite.OpsSet.EXPERIMENTAL_TFLITE_BUILTINS_ACTIVATIONS_INT16_WEIGHTS_INT8]
        converter.inference_input_type = converter.inference_output_type = tf.int16
    else:
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
        converter.inference_input_type = converter.inference_output_type = tf.int8
    converter._experimental_disable_per_channel = not per_channel
    int8 = converter.convert()
    input_perm = {t.name: layout_perm(t.layout, layouts[t.name]) for t in spec.inputs}
    return TfliteResult(fp32, int8, input_perm, layouts)


def _tf_converter(tf, saved_dir: Path):
    converter = tf.lite.TFLiteConverter.from_saved_model(str(saved_dir))
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]  # no Flex ops: devices lack them
    return converter


def _signature_input_keys(tf, saved_dir: Path) -> list[str]:
    loaded = tf.saved_model.load(str(saved_dir))
    return list(loaded.signatures["serving_default"].structured_input_signature[1].keys())


def _match_key(name: str, keys: list[str], position: int) -> str:
    if name in keys:
        return name
    if len(keys) > position:
        return keys[position]
    raise StageError("tflite", f"the SavedModel signature has inputs {keys}, none matches ONNX input {name!r}")


def _permute(x: np.ndarray, perm: tuple[int, ...] | None) -> np.ndarray:
    return x if perm is None else np.ascontiguousarray(np.transpose(x, perm))


# --------------------------------------------------------------------------------------------------
# TFLite tensor bindings
# --------------------------------------------------------------------------------------------------


def tflite_bindings(model_bytes: bytes, spec: ExportSpec, perms_in: Mapping[str, Any], layouts: Mapping[str, str]) -> dict[str, list[dict]]:
    """Tie manifest tensors to the TFLite model's own tensor names.

    onnx2tf renames tensors (``serving_default_<name>:0``, ``PartitionedCall:0``, ``output_<k>``) and
    the converter may reorder them, so the map comes from the signature (input key = ONNX input name,
    ``output_<k>`` = ONNX output k) and is checked against the expected shapes."""
    from export.evaluators import tflite_interpreter

    cls, resolver = tflite_interpreter()
    kwargs = {"model_content": model_bytes}
    if resolver is not None:
        kwargs["experimental_op_resolver_type"] = resolver
    it = cls(**kwargs)
    details = {d["index"]: d for d in it.get_input_details() + it.get_output_details()}
    sig = it._get_full_signature_list().get("serving_default") if hasattr(it, "_get_full_signature_list") else None
    if sig:
        in_idx = {k: v for k, v in sig["inputs"].items()}
        out_idx = {k: v for k, v in sig["outputs"].items()}
    else:  # no signature: fall back on order
        in_idx = {t.name: d["index"] for t, d in zip(spec.inputs, it.get_input_details(), strict=True)}
        out_idx = {f"output_{k}": d["index"] for k, d in enumerate(it.get_output_details())}
    inputs, outputs = [], []
    for i, t in enumerate(spec.inputs):
        key = t.name if t.name in in_idx else sorted(in_idx)[i]
        d = details[in_idx[key]]
        perm = perms_in.get(t.name)
        want = t.shape if perm is None else tuple(t.shape[p] for p in perm)
        if tuple(d["shape"]) != tuple(want):
            raise StageError("tflite", f"TFLite input {d['name']!r} has shape {tuple(d['shape'])}, expected {want} "
                             f"(layout {layouts[t.name]}); onnx2tf changed the layout unexpectedly")
        inputs.append({"name": t.name, "tensor": d["name"], "perm": list(perm) if perm else None})
    out_keys = sorted(out_idx, key=_output_position)
    for k, t in enumerate(spec.outputs):
        key = t.name if t.name in out_idx else out_keys[k]
        d = details[out_idx[key]]
        if tuple(d["shape"]) != tuple(t.shape):
            raise StageError("tflite", f"TFLite output {d['name']!r} has shape {tuple(d['shape'])}, expected {t.shape}")
        outputs.append({"name": t.name, "tensor": d["name"], "perm": None})
    return {"inputs": inputs, "outputs": outputs}


def _output_position(key: str) -> tuple[int, str]:
    tail = key.rsplit("_", 1)[-1]
    return (int(tail), key) if tail.isdigit() else (10 ** 6, key)
