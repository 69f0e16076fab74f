"""The inference role: camera frame → preprocess → model → lean angle → the shared-memory slot.

Also what it needs from the model: the preprocessor its input takes, the camera size it was trained
on, the scale of its output, the output that holds the angle's variance (if the model has one), and
where the shipped camera-angle bundle is. Each published angle carries its variance (rad²): the
model's own, or for a model without a variance output the fixed ``default_variance_rad2``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from edge.clock import Clock, MonotonicClock
from edge.errors import EdgeValueError

__all__ = ["AngleEstimate", "InferenceRole", "preprocessor_for", "camera_size_for", "default_bundle_path",
           "variance_output_for"]

#: The units a variance output may state: the log-variance the export recipe writes, or the variance.
LOG_VARIANCE_UNITS = ("ln(rad^2)", "ln(rad²)")
VARIANCE_UNITS = ("rad^2", "rad²")

_perf = time.perf_counter


def preprocessor_for(model: Any) -> Any:
    """A :class:`~edge.drivers.camera.Preprocessor` producing what ``model``'s image input takes.

    The input must be one NHWC image ``(1, H, W, C)``, C = 3 (RGB) or 1 (gray): the whole frame is
    area-resized to W×H (no crop) and handed over in the input's physical units, pixel/255 in 0..1
    (unit ``"1"``, the export recipe's contract) or 0..255 when the manifest's unit says so
    (``"0..255"``, ``"px"``, ``"pixel"``, ``"uint8"``). Any normalisation the manifest states happens
    inside the model call (folded into the INT8 quantisation).
    """
    from edge.drivers.camera import Preprocessor

    spec = model.inputs[0]
    shape = tuple(spec.shape)
    layout = (spec.layout or "NHWC").upper()
    if len(shape) != 4 or layout != "NHWC" or shape[0] != 1 or shape[3] not in (1, 3):
        raise EdgeValueError(
            f"the balancer needs a model whose input is one NHWC image (1, H, W, 1 or 3); "
            f"{getattr(model, 'source', 'the model')} takes {spec.name!r} of shape {list(shape)} layout {layout}"
        )
    unit = (spec.units[0] if spec.units else "1").strip().lower()
    std = 1.0 if unit in ("0..255", "px", "pixel", "pixels", "uint8") else 255.0
    return Preprocessor((shape[2], shape[1]), crop=None, gray=shape[3] == 1, layout="nhwc", mean=0.0, std=std)


def camera_size_for(model: Any, default_px: int = 128) -> int:
    """The camera frame size the model was trained on (the bundle's ``training.data.camera_px``,
    recorded by the export recipe), else ``default_px``: capture at that size, then preprocess."""
    raw = getattr(getattr(model, "manifest", None), "raw", None) or {}
    try:
        return int(raw["training"]["data"]["camera_px"])
    except (KeyError, TypeError, ValueError):
        return int(default_px)


def _angle_output_scale(model: Any) -> float:
    """Multiplier from the model's output to radians, from the manifest's units (rad or deg)."""
    spec = model.outputs[0]
    unit = (spec.units[0] if spec.units else "rad").strip().lower()
    if unit in ("rad", "radian", "radians"):
        return 1.0
    if unit in ("deg", "degree", "degrees", "°"):
        return math.pi / 180.0
    raise EdgeValueError(f"the angle model's output {spec.name!r} is in {unit!r}; expected 'rad' or 'deg'")


def variance_output_for(model: Any) -> tuple[int, bool] | None:
    """(index of the output holding the angle's variance, whether it is a log-variance), from the
    manifest's output units (``ln(rad^2)`` or ``rad^2``); None for a model with one output or none of
    those units (its angle gets the fixed default variance)."""
    outputs = list(getattr(model, "outputs", None) or [])
    for i, spec in enumerate(outputs[1:], start=1):
        unit = (spec.units[0] if spec.units else "").strip().lower().replace(" ", "")
        if unit in LOG_VARIANCE_UNITS:
            return i, True
        if unit in VARIANCE_UNITS:
            return i, False
    return None


def default_bundle_path(size_px: int = 64) -> Path:
    """The shipped camera-angle bundle: ``models/camera_angle_<size>.edgebundle`` in the working
    directory, else next to the installed source tree (an editable install or a checkout)."""
    name = f"camera_angle_{int(size_px)}.edgebundle"
    source_tree = Path(__file__).resolve().parents[3]      # edge/apps/balancer/inference.py → the tree
    candidates = [Path.cwd() / "models" / name, source_tree / "models" / name]
    for c in candidates:
        if c.exists():
            return c
    return candidates[-1]


@dataclass
class AngleEstimate:
    """One frame's result: ``angle_rad`` (NaN for an invalid frame), the frame's ``seq`` and capture
    time ``capture_t_s`` (clock seconds), its ``status``, and the stage times: ``capture_wait_s``
    (capture → frame in hand, clock), ``preprocess_s`` and ``inference_s`` (CPU seconds);
    ``angle_var_rad2`` the variance of the angle's error (rad², NaN for an invalid frame)."""

    angle_rad: float
    frame_seq: int
    capture_t_s: float
    status: str
    capture_wait_s: float
    preprocess_s: float
    inference_s: float
    angle_var_rad2: float = math.nan

    @property
    def compute_s(self) -> float:
        return self.preprocess_s + self.inference_s


class InferenceRole:
    """The inference process's work: newest camera frame → preprocess → model → angle → slot.

    ``camera`` is an :class:`~edge.drivers.camera.Camera`; ``model`` a loaded
    :class:`~edge.runtime.Model` (or any callable mapping the preprocessed image to an array whose
    first element is the angle in ``output_scale`` units); ``writer`` a
    :class:`~edge.control.handoff.SlotWriter` with :data:`SLOT_FIELDS`. :meth:`poll` processes a new
    frame if there is one; :meth:`publish` writes a result; :meth:`run` loops both on ``clock``.
    ``reloader``: a :class:`~edge.deploy.reload.ModelReloader` whose model is ``model``; each new frame
    first asks its ``update()`` (never blocks), so a newly flashed model takes over between frames.
    ``default_variance_rad2``: the angle's variance when the model has no variance output
    (:func:`variance_output_for`; default ``BalancerConfig.kalman_r_camera_rad2``).

    Example::

        role = InferenceRole(Camera(source, threaded=True), model, SlotWriter(SLOT_FIELDS, name))
        role.run()                      # until SIGTERM / stop()
    """

    def __init__(self, camera: Any, model: Callable[[np.ndarray], Any], writer: Any, *,
                 preprocessor: Any = None, clock: Clock | None = None, output_scale: float | None = None,
                 reloader: Any = None, default_variance_rad2: float | None = None):
        if reloader is not None and reloader.model is not model:
            raise EdgeValueError("InferenceRole: the reloader's current model must be the model passed in")
        self.camera = camera
        self.model = model
        self.reloader = reloader
        self.model_swaps = 0
        self.writer = writer
        self.clock = clock if clock is not None else getattr(camera, "clock", None) or MonotonicClock()
        self.preprocessor = preprocessor if preprocessor is not None else preprocessor_for(model)
        self.output_scale = float(output_scale) if output_scale is not None else _angle_output_scale(model)
        if default_variance_rad2 is None:
            from edge.apps.balancer.config import BalancerConfig

            default_variance_rad2 = BalancerConfig.kalman_r_camera_rad2
        if not (math.isfinite(default_variance_rad2) and default_variance_rad2 > 0):
            raise EdgeValueError(f"default_variance_rad2 must be a finite variance > 0 (rad²), got {default_variance_rad2!r}")
        self.default_variance_rad2 = float(default_variance_rad2)
        self.variance_output = variance_output_for(model)
        self.frames = 0
        self.invalid_frames = 0
        self.published = 0
        self._last_seq = 0
        self._stop = False

    def poll(self) -> AngleEstimate | None:
        """Read the camera; for a new frame, run the model and return the result (not yet published)."""
        frame = self.camera.read()
        if frame.seq == self._last_seq:
            return None  # nothing new (a repeat, or a camera that stopped delivering: the slot goes stale)
        self._last_seq = frame.seq
        in_hand_s = self.clock.now()
        self.frames += 1
        if not frame.valid:
            self.invalid_frames += 1
            return AngleEstimate(math.nan, frame.seq, frame.t_s, frame.status, in_hand_s - frame.t_s, 0.0, 0.0)
        if self.reloader is not None:
            # Same inputs and outputs are guaranteed by the reloader's interface check, so the
            # preprocessor and output scale stay valid across a swap.
            model = self.reloader.update()
            if model is not self.model:
                self.model = model
                self.model_swaps += 1
        t0 = _perf()
        x = self.preprocessor(frame.image)
        t1 = _perf()
        y = self.model(x)
        angle, variance = self._angle_and_variance(y)
        t2 = _perf()
        return AngleEstimate(angle, frame.seq, frame.t_s, "ok", in_hand_s - frame.t_s, t1 - t0, t2 - t1, variance)

    def _angle_and_variance(self, y: Any) -> tuple[float, float]:
        """(angle rad, variance rad²) from one model call: the first output's first element is the angle;
        the variance from the variance output if there is one, else the default."""
        several = isinstance(y, (tuple, list))
        angle = float(np.asarray(y[0] if several else y).reshape(-1)[0]) * self.output_scale
        if self.variance_output is None or not several:
            return angle, self.default_variance_rad2
        index, is_log = self.variance_output
        value = float(np.asarray(y[index]).reshape(-1)[0])
        variance = math.exp(min(value, 700.0)) if is_log else value   # exp(700) is still a finite float
        return angle, variance if variance >= 0 else math.nan

    def publish(self, estimate: AngleEstimate) -> int:
        """Write ``estimate`` into the slot, stamped with its capture time. Returns the slot's seq."""
        self.published += 1
        return self.writer.write(
            stamp_s=estimate.capture_t_s, angle_rad=estimate.angle_rad, frame_seq=float(estimate.frame_seq),
            capture_wait_s=estimate.capture_wait_s, preprocess_s=estimate.preprocess_s,
            inference_s=estimate.inference_s, published_s=self.clock.now(), angle_var_rad2=estimate.angle_var_rad2,
        )

    def run(self, *, duration_s: float | None = None, poll_s: float = 0.001) -> None:
        """Poll and publish until :meth:`stop` or ``duration_s`` of clock time; sleeps ``poll_s``
        between polls that found nothing new (a threaded Camera never blocks in ``read``)."""
        end = None if duration_s is None else self.clock.now() + duration_s
        self._stop = False
        while not self._stop and (end is None or self.clock.now() < end):
            estimate = self.poll()
            if estimate is not None:
                self.publish(estimate)
            else:
                self.clock.sleep(poll_s)

    def stop(self) -> None:
        self._stop = True
