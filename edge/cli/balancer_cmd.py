"""``edge run balancer``: the camera-balanced robot, on the device or (``--sim``) on the HIL simulator.

``edge run balancer --sim`` is the project's main job on a fresh machine: the camera-balanced robot in
lockstep HIL with the shipped CNN bundle, live progress, a report (time balanced, RMS tilt, estimator
MAE against the truth, the latency budget) and a PNG of true vs estimated angle and motor command.
Without ``--sim`` the same app runs on the robot with the real camera, pins and I2C.

It lives in the ``edge`` command's face (``edge.cli``), not in ``edge.apps``: the face is the one place that
reaches ``hil_sim``, lazily and only for ``--sim``.

Example::

    edge run balancer --sim                         # 30 s, camera estimator, a 5° push at 15 s
    edge run balancer --sim --estimator fusion --duration 60 --plot fusion.png
    edge run balancer --sim --realtime --duration 10 # two OS processes on the wall clock
    edge run balancer --duration 20                  # on the robot
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from edge.cli.arguments import BACKEND_HELP, backend_name, positive_hz, positive_seconds
from edge.errors import EdgeValueError


def _push(text: str) -> tuple[float, float] | None:
    if text.lower() in ("none", "off", ""):
        return None
    try:
        t, deg = text.split(":")
        return float(t), float(deg)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected TIME_S:DEGREES like 15:5, got {text!r}") from None


def _whole(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def _span(text: str) -> tuple[float, float]:
    try:
        t, d = text.split(":")
        return float(t), float(d)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ONSET_S:DURATION_S like 12:0.5, got {text!r}") from None


def _latency(text: str) -> float | str:
    if text in ("frame", "measured"):
        return text
    try:
        ms = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'frame', 'measured' or milliseconds, got {text!r}") from None
    if not ms >= 0:
        raise argparse.ArgumentTypeError(f"latency must be >= 0 ms, got {ms}")
    return ms / 1000.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", action="store_true", help="run on the HIL simulator (virtual robot, camera, pins) instead of hardware")
    p.add_argument("--duration", type=positive_seconds, default=None, metavar="S",
                   help="seconds to run (default 30 with --sim, until Ctrl-C on a device)")
    p.add_argument("--estimator", choices=("camera", "imu", "fusion"), default="camera",
                   help="camera: the CNN alone (default); imu: complementary filter on the MPU-6050; fusion: gyro + camera Kalman filter")
    p.add_argument("--bundle", default=None, metavar="PATH", help="camera-angle bundle (default models/camera_angle_64.edgebundle), or a flash target "
                        "directory: a model flashed there later takes over between frames (hot reload)")
    p.add_argument("--backend", default="auto", type=backend_name, help=BACKEND_HELP)
    p.add_argument("--precision", default=None, choices=("int8", "fp32"), help="model precision (default: INT8 where the backend has it)")
    p.add_argument("--fps", type=positive_hz, default=100.0, help="camera frame rate (default 100)")
    p.add_argument("--max-age-ms", type=float, default=None, help="failsafe: an estimate older than this stops the motors (default 35)")
    p.add_argument("--tilt-limit-deg", type=float, default=20.0, help="failsafe: a lean beyond this is a fall (default 20)")
    p.add_argument("--phase-ms", type=float, default=None, metavar="MS",
                   help="two-process runs: start the control loop MS after a camera exposure (phase-lock; default: any phase)")
    p.add_argument("--safe-stop", choices=("brake", "coast"), default="brake", help="what 'motors off' means (default brake)")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="record the run into DIR (frames, estimates, IMU samples, motor commands, loop figures; "
                        "replay with `edge replay DIR --app balancer`)")
    p.add_argument("--record-every", type=_whole, default=1, metavar="N",
                   help="with --record: keep the pixels of every Nth frame only (default 1: all; the others replay "
                        "from their recorded estimates)")
    p.add_argument("--record-scale", type=_whole, default=1, metavar="K",
                   help="with --record: keep the pixels downscaled by K (every Kth row and column; default 1: full "
                        "size, needed to re-infer them in a replay)")
    sim = p.add_argument_group("simulation (--sim)")
    sim.add_argument("--realtime", action="store_true",
                     help="two OS processes (inference, control) on the wall clock instead of lockstep")
    sim.add_argument("--latency", type=_latency, default="frame", metavar="frame|measured|MS",
                     help="lockstep inference latency: one frame period (default), the measured CPU time, or milliseconds")
    sim.add_argument("--theta0-deg", type=float, default=2.0, help="lean at release (default 2)")
    sim.add_argument("--push", type=_push, action="append", default=None, metavar="T:DEG",
                     help="push the robot by DEG degrees at T s (repeatable; default 15:5 for a 30 s run; 'none' for no push)")
    sim.add_argument("--freeze", type=_span, action="append", default=[], metavar="T:DUR", help="freeze the camera at T s for DUR s (lockstep)")
    sim.add_argument("--kill-inference-at", type=float, default=None, metavar="T", help="stop the inference role at T s")
    sim.add_argument("--camera-noise", type=float, default=2.0, help="camera sensor noise std, 0..255 units (default 2)")
    sim.add_argument("--scene", type=int, default=3_000_000,
                     help="scene seed of the virtual room (default 3000000: a room the shipped CNN never saw)")
    sim.add_argument("--fault", action="append", default=None, metavar="KIND:ONSET:DURATION[:MAG[:TARGET]]",
                     help="inject a hil_sim.faults fault (camera kinds on the camera; IMU kinds on the MPU-6050, "
                          "--estimator imu or fusion); repeatable")
    sim.add_argument("--seed", type=int, default=0, help="seed of the camera's sensor noise and the faults' random "
                                                         "draws (default 0)")
    sim.add_argument("--mass-kg", type=float, default=None, help="the robot body's mass (default the plant's 1.10 kg)")
    sim.add_argument("--plot", default="balancer_sim.png", metavar="PNG", help="where to write the plot (default balancer_sim.png; '' for none)")
    sim.add_argument("--json", default=None, metavar="PATH", help="write every figure of the report as JSON")
    sim.add_argument("--progress-every", type=float, default=2.0, metavar="S", help="a progress line every S simulated seconds (0: none)")


def _config(args: argparse.Namespace) -> Any:
    from edge.apps.balancer import BalancerConfig

    period = 1.0 / args.fps
    kwargs: dict[str, Any] = {"estimator": args.estimator, "frame_period_s": period,
                              "tilt_limit_rad": math.radians(args.tilt_limit_deg), "safe_stop": args.safe_stop}
    if args.max_age_ms is not None:
        kwargs["max_estimate_age_s"] = args.max_age_ms / 1000.0
    elif period > 0.01:
        kwargs["max_estimate_age_s"] = 2 * period + 0.015   # the default rule: one frame + latency + slack
    return BalancerConfig(**kwargs)


def run(args: argparse.Namespace) -> int:
    config = _config(args)
    if not args.sim:
        from edge.apps.balancer import format_latency_table, run_device

        result = run_device(config, bundle=args.bundle, duration_s=args.duration, backend=args.backend,
                            precision=args.precision, control_phase_s=_phase(args), record=args.record,
                            record_every=args.record_every, record_scale=args.record_scale)
        print(f"failsafe {result['failsafe']}; falls {result['falls']}")
        if args.record:
            print(f"recording: {args.record} {result['recording']}")
        if config.estimator != "imu":
            print(format_latency_table(result["latency"], config.control_period_s, clock_note="wall clock"))
        return 0

    duration = args.duration if args.duration is not None else 30.0
    print(f"edge run balancer --sim: {duration:g} s, estimator {config.estimator}, "
          f"{'real time, two processes' if args.realtime else 'lockstep (simulated clock)'}", flush=True)
    if args.realtime and args.record:
        raise EdgeValueError("--record runs in lockstep here (--sim without --realtime) or on the device; the "
                             "two-process --realtime rig does not record yet")
    if args.realtime:
        from hil_sim.rigs.balancer import run_realtime

        every = args.progress_every if args.progress_every > 0 else None
        run_ = run_realtime(config, bundle=args.bundle, backend=args.backend, precision=args.precision, duration_s=duration,
                            theta0_rad=math.radians(args.theta0_deg), pushes=_pushes(args, duration),
                            camera_noise_std=args.camera_noise, scene_seed=args.scene,
                            kill_inference_at_s=args.kill_inference_at, progress_every_s=every,
                            on_progress=lambda line: print(line, flush=True), control_phase_s=_phase(args))
        return _finish(run_, args)
    return simulate(args, lambda _rig, run_: _finish(run_, args))


def _pushes(args: argparse.Namespace, duration_s: float) -> list[Any]:
    from hil_sim.rigs.balancer import Push

    pushes_arg = args.push if args.push is not None else ([(15.0, 5.0)] if duration_s >= 20.0 else [])
    return [Push(t, angle_delta_rad=math.radians(deg)) for t, deg in (p for p in pushes_arg if p is not None)
            if t < duration_s]


def simulate(args: argparse.Namespace, inspect: Any) -> Any:
    """``edge run balancer --sim`` in lockstep without the printing of the report: the rig of
    ``args`` run once, then ``inspect(rig, run)`` while the rig is still open (its pin log and
    telemetry live); returns its answer. ``edge campaign`` judges every balancer run through this."""
    import dataclasses

    from hil_sim.faults import Fault, fault_schedule
    from hil_sim.plants.wip_robot import WipRobotParams
    from hil_sim.rigs.balancer import BalancerRig

    config = _config(args)
    duration = args.duration if args.duration is not None else 30.0
    every = args.progress_every if args.progress_every > 0 else None
    freezes = [Fault("camera_freeze", t, d, target="camera") for t, d in args.freeze]
    faults = fault_schedule(args.fault, {"camera": "camera", "imu": "imu"} if config.estimator != "camera"
                            else {"camera": "camera"}, args.seed, extra=freezes)
    params = None if args.mass_kg is None else dataclasses.replace(WipRobotParams(), body_mass_kg=args.mass_kg)
    with BalancerRig(config, bundle=args.bundle, backend=args.backend, precision=args.precision,
                     theta0_rad=math.radians(args.theta0_deg), inference_latency_s=args.latency,
                     camera_noise_std=args.camera_noise, scene_seed=args.scene, camera_seed=args.seed, faults=faults,
                     pushes=_pushes(args, duration), kill_inference_at_s=args.kill_inference_at, robot_params=params,
                     max_duration_s=max(duration, 1.0), record=args.record,
                     record_every=args.record_every, record_scale=args.record_scale) as rig:
        run_ = rig.run(duration, progress_every_s=every, on_progress=lambda line: print(line, flush=True))
        return inspect(rig, run_)


def _phase(args: argparse.Namespace) -> float | None:
    return None if args.phase_ms is None else args.phase_ms / 1000.0


def _finish(run_: Any, args: argparse.Namespace) -> int:
    print()
    print(run_.format_report())
    if getattr(args, "record", None):
        print(f"\nrecording: {args.record} (replay: edge replay {args.record} --app balancer)")
    if args.plot:
        print(f"\nplot: {run_.plot(args.plot)}")
    if args.json:
        Path(args.json).write_text(json.dumps(_clean(run_.metrics()), indent=2))
        print(f"figures: {args.json}")
    return 0 if not run_.metrics()["fell"] else 3


def _clean(value: Any) -> Any:
    """JSON-safe: NaN/inf become null, numpy scalars floats, anything else its string."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        return str(value)
    return number if math.isfinite(number) else None
