"""Closed-loop sweep of the balancer over rooms the CNN never saw: estimators and estimator delays.

Each row is a lockstep HIL run (``hil_sim.rigs.balancer.BalancerRig``, deterministic) of ``--duration``
simulated seconds from a 2° lean with a push half-way (a 0.2 N·s impulse at the centre of mass, which
tips the camera-balanced robot about 5°; an impulse rather than an instant 5° lean change, which a gyro
could not see), in each of ``--rooms`` unseen rooms (scene
seeds from 3 000 000, which the export recipe never renders). Reported per configuration: rooms in
which it never fell, and over the rooms the mean / worst RMS tilt (true lean, the whole run, push
included), the CNN's per-frame MAE against the truth at capture, and the worst travel.

    python benchmarks/balancer_rooms.py                  # ~5 min
    python benchmarks/balancer_rooms.py --rooms 3 --duration 20 --json rooms.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

CONFIGS = (
    ("camera, 1 frame late (10 ms)", {"estimator": "camera"}, "frame"),
    ("camera, 2 frames late (20 ms)", {"estimator": "camera", "max_estimate_age_s": 0.045}, 0.020),
    ("camera at 60 fps, 1 frame (16.7 ms)", {"estimator": "camera", "frame_period_s": 1 / 60, "max_estimate_age_s": 0.048}, "frame"),
    ("fusion (gyro + camera), 1 frame", {"estimator": "fusion"}, "frame"),
    ("imu (complementary filter)", {"estimator": "imu"}, "frame"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rooms", type=int, default=6)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import edge.runtime
    from edge.apps.balancer import BalancerConfig, default_bundle_path
    from hil_sim.rigs.balancer import UNSEEN_SCENE, BalancerRig, Push

    bundle = Path(args.bundle) if args.bundle else default_bundle_path(64)
    model = edge.runtime.load(bundle, num_threads=1)
    rooms = [UNSEEN_SCENE + i for i in range(args.rooms)]
    push = [Push(args.duration / 2, impulse_ns=0.2)]
    results = {}
    print(f"{args.rooms} unseen rooms × {args.duration:g} s, 2° start, 0.2 N·s push at {args.duration / 2:g} s; bundle {bundle.name}")
    print(f"{'configuration':<34} {'upright':>8} {'RMS tilt mean/max °':>20} {'CNN MAE °':>10} {'travel max m':>13}")
    for name, kwargs, latency in CONFIGS:
        rows = []
        for room in rooms:
            with BalancerRig(BalancerConfig(**kwargs), model=model, scene_seed=room, theta0_rad=math.radians(2.0),
                             inference_latency_s=latency, pushes=push, stop_after_fall_s=0.2) as rig:
                rows.append(rig.run(args.duration).metrics())
        up = sum(not r["fell"] for r in rows)
        rms = np.array([r["rms_tilt_deg"] for r in rows])
        mae = np.array([r["estimator_mae_deg"] for r in rows])
        travel = np.array([r["max_travel_m"] for r in rows])
        mae_txt = f"{np.nanmean(mae):10.2f}" if np.isfinite(mae).any() else f"{'-':>10}"
        print(f"{name:<34} {up:>5}/{len(rows):<2} {rms.mean():9.2f} / {rms.max():<8.2f} {mae_txt} {travel.max():13.2f}")
        results[name] = [{"room": room, **{k: r[k] for k in ("fell", "balanced_s", "rms_tilt_deg", "estimator_mae_deg", "max_travel_m")}}
                         for room, r in zip(rooms, rows, strict=True)]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=lambda v: None))


if __name__ == "__main__":
    main()
