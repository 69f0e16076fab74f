"""Inference backends: each supplies one small primitive (native buffers, ``invoke``); the model in
``edge.runtime.model`` owns validation, normalisation, quantisation, timing and error mapping.

Backends are registered by name and their libraries imported only when chosen (python-can's interface
registry is the model); an import failure becomes an :class:`~edge.errors.UnavailableError` naming the
extra to install.

=========  ====================================================  ==================
name       library                                               extra
=========  ====================================================  ==================
onnx       onnxruntime (CPU provider, io-binding)                ``onnx``
tflite     ai_edge_litert.interpreter, else tflite_runtime       ``tflite`` / ``tflite-legacy``
edgetpu    the TFLite interpreter + ``libedgetpu.so.1`` delegate ``tflite`` + libedgetpu
=========  ====================================================  ==================
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from edge.errors import (
    BundleError,
    EdgeValueError,
    InitialisationError,
    OperationError,
    UnavailableError,
    missing_extra,
)


@dataclass
class NativeTensor:
    """One of a backend's own tensors: name, static shape, numpy dtype and INT8 quantisation (or None)."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    scale: float | None = None
    zero_point: int | None = None

    @property
    def quantised(self) -> bool:
        return self.scale is not None and self.dtype.kind in "iu"


class Backend:
    """The primitive every backend implements.

    After construction, ``inputs``/``outputs`` describe the native tensors and ``input_buffers`` are
    preallocated arrays of exactly the input shapes and dtypes: the model writes the inputs in place,
    calls :meth:`invoke`, then reads each output from :meth:`output` (an array valid until the next
    ``invoke``; never keep it). No array data is allocated per call.
    """

    name = "base"
    inputs: list[NativeTensor]
    outputs: list[NativeTensor]
    input_buffers: list[np.ndarray]
    description = ""

    def invoke(self) -> None:
        raise NotImplementedError

    def output(self, index: int) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------------------------------
# onnxruntime
# --------------------------------------------------------------------------------------------------

_ORT_TYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(int8)": np.int8,
    "tensor(uint8)": np.uint8,
    "tensor(int32)": np.int32,
    "tensor(int64)": np.int64,
    "tensor(bool)": np.bool_,
}


def _import_onnxruntime():
    try:
        import onnxruntime
    except ImportError as exc:
        raise missing_extra("The onnx backend (onnxruntime)", "onnx", exc) from exc
    return onnxruntime


class OnnxBackend(Backend):
    """onnxruntime on the CPU execution provider, with inputs and outputs bound once (io-binding) to
    preallocated numpy buffers so that a call copies nothing through Python."""

    name = "onnx"

    def __init__(self, model_bytes: bytes, num_threads: int | None = None, source: str = "<model>"):
        self._session = None
        self._binding = None
        ort = _import_onnxruntime()
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        if num_threads is not None:
            opts.intra_op_num_threads = int(num_threads)
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
            text = str(exc)
            if "protobuf" in text.lower() or "parse" in text.lower() or "Load model" in text:
                raise BundleError(
                    f"{source}: not a valid ONNX model (truncated or a different file type?): {text.splitlines()[0]}"
                ) from exc
            raise InitialisationError(f"{source}: onnxruntime could not create a session: {text.splitlines()[0]}") from exc
        self.inputs = [self._native(t, source) for t in self._session.get_inputs()]
        self.outputs = [self._native(t, source) for t in self._session.get_outputs()]
        self.input_buffers = [np.zeros(t.shape, t.dtype) for t in self.inputs]
        self.output_buffers = [np.zeros(t.shape, t.dtype) for t in self.outputs]
        self._binding = self._session.io_binding()
        for t, buf in zip(self.inputs, self.input_buffers, strict=True):
            self._binding.bind_input(t.name, "cpu", 0, buf.dtype, list(buf.shape), buf.ctypes.data)
        for t, buf in zip(self.outputs, self.output_buffers, strict=True):
            self._binding.bind_output(t.name, "cpu", 0, buf.dtype, list(buf.shape), buf.ctypes.data)
        threads = opts.intra_op_num_threads or "default"
        self.description = f"onnxruntime {ort.__version__} CPUExecutionProvider, io-binding, threads={threads}"
        self._run = self._session.run_with_iobinding

    @staticmethod
    def _native(node, source: str) -> NativeTensor:
        shape = tuple(node.shape)
        if not all(isinstance(d, int) and d > 0 for d in shape):
            raise BundleError(
                f"{source}: tensor {node.name!r} has a dynamic shape {list(shape)}; edge needs static shapes "
                "(export with fixed batch and window sizes)"
            )
        if node.type not in _ORT_TYPES:
            raise BundleError(f"{source}: tensor {node.name!r} has unsupported type {node.type}")
        return NativeTensor(node.name, shape, np.dtype(_ORT_TYPES[node.type]))

    def invoke(self) -> None:
        self._run(self._binding)

    def output(self, index: int) -> np.ndarray:
        return self.output_buffers[index]

    def close(self) -> None:
        self._binding = None
        self._session = None


# --------------------------------------------------------------------------------------------------
# TFLite (ai-edge-litert or tflite-runtime), optionally with the EdgeTPU delegate
# --------------------------------------------------------------------------------------------------

TFLITE_MODULES = ("ai_edge_litert.interpreter", "tflite_runtime.interpreter")
EDGETPU_LIBRARY = {"linux": "libedgetpu.so.1", "darwin": "libedgetpu.1.dylib", "win32": "edgetpu.dll"}.get(sys.platform, "libedgetpu.so.1")


def import_tflite():
    """The first importable TFLite interpreter module (ai-edge-litert, then tflite-runtime)."""
    errors = []
    for name in TFLITE_MODULES:
        try:
            module = __import__(name, fromlist=["Interpreter"])
            return module
        except ImportError as exc:
            errors.append(f"{name}: {exc}")
    hint = ""
    if any("numpy" in e.lower() and "tflite_runtime" in e for e in errors):
        hint = " tflite-runtime 2.14 was built for numpy 1.x: install numpy<2 or use ai-edge-litert."
    raise UnavailableError(
        "No TFLite interpreter is installed; install one with: pip install 'edge-robotics[tflite]' "
        "(ai-edge-litert) or 'edge-robotics[tflite-legacy]' (tflite-runtime, numpy<2, Python<=3.11)."
        + hint + " Import errors: " + "; ".join(errors)
    )


def _tflite_version(module) -> str:
    package = module.__name__.split(".")[0]
    try:
        from importlib.metadata import version

        return f"{package.replace('_', '-')} {version(package.replace('_', '-'))}"
    except Exception:
        return package


EDGETPU_HELP = (
    "Usual causes: libedgetpu is not installed (apt install libedgetpu1-std from the Coral repository), "
    "its version does not match this TFLite runtime, the Coral USB is not plugged in (lsusb shows 1a6e:089a "
    "before and 18d1:9302 after firmware load), the udev rules are missing, or the user is not in the "
    "plugdev group."
)


def load_edgetpu_delegate(module=None, library: str = EDGETPU_LIBRARY, options: dict | None = None):
    """Load the EdgeTPU delegate through the TFLite module's ``load_delegate``; errors explain the causes."""
    module = module or import_tflite()
    # Open the library ourselves first: when it is missing, TFLite's Delegate fails half-constructed and
    # its __del__ then prints a spurious AttributeError ('no attribute _library') after the real error.
    import ctypes

    try:
        ctypes.CDLL(library)
    except OSError as exc:
        raise InitialisationError(f"could not load the EdgeTPU delegate {library!r} ({exc}). {EDGETPU_HELP}") from exc
    try:
        return module.load_delegate(library, options or {})
    except (OSError, ValueError, RuntimeError, AttributeError) as exc:
        raise InitialisationError(f"could not load the EdgeTPU delegate {library!r} ({exc}). {EDGETPU_HELP}") from exc


class TFLiteBackend(Backend):
    """A TFLite interpreter (XNNPACK on the CPU, or the EdgeTPU delegate) with preallocated buffers.

    The interpreter's own tensor memory cannot be held across ``invoke`` (it refuses to run while a
    numpy view of it exists), so inputs are copied in with ``set_tensor`` and each output is handed
    out as a fresh view of the interpreter's buffer, which the caller drops before the next invoke.
    """

    name = "tflite"

    def __init__(self, model_bytes: bytes, num_threads: int | None = None, source: str = "<model>",
                 delegate: Any = None, module=None):
        self._interpreter = None
        if len(model_bytes) < 8 or model_bytes[4:8] != b"TFL3":
            raise BundleError(
                f"{source}: not a TFLite flatbuffer (expected the identifier 'TFL3' at byte 4, got "
                f"{model_bytes[4:8]!r}); the file is truncated or of another type"
            )
        module = module or import_tflite()
        kwargs: dict[str, Any] = {"model_content": model_bytes}
        if num_threads is not None:
            kwargs["num_threads"] = int(num_threads)
        if delegate is not None:
            kwargs["experimental_delegates"] = [delegate]
        try:
            self._interpreter = module.Interpreter(**kwargs)
            self._interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as exc:
            if delegate is not None:
                raise InitialisationError(f"{source}: the EdgeTPU delegate could not prepare the model ({exc}). {EDGETPU_HELP}") from exc
            raise BundleError(f"{source}: the TFLite interpreter rejected the model ({exc})") from exc
        interp = self._interpreter
        in_details = interp.get_input_details()
        out_details = interp.get_output_details()
        self.inputs = [self._native(d, source) for d in in_details]
        self.outputs = [self._native(d, source) for d in out_details]
        self.input_buffers = [np.zeros(t.shape, t.dtype) for t in self.inputs]
        self._set = interp.set_tensor
        self._invoke = interp.invoke
        self._inputs = [(d["index"], buf) for d, buf in zip(in_details, self.input_buffers, strict=True)]
        self._out_views = [interp.tensor(d["index"]) for d in out_details]
        threads = num_threads if num_threads is not None else "default"
        where = "EdgeTPU delegate" if delegate is not None else "CPU (XNNPACK)"
        self.description = f"{_tflite_version(module)} on {where}, threads={threads}"

    @staticmethod
    def _native(detail: dict, source: str) -> NativeTensor:
        shape = tuple(int(d) for d in detail["shape"])
        signature = detail.get("shape_signature")
        if signature is not None and any(int(d) < 0 for d in signature):
            raise BundleError(f"{source}: tensor {detail['name']!r} has a dynamic shape {list(signature)}; edge needs static shapes")
        dtype = np.dtype(detail["dtype"])
        scale, zero_point = detail.get("quantization", (0.0, 0))
        quantised = dtype.kind in "iu" and scale != 0.0
        return NativeTensor(detail["name"], shape, dtype, float(scale) if quantised else None,
                            int(zero_point) if quantised else None)

    def invoke(self) -> None:
        for idx, buf in self._inputs:
            self._set(idx, buf)
        self._invoke()

    def output(self, index: int) -> np.ndarray:
        return self._out_views[index]()

    def close(self) -> None:
        self._out_views = []
        self._interpreter = None


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------


def _make_onnx(model_bytes: bytes, num_threads, source, **_):
    return OnnxBackend(model_bytes, num_threads, source)


def _make_tflite(model_bytes: bytes, num_threads, source, **_):
    return TFLiteBackend(model_bytes, num_threads, source)


def _make_edgetpu(model_bytes: bytes, num_threads, source, delegate_loader: Callable[[], Any] | None = None, **_):
    module = import_tflite()
    delegate = (delegate_loader or (lambda: load_edgetpu_delegate(module)))()
    return TFLiteBackend(model_bytes, num_threads, source, delegate=delegate, module=module)


BACKENDS: dict[str, Callable[..., Backend]] = {
    "onnx": _make_onnx,
    "tflite": _make_tflite,
    "edgetpu": _make_edgetpu,
}

ARTIFACT_FORMAT = {"onnx": "onnx", "tflite": "tflite", "edgetpu": "tflite"}


def available_backends() -> dict[str, str]:
    """Which backends can be imported here: name -> version string or the reason it cannot."""
    found = {}
    try:
        found["onnx"] = f"onnxruntime {_import_onnxruntime().__version__}"
    except UnavailableError as exc:
        found["onnx"] = f"unavailable: {exc}"
    try:
        found["tflite"] = _tflite_version(import_tflite())
    except UnavailableError as exc:
        found["tflite"] = f"unavailable: {exc}"
    return found


def env_threads() -> int | None:
    """``EDGE_NUM_THREADS`` if set (lets a device pin inference to one core without code changes)."""
    value = os.environ.get("EDGE_NUM_THREADS")
    if not value:
        return None
    if not (value.strip().isdecimal() and len(value) <= 6) or int(value) < 1:
        raise EdgeValueError(f"EDGE_NUM_THREADS: expected a positive whole number of inference threads (e.g. 1), "
                             f"got {value!r}; set it to a number or unset it for the backend's default")
    return int(value)


__all__ = ["Backend", "NativeTensor", "OnnxBackend", "TFLiteBackend", "BACKENDS", "available_backends",
           "import_tflite", "load_edgetpu_delegate", "OperationError"]
