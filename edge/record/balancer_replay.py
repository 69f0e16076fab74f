"""Replaying the balancer: a recording through the same inference and control code, in lockstep.

:func:`replay_balancer` rebuilds the app from the recording's metadata (its
:class:`~edge.apps.balancer.config.BalancerConfig`, the model as it was loaded) on a
:class:`~edge.record.replay.ReplayClock`: a real :class:`~edge.apps.balancer.InferenceRole` on a
camera that hands out the recorded frames, a real shared-memory slot, and a real
:class:`~edge.apps.balancer.ControlRole` on devices that hand out the recorded wheel speeds and IMU
samples and keep the motor calls. It then walks the recorded events in the order they happened
(:mod:`edge.record.balancer`): a frame in hand → the role's ``poll`` (preprocess + model) with the
clock at that instant; an estimate published → the role's ``publish`` at that instant; a cycle → the
control step at the cycle's time with the recorded tick. The replayed estimates, validity and motor
commands of a lockstep HIL recording are then bit-identical to the live ones; a frame that was not
recorded at full size (``every`` > 1 or ``scale`` > 1) cannot be re-inferred: its recorded estimate
is published instead, and the report counts both kinds.

A device recording has two streams (the inference process writes ``DIR/inference``): they are merged
by time, and its replayed cycles differ from the live ones where the live clock moved within a step.

Example::

    result = replay_balancer("rec")
    print("\\n".join(result.report_lines()))
"""

from __future__ import annotations

import base64
import heapq
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from edge.control.loop import wall_clock_exec_us
from edge.errors import EdgeValueError
from edge.record.balancer import (
    ESTIMATE_TOPIC,
    FRAME_TOPIC,
    INFERENCE_SUBDIR,
    TRUTH_TOPIC,
    config_from_metadata,
    cycle_of,
)
from edge.record.reading import _read_extras, _read_mcap, nan_from_json
from edge.record.recorder import CAMERA_TOPIC, CYCLE_TOPIC, IMU_TOPIC, MCAP_NAME, PART_SUFFIX, finished_chunks, to_json
from edge.record.replay import ReplayClock, _tick

__all__ = ["BalancerReplay", "read_balancer_events", "replay_balancer"]


def _stream(directory: str) -> Iterator[tuple[str, float, Any]]:
    """One recorder's events in file order, each at its exact time: the payload's ``t_s`` (the MCAP
    log time is rounded to the nanosecond), but for an IMU sample, whose ``t_s`` is the sample's own."""
    for chunk in finished_chunks(directory):
        for topic, t_s, payload in _read_mcap(os.path.join(chunk, MCAP_NAME)):
            if topic != IMU_TOPIC and isinstance(payload, dict) and isinstance(payload.get("t_s"), float):
                t_s = payload["t_s"]
            yield topic, t_s, payload


def read_balancer_events(directory: str | os.PathLike) -> tuple[list[tuple[str, float, Any]], dict[str, str], int]:
    """(every event of a balancer recording in the order it happened, its metadata, unfinished chunks
    skipped). ``DIR/inference`` (a device's inference process) is merged into ``DIR``'s by time."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory) or not finished_chunks(directory):
        raise EdgeValueError(f"{directory!r} holds no finished recording chunk; give a directory written by "
                             "`edge run balancer --record DIR`")
    dirs = [directory]
    inference = os.path.join(directory, INFERENCE_SUBDIR)
    if os.path.isdir(inference) and finished_chunks(inference):
        dirs.append(inference)
    metadata: dict[str, str] = {}
    unfinished = 0
    for d in dirs:
        from edge.record.reading import Recording

        extras = Recording(path=d, frames=[])
        _read_extras(os.path.join(finished_chunks(d)[0], MCAP_NAME), extras)
        metadata = {**extras.metadata, **metadata}
        unfinished += sum(n.endswith(PART_SUFFIX) for n in os.listdir(d))
    streams = [_stream(d) for d in dirs]
    events = list(streams[0]) if len(streams) == 1 else list(heapq.merge(*streams, key=lambda e: e[1]))
    return events, metadata, unfinished


class _ReplayCamera:
    """The camera surface :class:`~edge.apps.balancer.InferenceRole` reads: the frame :meth:`load` set."""

    def __init__(self) -> None:
        from edge.drivers.camera import Frame

        self.frame = Frame(None, -math.inf, 0, "none")

    def load(self, frame: Any) -> None:
        self.frame = frame

    def read(self) -> Any:
        return self.frame

    def close(self) -> None:
        pass


class _ReplayEncoder:
    """The wheel encoder surface: :meth:`speed_rads` returns the recorded speed of this cycle."""

    def __init__(self) -> None:
        self.value = 0.0

    def speed_rads(self) -> float:
        return self.value

    def close(self) -> None:
        pass


class _ReplayImu:
    """The MPU-6050 surface the estimators read: each ``try_read`` hands out the next recorded sample
    (an invalid one, counted in :attr:`missing`, where the recording dropped one)."""

    def __init__(self) -> None:
        import collections

        self.pending: Any = collections.deque()
        self.missing = 0

    def load(self, payload: dict[str, Any]) -> None:
        from edge.drivers.mpu6050_samples import ImuSample

        vec = lambda v: np.array([nan_from_json(x) for x in v], dtype=np.float64)  # noqa: E731
        self.pending.append(ImuSample(nan_from_json(payload["t_s"]), vec(payload["accel_mps2"]),
                                      vec(payload["gyro_rads"]), nan_from_json(payload["temp_c"]),
                                      bool(payload["valid"]), payload["status"], int(payload["seq"]),
                                      payload.get("error", "")))

    def try_read(self) -> Any:
        from edge.drivers.mpu6050_samples import ImuSample

        if self.pending:
            return self.pending.popleft()
        self.missing += 1
        nan3 = np.full(3, np.nan)
        return ImuSample(-math.inf, nan3, nan3.copy(), math.nan, False, "bus_error", 0, "not in the recording")

    def close(self) -> None:
        pass


class _ReplayMotors:
    """The motor pair surface: keeps the calls (as :class:`~edge.record.balancer.RecordingMotors` does)."""

    def __init__(self) -> None:
        self.calls: list = []

    def drive(self, left: float, right: float) -> None:
        self.calls.append(["drive", left, right])

    def brake(self) -> None:
        self.calls.append(["brake"])

    def coast(self) -> None:
        self.calls.append(["coast"])

    def take(self) -> list:
        calls, self.calls = self.calls, []
        return calls

    def close(self) -> None:
        pass


def _frame_of(payload: dict[str, Any], image: dict[str, Any] | None) -> Any:
    """The recorded frame event as a :class:`~edge.drivers.camera.Frame` (no pixels without a full-size image)."""
    from edge.drivers.camera import Frame

    pixels = None
    if image is not None and int(image.get("scale") or 1) == 1:
        shape = (image["height"], image["width"]) + ((3,) if image["encoding"] == "rgb8" else ())
        pixels = np.frombuffer(base64.b64decode(image["data"]), dtype=np.uint8).reshape(shape)
    return Frame(pixels, float(payload["capture_t_s"]), int(payload["seq"]), payload["status"])


@dataclass
class BalancerReplay:
    """What :func:`replay_balancer` found: per cycle ``t_s``, ``valid``, ``angle_rad``, ``command``
    and ``cycles`` (each :class:`~edge.record.balancer.BalancerCycle` as JSON values), ``identical``
    the cycles equal to the recorded ones, ``estimates_identical`` of ``frames_reinferred`` the
    re-inferred estimates equal to the recorded ones, ``frames_from_record`` those published as
    recorded (no full-size frame), ``truth`` the plant's lean at each cycle when the recording has it
    (a HIL run; NaN else), the control role's ``failsafe`` counters and ``falls``, ``latency`` the
    latency budget, ``step_wall_s`` the replayed steps' wall-clock time."""

    path: str
    config: Any
    backend: str
    artifact: str
    t_s: np.ndarray
    valid: np.ndarray
    angle_rad: np.ndarray
    command: np.ndarray
    truth: np.ndarray
    cycles: list[Any]
    identical: int
    frames_reinferred: int
    estimates_identical: int
    frames_from_record: int
    imu_missing: int
    failsafe: dict[str, Any]
    falls: int
    latency: dict[str, Any]
    unfinished: int = 0
    step_wall_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def metrics(self) -> dict[str, Any]:
        """The estimate the controller used against the recorded truth (valid cycles with a truth)."""
        ok = self.valid & np.isfinite(self.truth) & np.isfinite(self.angle_rad)
        if not ok.any():
            return {}
        err = np.degrees(np.abs(self.angle_rad[ok] - self.truth[ok]))
        return {"control_error_mae_deg": float(err.mean()), "max_abs_deg": float(err.max()), "cycles": int(ok.sum())}

    def summary(self) -> dict[str, Any]:
        """The replay as JSON-able values (``edge replay --app balancer --json``)."""
        return to_json({"log": self.path, "estimator": self.config.estimator, "backend": self.backend,
                        "artifact": self.artifact, "cycles": len(self.t_s), "valid_cycles": int(self.valid.sum()),
                        "identical_to_recorded": self.identical, "frames_reinferred": self.frames_reinferred,
                        "estimates_identical": self.estimates_identical,
                        "frames_from_record": self.frames_from_record, "imu_samples_missing": self.imu_missing,
                        "metrics_against_truth": self.metrics(), "failsafe": self.failsafe, "falls": self.falls,
                        "latency": self.latency, "wall_clock_exec_us": wall_clock_exec_us(self.step_wall_s)})

    def report_lines(self) -> Iterator[str]:
        """The lines ``edge replay --app balancer`` prints, in the layout of ``edge run balancer --sim``."""
        from edge.apps.balancer import format_latency_table

        cfg = self.config
        yield f"balancer, replay of {self.path}, estimator {cfg.estimator} ({self.backend} {self.artifact})"
        yield (f"  replayed           {len(self.t_s)} cycles at {1 / cfg.control_period_s:.0f} Hz, "
               f"{int(self.valid.sum())} with the motors driven")
        yield f"  replayed vs recorded: {self.identical}/{len(self.t_s)} cycles bit-identical (estimate, validity, motors)"
        if cfg.estimator != "imu":
            yield (f"  estimator          {self.frames_reinferred} frames re-inferred, {self.estimates_identical} "
                   f"bit-identical to the recorded estimate; {self.frames_from_record} published as recorded "
                   "(no full-size frame)")
        m = self.metrics()
        if m:
            yield (f"  control-time error {m['control_error_mae_deg']:.2f}° MAE of the angle the controller used "
                   f"against the recorded truth (max {m['max_abs_deg']:.2f}°, {m['cycles']} cycles)")
        wall = wall_clock_exec_us(self.step_wall_s)
        yield (f"  control loop       control step wall-clock exec (replayed on this CPU) p50 {wall['p50']:.0f} µs "
               f"p99 {wall['p99']:.0f} µs")
        yield ("  failsafe           " + ", ".join(f"{k} {v}" for k, v in self.failsafe.items())
               + f"; falls detected {self.falls}")
        if self.imu_missing:
            yield f"  ({self.imu_missing} IMU samples missing from the recording: replayed as invalid reads)"
        if self.unfinished:
            yield f"  ({self.unfinished} unfinished chunk skipped: the recording was cut off while writing it)"
        if cfg.estimator != "imu":
            yield ""
            yield "latency budget (per frame the controller used)"
            yield format_latency_table(self.latency, cfg.control_period_s, clock_note="recorded clock, replayed")


class _Replayer:
    """The roles rebuilt on replay devices, and the walk over the events (see the module docstring)."""

    def __init__(self, config: Any, metadata: dict[str, str], events: list, bundle: Any, backend: str | None,
                 precision: str | None):
        from edge.apps.balancer import SLOT_FIELDS, BalancerDevices, ControlRole, InferenceRole, Telemetry

        self.config, self.events = config, events
        self.clock = ReplayClock(events[0][1] if events else 0.0)
        self.imu = _ReplayImu() if config.estimator in ("imu", "fusion") else None
        self.motors, self.left, self.right = _ReplayMotors(), _ReplayEncoder(), _ReplayEncoder()
        self.devices = BalancerDevices(self.motors, self.left, self.right, self.imu)
        n_cycles = sum(e[0] == CYCLE_TOPIC for e in events)
        self.telemetry = Telemetry(cycles=n_cycles + 16, frames=sum(e[0] == FRAME_TOPIC for e in events) + 16)
        self.model = self.writer = self.reader = self.role = None
        self.camera = _ReplayCamera()
        self.images = {p.get("seq"): p for topic, _t, p in events if topic == CAMERA_TOPIC}
        if config.estimator != "imu":
            import edge.runtime
            from edge.control.handoff import SlotReader, SlotWriter

            path = bundle or metadata.get("bundle")
            if not path:
                raise EdgeValueError("the recording names no camera-angle bundle; pass --bundle PATH")
            self.model = edge.runtime.load(path, backend=backend or metadata.get("backend") or "auto",
                                           precision=precision or metadata.get("precision") or None, num_threads=1)
            self.writer = SlotWriter(SLOT_FIELDS, clock=self.clock, label="angle")
            self.reader = SlotReader(self.writer.name, clock=self.clock, fields=SLOT_FIELDS)
            self.role = InferenceRole(self.camera, self.model, self.writer, clock=self.clock)
        self.control = ControlRole(self.reader, self.devices, config, clock=self.clock, telemetry=self.telemetry)
        self.pending: dict[int, Any] = {}
        self.counts = {"identical": 0, "reinferred": 0, "estimates_identical": 0, "from_record": 0}
        self.rows: dict[str, list] = {"t": [], "valid": [], "angle": [], "command": [], "cycle": [], "wall": [],
                                      "truth": []}
        self._truth = math.nan

    def close(self) -> None:
        from edge.lifecycle import close_quietly

        close_quietly(self.reader, self.writer, self.model)

    def run(self) -> None:
        for k_topic in self.events:
            topic, t_s, payload = k_topic
            self.clock.t_s = t_s
            if topic == CYCLE_TOPIC:
                self._cycle(t_s, payload)
            elif topic == FRAME_TOPIC and self.role is not None:
                self._frame(payload)
            elif topic == ESTIMATE_TOPIC and self.role is not None:
                self._estimate(payload)
            elif topic == IMU_TOPIC and self.imu is not None:
                self.imu.load(payload)
            elif topic == TRUTH_TOPIC:
                self._truth = nan_from_json(payload.get("pitch_rad"))

    def _frame(self, payload: dict[str, Any]) -> None:
        frame = _frame_of(payload, self.images.get(payload["seq"]))
        if frame.image is None and frame.valid:
            self.pending[frame.seq] = None      # not re-inferable: its recorded estimate is published
            return
        self.camera.load(frame)
        self.pending[frame.seq] = self.role.poll()

    def _estimate(self, payload: dict[str, Any]) -> None:
        from edge.apps.balancer import SLOT_FIELDS

        estimate = self.pending.pop(int(payload["frame_seq"]), None)
        if estimate is None:
            self.counts["from_record"] += 1
            self.writer.write(stamp_s=nan_from_json(payload["stamp_s"]),
                              **{f: nan_from_json(payload[f]) for f in SLOT_FIELDS})
            return
        self.counts["reinferred"] += 1
        recorded = nan_from_json(payload["angle_rad"])
        same = estimate.angle_rad == recorded or (math.isnan(estimate.angle_rad) and math.isnan(recorded))
        self.counts["estimates_identical"] += same
        self.role.publish(estimate)

    def _cycle(self, t_s: float, record: dict[str, Any]) -> None:
        out = record.get("out") or {}
        wheel = out.get("wheel_rads") or (0.0, 0.0)
        self.left.value, self.right.value = float(wheel[0]), float(wheel[1])
        k = len(self.rows["t"])
        started = time.perf_counter()
        self.control.step(_tick(record, k, t_s, self.config.control_period_s))
        self.rows["wall"].append(time.perf_counter() - started)
        cycle = to_json(cycle_of(self.control, (self.left.value, self.right.value), self.motors.take()))
        self.counts["identical"] += cycle == out
        rows = self.rows
        rows["t"].append(t_s)
        rows["valid"].append(cycle["valid"])
        rows["angle"].append(self.control.angle_rad)
        rows["command"].append(self.control.command)
        rows["cycle"].append(cycle)
        rows["truth"].append(self._truth)


def replay_balancer(directory: str | os.PathLike, *, bundle: Any = None, backend: str | None = None,
                    precision: str | None = None) -> BalancerReplay:
    """Replay a balancer recording (see the module docstring). ``bundle``/``backend``/``precision``:
    the model to replay with (default: the one recorded, loaded as it was)."""
    from edge.apps.balancer import latency_budget

    events, metadata, unfinished = read_balancer_events(directory)
    config = config_from_metadata(metadata)
    if not any(e[0] == CYCLE_TOPIC for e in events):
        raise EdgeValueError(f"{os.fspath(directory)!r} holds no control cycle: nothing to replay")
    replayer = _Replayer(config, metadata, events, bundle, backend, precision)
    try:
        replayer.run()
        sel = getattr(replayer.model, "selection", None)
        rows, counts = replayer.rows, replayer.counts
        return BalancerReplay(
            path=os.fspath(directory), config=config, backend=getattr(sel, "backend", "none"),
            artifact=getattr(sel, "artifact", "no model (imu)"), t_s=np.array(rows["t"]),
            valid=np.array(rows["valid"], dtype=bool), angle_rad=np.array(rows["angle"], dtype=np.float64),
            command=np.array(rows["command"], dtype=np.float64), truth=np.array(rows["truth"], dtype=np.float64),
            cycles=rows["cycle"], identical=counts["identical"], frames_reinferred=counts["reinferred"],
            estimates_identical=counts["estimates_identical"], frames_from_record=counts["from_record"],
            imu_missing=replayer.imu.missing if replayer.imu is not None else 0,
            failsafe=replayer.control.failsafe.counters(), falls=replayer.control.fall_count,
            latency=latency_budget(replayer.telemetry), unfinished=unfinished, step_wall_s=np.array(rows["wall"]))
    finally:
        replayer.close()
