"""Recording the balancer: taps on its camera, slot, IMU, encoders and motors, and its cycle record.

The balancer has no bus to tap, so each of the devices its two roles are handed is wrapped instead
(every wrapper passes the call through and hands a :class:`~edge.record.recorder.Recorder` what went
by, stamped on the role's clock; one put per event on the role's thread):

- :class:`RecordingCamera` (inference role): each new frame's event on :data:`FRAME_TOPIC` (its
  ``seq``, capture time, camera status, and when the role had it in hand), and the pixels on
  :data:`~edge.record.recorder.CAMERA_TOPIC` as a foxglove.RawImage: every ``every``-th frame,
  downscaled by ``scale`` (a stride, no filtering; 1: full size);
- :class:`RecordingSlotWriter` (inference role): each published estimate on :data:`ESTIMATE_TOPIC`
  (the slot's fields, its stamp = the frame's capture time, its seq);
- :class:`RecordingImu` (control role, ``imu``/``fusion``): each MPU-6050 sample the estimator read,
  on :data:`~edge.record.recorder.IMU_TOPIC`;
- :class:`RecordingEncoder` and :class:`RecordingMotors` (control role): the wheel speeds read and
  the motor calls made, which :func:`balancer_recording_step` puts into each cycle's record on
  :data:`~edge.record.recorder.CYCLE_TOPIC` with the estimate, its validity and age, the voltage
  and command (:class:`BalancerCycle`) and the loop's tick and execution time.

The configuration goes into the recording's metadata (:func:`balancer_metadata`), so
:mod:`edge.record.balancer_replay` rebuilds the same roles from the recording alone. On a device the
inference role runs in its own process: it writes its own recording into ``DIR/inference``
(:data:`INFERENCE_SUBDIR`) on the same monotonic clock; in a lockstep HIL run one recorder holds both
roles, in the order the events happened.

Example::

    devices = recording_devices(devices, recorder)
    control = ControlRole(reader, devices, config, clock=clock)
    loop.run(balancer_recording_step(control, recorder, devices))
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from edge.record.recorder import CAMERA_TOPIC, IMU_TOPIC, Recorder

__all__ = ["FRAME_TOPIC", "ESTIMATE_TOPIC", "TRUTH_TOPIC", "INFERENCE_SUBDIR", "BalancerCycle", "RecordingCamera",
           "RecordingSlotWriter", "RecordingImu", "RecordingEncoder", "RecordingMotors", "recording_devices",
           "balancer_recording_step", "balancer_metadata", "CAMERA_TOPIC", "IMU_TOPIC"]

#: Topics of a balancer recording (besides the recorder's /cycle, /imu, /camera and /summary).
FRAME_TOPIC, ESTIMATE_TOPIC, TRUTH_TOPIC = "/balancer/frame", "/balancer/estimate", "/balancer/truth"
#: Where the inference process of a device run writes its own recording, inside the run's directory.
INFERENCE_SUBDIR = "inference"


@dataclass
class BalancerCycle:
    """One control cycle as recorded (``/cycle``'s ``out``): the estimate the controller used
    (``angle_rad``, ``rate_rads``), ``speed_mps``, ``lean_setpoint_rad``, the requested ``volts`` and
    the L298N ``command``, ``state`` (waiting/ok/lost/fallen), ``valid`` (state ok: the motors were
    driven), ``age_s`` the estimate's age as the failsafe judged it, ``camera_seq`` the newest frame
    seen, ``wheel_rads`` (left, right) as read, ``motors`` the calls made this cycle (``["drive", l,
    r]``, ``["brake"]``, ``["coast"]``)."""

    angle_rad: float
    rate_rads: float
    speed_mps: float
    lean_setpoint_rad: float
    volts: float
    command: float
    state: str
    valid: bool
    age_s: float
    camera_seq: int
    wheel_rads: tuple[float, float]
    motors: list


def cycle_of(control: Any, wheel_rads: tuple[float, float], motors: list) -> BalancerCycle:
    """The :class:`BalancerCycle` of the cycle ``control`` (a ControlRole) just ran."""
    state = control.state
    return BalancerCycle(control.angle_rad, control.rate_rads, control.speed_mps,
                         control.controller.lean_setpoint_rad, control.volts, control.command, state, state == "ok",
                         control.age_s, control.last_camera_seq, wheel_rads, motors)


class _Tap:
    """Passes every other attribute through to the wrapped device."""

    def __init__(self, inner: Any):
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class RecordingCamera(_Tap):
    """A :class:`~edge.drivers.camera.Camera` passed through; each new frame recorded (module docstring)."""

    def __init__(self, camera: Any, recorder: Recorder, clock: Any, *, every: int = 1, scale: int = 1):
        super().__init__(camera)
        if int(every) < 1 or int(scale) < 1:
            from edge.errors import EdgeValueError

            raise EdgeValueError(f"record every and scale must be whole numbers >= 1, got {every!r} and {scale!r}")
        self._recorder, self._now = recorder, clock.now
        self.every, self.scale = int(every), int(scale)
        self._last_seq = 0

    def read(self) -> Any:
        frame = self._inner.read()
        if frame.seq != self._last_seq:
            self._last_seq = frame.seq
            self._recorder.message(FRAME_TOPIC, self._now(), {"seq": frame.seq, "capture_t_s": frame.t_s,
                                                              "status": frame.status})
            if frame.image is not None and frame.seq % self.every == 0:
                s = self.scale
                self._recorder.image(frame.t_s, frame.image[::s, ::s] if s > 1 else frame.image, seq=frame.seq,
                                     scale=s)
        return frame


class RecordingSlotWriter(_Tap):
    """A :class:`~edge.control.handoff.SlotWriter` passed through; each write recorded with its seq."""

    def __init__(self, writer: Any, recorder: Recorder, clock: Any):
        super().__init__(writer)
        self._recorder, self._now = recorder, clock.now

    def write(self, _values: Any = None, *, stamp_s: float | None = None, **fields: float) -> int:
        seq = self._inner.write(_values, stamp_s=stamp_s, **fields)
        self._recorder.message(ESTIMATE_TOPIC, self._now(), {"slot_seq": seq, "stamp_s": stamp_s, **fields})
        return seq


class RecordingImu(_Tap):
    """An :class:`~edge.drivers.mpu6050.MPU6050` passed through; each ``try_read`` sample recorded."""

    def __init__(self, imu: Any, recorder: Recorder, clock: Any):
        super().__init__(imu)
        self._recorder, self._now = recorder, clock.now

    def try_read(self) -> Any:
        sample = self._inner.try_read()
        self._recorder.message(IMU_TOPIC, self._now(), sample)
        return sample


class RecordingEncoder(_Tap):
    """A :class:`~edge.drivers.l298n.WheelEncoder` passed through; keeps the last speed read."""

    last_rads = 0.0

    def speed_rads(self) -> float:
        self.last_rads = self._inner.speed_rads()
        return self.last_rads


class RecordingMotors(_Tap):
    """A :class:`~edge.drivers.l298n.MotorPair` passed through; keeps the calls since :meth:`take`."""

    def __init__(self, motors: Any):
        super().__init__(motors)
        self.calls: list = []

    def drive(self, left: float, right: float) -> Any:
        self.calls.append(["drive", left, right])
        return self._inner.drive(left, right)

    def brake(self) -> None:
        self.calls.append(["brake"])
        self._inner.brake()

    def coast(self) -> None:
        self.calls.append(["coast"])
        self._inner.coast()

    def take(self) -> list:
        calls, self.calls = self.calls, []
        return calls


def recording_devices(devices: Any, recorder: Recorder, clock: Any) -> Any:
    """A :class:`~edge.apps.balancer.devices.BalancerDevices` whose motors, encoders and IMU are
    taps on ``devices``' (closing it closes them)."""
    from edge.apps.balancer.devices import BalancerDevices

    imu = RecordingImu(devices.imu, recorder, clock) if devices.imu is not None else None
    return BalancerDevices(RecordingMotors(devices.motors), RecordingEncoder(devices.left_encoder),
                           RecordingEncoder(devices.right_encoder), imu)


def balancer_recording_step(control: Any, recorder: Recorder, devices: Any) -> Callable[[Any], Any]:
    """``control.step`` wrapped to record each cycle (:class:`BalancerCycle` as the output);
    ``devices`` the :func:`recording_devices` ``control`` was built on."""
    left, right, motors = devices.left_encoder, devices.right_encoder, devices.motors

    def step(tick: Any) -> BalancerCycle:
        control.step(tick)
        return cycle_of(control, (left.last_rads, right.last_rads), motors.take())

    return recorder.recording_step(control, step=step)


def balancer_metadata(config: Any, model: Any = None, **extra: Any) -> dict[str, str]:
    """The recording's metadata: the app, its configuration as JSON, the model's path, backend and
    precision as loaded (the replay loads the same), and ``extra`` (source, every, scale...)."""
    meta = {"app": "balancer", "config": json.dumps(dataclasses.asdict(config))}
    selection = getattr(model, "selection", None)
    if model is not None:
        meta.update(bundle=str(getattr(model, "source", "")), backend=str(getattr(selection, "backend", "")),
                    precision=str(getattr(selection, "precision", "") or ""))
    meta.update({k: str(v) for k, v in extra.items()})
    return meta


def config_from_metadata(metadata: Mapping[str, str]) -> Any:
    """The :class:`~edge.apps.balancer.config.BalancerConfig` a recording's metadata holds."""
    from edge.apps.balancer.config import BalanceGains, BalancerConfig, Pins
    from edge.errors import EdgeValueError

    if metadata.get("app") != "balancer" or "config" not in metadata:
        raise EdgeValueError(f"the recording is not a balancer's (its app is {metadata.get('app')!r}, expected "
                             "'balancer' with its configuration); record one with `edge run balancer --record DIR`")
    raw = json.loads(metadata["config"])
    pins = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.pop("pins").items()}
    gains = BalanceGains(**raw.pop("gains"))
    return BalancerConfig(**raw, gains=gains, pins=Pins(**pins))
