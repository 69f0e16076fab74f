"""Backend and artifact selection: :func:`load` (``edge.runtime.load``) opens a bundle (or a bare
.onnx/.tflite) on the inference library that ``backend`` names.

``backend`` chooses the inference library and, with ``precision``, the artifact:

- ``"auto"``: the EdgeTPU artifact with the delegate when the bundle has one and the delegate loads,
  else the INT8 TFLite artifact when a TFLite interpreter is installed, else the ONNX artifact; the
  returned model's ``selection`` says what was picked and why.
- ``"edgetpu"``: the EdgeTPU artifact with the delegate; if that fails, an error explaining the usual
  causes, or the CPU INT8 artifact when ``allow_cpu_fallback=True``.
- ``"tflite"`` (INT8 unless ``precision="fp32"``) and ``"onnx"`` (FP32 unless ``precision="int8"``).

``backend`` may also carry the precision, as ``edge bench --compare`` spells it: ``"tflite-fp32"``,
``"tflite-int8"``, ``"onnx-int8"``, ``"onnx-fp32"`` (the same as ``backend="tflite", precision="fp32"``
and so on), so every command's ``--backend`` option reaches any artifact of a bundle.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from edge.bundle import Artifact, Bundle, read_bundle
from edge.errors import BundleError, EdgeError, EdgeValueError, InitialisationError, UnavailableError
from edge.runtime.backends import ARTIFACT_FORMAT, BACKENDS, env_threads
from edge.runtime.model import Model, Selection, native_specs
from edge.runtime.range_guard import check_options

log = logging.getLogger("edge.runtime")  # the package's logger: what users and tests listen to

BACKEND_CHOICES = ("auto", "onnx", "tflite", "edgetpu")


def split_backend(backend: str, precision: str | None = None) -> tuple[str, str | None]:
    """(backend, precision) from ``"tflite-fp32"``-style names; a plain backend keeps ``precision``.
    A precision in both places must agree. The one check of a backend's name: every command's
    ``--backend`` (:func:`edge.cli.arguments.backend_name`) and :func:`load` go through it."""
    name, sep, suffix = str(backend).strip().partition("-")
    if name not in BACKEND_CHOICES or (sep and suffix not in ("fp32", "int8")):
        raise EdgeValueError(f"backend: expected one of {', '.join(BACKEND_CHOICES)}, optionally with -fp32 or "
                             f"-int8 (e.g. tflite-fp32), got {backend!r}")
    if not sep:
        return name, precision
    if precision is not None and precision != suffix:
        raise EdgeValueError(f"backend {backend!r} names precision {suffix!r} but precision={precision!r} was "
                             "passed: give the precision once")
    return name, suffix


def is_edgetpu_artifact(artifact: Artifact) -> bool:
    return artifact.raw.get("target") == "edgetpu" or artifact.file.endswith("_edgetpu.tflite")


def _find(bundle: Bundle, fmt: str, precision: str | None, edgetpu: bool) -> Artifact | None:
    for art in bundle.manifest.models:
        if art.format == fmt and is_edgetpu_artifact(art) == edgetpu and (precision is None or art.precision == precision):
            return art
    return None


def _plan(bundle: Bundle, backend: str, precision: str | None, artifact: str | None) -> list[tuple[str, Artifact, str]]:
    """Candidates in order of preference: (backend, artifact, reason)."""
    models = bundle.manifest.models
    have = [f"{a.file} ({a.format}, {a.precision})" for a in models]
    if artifact is not None:
        art = bundle.manifest.artifact(artifact)
        if art.role != "model":
            raise BundleError(f"{bundle.path}: {artifact!r} is a {art.role} file, not a model")
        chosen = "edgetpu" if is_edgetpu_artifact(art) else ("onnx" if art.format == "onnx" else "tflite")
        if backend not in ("auto", chosen):
            raise BundleError(f"artifact {artifact!r} is a {art.format} file; it cannot run on backend {backend!r}")
        return [(chosen, art, "artifact chosen explicitly")]
    if backend == "onnx":
        art = _find(bundle, "onnx", precision or "fp32", False) or (None if precision else _find(bundle, "onnx", None, False))
        if art is None:
            raise BundleError(f"{bundle.path}: no ONNX artifact{' of precision ' + precision if precision else ''}; the bundle has {have}")
        return [("onnx", art, "backend onnx requested")]
    if backend == "tflite":
        art = _find(bundle, "tflite", precision or "int8", False) or (None if precision else _find(bundle, "tflite", None, False))
        if art is None:
            raise BundleError(f"{bundle.path}: no CPU TFLite artifact{' of precision ' + precision if precision else ''}; the bundle has {have}")
        return [("tflite", art, "backend tflite requested")]
    if backend == "edgetpu":
        art = _find(bundle, "tflite", None, True)
        if art is None:
            raise BundleError(f"{bundle.path}: no EdgeTPU artifact (compile with edgetpu_compiler at export); the bundle has {have}")
        return [("edgetpu", art, "backend edgetpu requested")]
    if backend != "auto":
        raise ValueError(f"backend: expected one of {BACKEND_CHOICES}, got {backend!r}")
    plan = []
    tpu = _find(bundle, "tflite", None, True)
    if tpu is not None:
        plan.append(("edgetpu", tpu, "the bundle has an EdgeTPU artifact"))
    tfl = _find(bundle, "tflite", precision or "int8", False)
    if tfl is not None:
        plan.append(("tflite", tfl, f"{tfl.precision} TFLite is the preferred CPU artifact"))
    onnx = _find(bundle, "onnx", precision or "fp32", False) or (None if precision else _find(bundle, "onnx", None, False))
    if onnx is not None:
        plan.append(("onnx", onnx, "ONNX artifact"))
    if not plan:
        raise BundleError(f"{bundle.path}: no model artifact matches precision {precision!r}; the bundle has {have}")
    return plan


def load(
    path: str | os.PathLike | Bundle,
    backend: str = "auto",
    precision: str | None = None,
    num_threads: int | None = None,
    artifact: str | None = None,
    trusted_keys: Iterable[Any] | None = None,
    allow_cpu_fallback: bool = False,
    delegate_loader: Callable[[], Any] | None = None,
    range_guard: str = "off",
    range_margin: float = 0.1,
) -> Model:
    """Load a model for inference. See the module docstring for how ``backend`` picks the artifact.

    ``trusted_keys``: when given, the bundle must be signed by one of them. ``num_threads`` defaults to
    ``EDGE_NUM_THREADS`` or the backend's default. ``delegate_loader`` replaces the EdgeTPU delegate
    loader (tests inject one). ``range_guard`` (``"off"``, ``"flag"``, ``"warn"``, ``"raise"``) and
    ``range_margin`` flag inputs outside the range the model was trained on (see
    :mod:`edge.runtime.range_guard`). Raises :class:`~edge.errors.BundleError` for a bad file,
    :class:`~edge.errors.UnavailableError` when the backend library is missing,
    :class:`~edge.errors.InitialisationError` when the delegate or session cannot be set up.
    """
    t0 = time.perf_counter()
    guard = dict(zip(("range_guard", "range_margin"), check_options(range_guard, range_margin), strict=True))
    backend, precision = split_backend(backend, precision)
    if num_threads is None:
        num_threads = env_threads()
    if isinstance(path, Bundle):
        bundle = path
    else:
        p = Path(path)
        suffix = p.suffix.lower()
        if suffix in (".onnx", ".tflite"):
            return _load_bare(p, backend, num_threads, delegate_loader, allow_cpu_fallback, t0, guard)
        bundle = read_bundle(p, trusted_keys=trusted_keys)
    plan = _plan_with_fallback(bundle, backend, precision, artifact, allow_cpu_fallback)
    return _load_first(bundle, plan, backend, num_threads, allow_cpu_fallback, delegate_loader, t0, guard)


def _plan_with_fallback(bundle: Bundle, backend: str, precision: str | None, artifact: str | None,
                        allow_cpu_fallback: bool) -> list[tuple[str, Artifact, str]]:
    """:func:`_plan`, and with ``allow_cpu_fallback`` the CPU INT8 artifact behind an EdgeTPU request."""
    cpu = _find(bundle, "tflite", "int8", False)
    if not (backend == "edgetpu" and allow_cpu_fallback and cpu is not None):
        return _plan(bundle, backend, precision, artifact)
    if artifact is None and _find(bundle, "tflite", None, True) is None:
        # A device configured for the Coral still runs a bundle that was exported without an EdgeTPU artifact.
        log.warning("edge.runtime: %s has no EdgeTPU artifact; running %s on the CPU", bundle.path, cpu.file)
        return [("tflite", cpu, "CPU fallback allowed by the caller: the bundle has no EdgeTPU artifact "
                                "(compile one with edgetpu_compiler at export)")]
    return [*_plan(bundle, backend, precision, artifact), ("tflite", cpu, "CPU fallback allowed by the caller")]


def _load_first(bundle: Bundle, plan: list[tuple[str, Artifact, str]], backend: str, num_threads: int | None,
                allow_cpu_fallback: bool, delegate_loader: Callable[[], Any] | None, t0: float,
                guard: dict[str, Any]) -> Model:
    """The model of the first candidate of ``plan`` whose backend opens; the others' errors go into its
    selection's reason, or (none opened, or no fallback wanted) into the error raised."""
    skipped: list[str] = []
    last_error: EdgeError | None = None
    for i, (name, art, reason) in enumerate(plan):
        final = i == len(plan) - 1
        try:
            native = BACKENDS[name](bundle.file(art.file), num_threads, f"{bundle.path}:{art.file}",
                                    delegate_loader=delegate_loader)
        except (UnavailableError, InitialisationError) as exc:
            if final or (backend not in ("auto",) and not allow_cpu_fallback):
                if skipped:
                    raise type(exc)(f"{exc} (also tried: {'; '.join(skipped)})") from exc
                raise
            skipped.append(f"{name} on {art.file}: {exc}")
            last_error = exc
            nxt = plan[i + 1]
            log.warning("edge.runtime: %s on %s is unavailable, falling back to %s on %s: %s", name, art.file,
                        nxt[0], nxt[1].file, exc)
            continue
        why = reason + (f"; skipped {'; '.join(skipped)}" if skipped else "")
        selection = Selection(name, art.file, art.precision, why + f" [{native.description}]")
        try:
            model = Model(native, bundle.manifest.inputs, bundle.manifest.outputs, bundle.manifest, art, selection,
                          str(bundle.path), load_time_s=time.perf_counter() - t0, **guard)
        except BaseException:
            native.close()
            raise
        model.bundle = bundle
        return model
    raise last_error or BundleError(f"{bundle.path}: nothing to load")  # pragma: no cover - the loop returns or raises


def _load_bare(path: Path, backend: str, num_threads, delegate_loader, allow_cpu_fallback: bool, t0: float,
               guard: dict[str, Any]) -> Model:
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{path}: no such model file") from None
    kind = "onnx" if path.suffix.lower() == ".onnx" else "tflite"
    if backend == "auto":
        name = "onnx" if kind == "onnx" else ("edgetpu" if path.name.endswith("_edgetpu.tflite") else "tflite")
    else:
        name = backend
    if ARTIFACT_FORMAT[name] != kind:
        raise BundleError(f"{path}: a .{kind} file cannot run on backend {name!r}")
    try:
        native = BACKENDS[name](blob, num_threads, str(path), delegate_loader=delegate_loader)
    except InitialisationError:
        if name != "edgetpu" or not allow_cpu_fallback:
            raise
        name = "tflite"
        native = BACKENDS[name](blob, num_threads, str(path))
    selection = Selection(name, path.name, None, f"bare .{kind} file (no normalisation) [{native.description}]")
    try:
        return Model(native, native_specs(native.inputs), native_specs(native.outputs), None, None, selection,
                     str(path), load_time_s=time.perf_counter() - t0, **guard)
    except BaseException:
        native.close()
        raise

