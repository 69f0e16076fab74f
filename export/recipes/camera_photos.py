"""Real photographs for the camera lean-angle recipe: training frames cut from photos, and the
real-photo evaluation (``python -m export.recipes.camera_angle --evaluate-photos BUNDLE...``).

A photo frame is :func:`hil_sim.devices.camera.render_photo` at the camera's native 128 px: the
photo turned by the lean and cut so that no border or corner shows it, then the device's own
:class:`edge.drivers.camera.Preprocessor`, exactly as the rendered rooms go through it.

The evaluation (:func:`evaluate_photos`) takes the TEST source of :mod:`export.photos` (a package
and photographers that training never saw), ``angles_per_scene`` leans per photo uniform in ±30°
(seeded), each cut at the widest crop (zoom 1, centred) with light sensor noise, and reports per
artifact, over the scenes that show which way is up: MAE, RMSE, bias, slope (least squares of
prediction on truth) per scene and per |θ| band (:data:`PHOTO_BANDS_DEG`); and when the bundle has a
variance output, the 90 % interval's coverage (per scene) and the predicted σ of the ambiguous
scenes against the others.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

PHOTO_BANDS_DEG: tuple[tuple[float, float], ...] = ((0.0, 5.0), (5.0, 15.0), (15.0, 30.0))
Z90 = 1.6448536269514722  # the 90 % two-sided Gaussian interval is ±Z90·σ
CAMERA_PX = 128
Progress = Callable[[str], None]


def photo_frames(photos: Sequence[Any], n: int, size: int, rng: np.random.Generator, *, max_lean_deg: float = 30.0,
                 small_lean_deg: float = 10.0, small_lean_fraction: float = 0.0, max_zoom: float = 2.5,
                 augment_strength: float = 1.0, progress: Progress | None = None):
    """``n`` training frames cut from ``photos`` (:class:`export.photos.Photo`) in turn, each with
    its own lean (uniform in ±``max_lean_deg``, a ``small_lean_fraction`` of them in
    ±``small_lean_deg``), zoom (log-uniform in [1, ``max_zoom``]: many crops per photo), crop
    centre, and camera conditions (:meth:`Augment.random`). Returns a ``FrameSet`` whose
    ``scene_seed`` is ``-1 - index`` of the photo (negative: not a room seed)."""
    from export.recipes.camera_angle import FrameSet, device_preprocessor
    from hil_sim.devices.camera import Augment, render_photo

    pre = device_preprocessor(size)
    frames = np.empty((n, size, size, 3), np.uint8)
    small = rng.random(n) < small_lean_fraction
    lean_deg = np.where(small, rng.uniform(-small_lean_deg, small_lean_deg, n), rng.uniform(-max_lean_deg, max_lean_deg, n))
    lean_rad = np.radians(lean_deg).astype(np.float32)
    which = np.arange(n) % len(photos)
    t0 = time.perf_counter()
    for i in range(n):
        zoom = float(np.exp(rng.uniform(0.0, np.log(max_zoom))))
        offset = tuple(float(v) for v in rng.uniform(-1.0, 1.0, 2))
        image = render_photo(photos[which[i]].image, float(lean_rad[i]), CAMERA_PX,
                             augment=Augment.random(rng, augment_strength), zoom=zoom, offset=offset)
        frames[i] = np.rint(pre(image)[0] * 255.0).astype(np.uint8)
        if progress and (i + 1) % 5000 == 0:
            progress(f"[photos] {i + 1}/{n} frames ({time.perf_counter() - t0:.0f} s)")
    return FrameSet(frames, lean_rad, (-1 - which).astype(np.int64))


def test_frames(photos: Sequence[Any], size: int, angles_per_scene: int = 20, seed: int = 17, noise_std: float = 2.0,
                max_lean_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The evaluation frames: per photo ``angles_per_scene`` leans uniform in ±``max_lean_deg``, the
    widest centred crop, sensor noise ``noise_std``. Returns (Preprocessor float inputs (N, size,
    size, 3), lean_rad (N,), photo index (N,))."""
    from export.recipes.camera_angle import device_preprocessor
    from hil_sim.devices.camera import Augment, render_photo

    pre = device_preprocessor(size)
    rng = np.random.default_rng(seed)
    xs, leans, which = [], [], []
    for k, photo in enumerate(photos):
        for lean in np.radians(rng.uniform(-max_lean_deg, max_lean_deg, angles_per_scene)):
            aug = Augment(noise_std=noise_std, seed=int(rng.integers(0, 2**31 - 1)))
            xs.append(pre(render_photo(photo.image, float(lean), CAMERA_PX, augment=aug))[0].copy())  # pre reuses its buffer
            leans.append(lean)
            which.append(k)
    return np.stack(xs), np.asarray(leans, np.float64), np.asarray(which)


def _errors(pred_deg: np.ndarray, true_deg: np.ndarray) -> dict[str, float]:
    if pred_deg.size == 0:
        return {"n": 0}
    err = pred_deg - true_deg
    out = {"n": int(err.size), "mae_deg": float(np.mean(np.abs(err))), "rmse_deg": float(np.sqrt(np.mean(err ** 2))),
           "bias_deg": float(np.mean(err))}
    if np.ptp(true_deg) > 1.0:
        out["slope"] = float(np.polyfit(true_deg, pred_deg, 1)[0])
    return out


def photo_metrics(pred_rad: np.ndarray, true_rad: np.ndarray, which: np.ndarray, photos: Sequence[Any],
                  sigma_rad: np.ndarray | None = None) -> dict[str, Any]:
    """Per scene and, over the scenes that show which way is up, overall and per |θ| band: MAE,
    RMSE, bias (degrees), slope; with ``sigma_rad``, the 90 % interval's coverage and the mean σ."""
    pred, true = np.degrees(pred_rad), np.degrees(true_rad)
    sigma = None if sigma_rad is None else np.degrees(sigma_rad)
    up = np.array([photos[k].shows_up for k in which])
    out: dict[str, Any] = {"scenes": {}, "up": {}, "bands_up": {}}

    def with_sigma(stats: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
        if sigma is not None and mask.any():
            stats["coverage90"] = float(np.mean(np.abs(pred[mask] - true[mask]) <= Z90 * sigma[mask]))
            stats["sigma_mean_deg"] = float(np.mean(sigma[mask]))
        return stats

    for k, photo in enumerate(photos):
        m = which == k
        out["scenes"][photo.scene] = {"shows_up": photo.shows_up, **with_sigma(_errors(pred[m], true[m]), m)}
    out["up"] = with_sigma(_errors(pred[up], true[up]), up)
    if (~up).any():
        out["ambiguous"] = with_sigma(_errors(pred[~up], true[~up]), ~up)
    for lo, hi in PHOTO_BANDS_DEG:
        m = up & (np.abs(true) >= lo) & (np.abs(true) <= hi if hi == PHOTO_BANDS_DEG[-1][1] else np.abs(true) < hi)
        out["bands_up"][f"{lo:g}-{hi:g}"] = with_sigma(_errors(pred[m], true[m]), m)
    ups = [s for s in out["scenes"].values() if s["shows_up"] and "slope" in s]
    out["up"]["min_scene_slope"] = float(min(s["slope"] for s in ups)) if ups else float("nan")
    out["up"]["scenes"] = len(ups)
    return out


def angle_and_sigma(output: Any, log_var_offset: float = 0.0) -> tuple[float, float]:
    """(angle, σ) from one model call: one output (σ = NaN) or (angle, log-variance) with the
    log-variance in the output's units; ``log_var_offset`` is added (0 when the runtime already
    applied the manifest's normalisation)."""
    if isinstance(output, (tuple, list)):
        angle = float(np.asarray(output[0]).reshape(-1)[0])
        log_var = float(np.asarray(output[1]).reshape(-1)[0]) + log_var_offset
        return angle, float(np.exp(0.5 * log_var))
    return float(np.asarray(output).reshape(-1)[0]), float("nan")


def evaluate_photos(path: str, angles_per_scene: int = 20, artifacts: Sequence[str] | None = None,
                    progress: Progress | None = None) -> dict[str, Any]:
    """:func:`photo_metrics` of every CPU artifact of the bundle at ``path`` on the TEST photos,
    each frame fed as the device feeds it, through ``edge.runtime.load``."""
    import edge.runtime
    from edge.bundle import read_bundle
    from export.photos import TEST, load
    from export.recipes.camera_angle import ARTIFACTS

    say = progress or (lambda _m: None)
    manifest = read_bundle(path).manifest.raw
    size = int(manifest["inputs"][0]["shape"][1])
    photos = load(TEST)
    x, true, which = test_frames(photos, size, angles_per_scene)
    out: dict[str, Any] = {"bundle": str(path), "size": size, "source": TEST.name, "frames": len(true),
                           "angles_per_scene": angles_per_scene, "artifacts": {}}
    for file in artifacts or [a for a in ARTIFACTS if a.endswith(".tflite")]:
        model = edge.runtime.load(path, artifact=file, num_threads=1)
        t0 = time.perf_counter()
        rows = [angle_and_sigma(model(x[i:i + 1])) for i in range(len(x))]
        pred = np.array([r[0] for r in rows])
        sigma = np.array([r[1] for r in rows])
        out["artifacts"][file] = photo_metrics(pred, true, which, photos, None if np.isnan(sigma).all() else sigma)
        up = out["artifacts"][file]["up"]
        say(f"[photos] {path} {file}: MAE {up['mae_deg']:.2f}° over {up['n']} frames of scenes that show up "
            f"({time.perf_counter() - t0:.0f} s)")
    return out


def format_photo_table(results: Sequence[Mapping[str, Any]]) -> str:
    """Markdown: per bundle and precision, the up-scene MAE / RMSE / bias, the bands' MAE, the
    lowest scene slope, and coverage / σ when there is a variance."""
    bands = [f"{lo:g}-{hi:g}" for lo, hi in PHOTO_BANDS_DEG]
    lines = ["| bundle | artifact | MAE / RMSE / bias | MAE " + " / ".join(bands) + "° | min slope | "
             "cover90 | σ up / ambiguous |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for file, m in r["artifacts"].items():
            up = m["up"]
            amb = m.get("ambiguous", {})
            cov = f"{up['coverage90']:.2f}" if "coverage90" in up else "–"
            sig = (f"{up['sigma_mean_deg']:.1f} / {amb.get('sigma_mean_deg', float('nan')):.1f}°"
                   if "sigma_mean_deg" in up else "–")
            lines.append(f"| {r['bundle']} | {file} | {up['mae_deg']:.2f} / {up['rmse_deg']:.2f} / {up['bias_deg']:+.2f} | "
                         + " / ".join(f"{m['bands_up'][b].get('mae_deg', float('nan')):.2f}" for b in bands)
                         + f" | {up['min_scene_slope']:.2f} | {cov} | {sig} |")
    if results:
        r = results[0]
        lines += ["", f"Degrees, INT8/FP32 TFLite through edge.runtime, on {r['frames']} frames: {r['angles_per_scene']} "
                      f"leans uniform in ±30° per photo of the test source {r['source']!r} (export.photos.TEST); MAE etc. "
                      "over the scenes that show which way is up."]
    return "\n".join(lines)


def format_scene_table(result: Mapping[str, Any], file: str = "model_int8.tflite") -> str:
    m = result["artifacts"][file]
    lines = [f"| scene ({result['bundle']}, {file}) | up | MAE | RMSE | bias | slope | cover90 | σ |", "|---|---|---|---|---|---|---|---|"]
    for name, s in m["scenes"].items():
        cov = f"{s['coverage90']:.2f}" if "coverage90" in s else "–"
        sig = f"{s['sigma_mean_deg']:.1f}" if "sigma_mean_deg" in s else "–"
        lines.append(f"| {name} | {'yes' if s['shows_up'] else 'no'} | {s['mae_deg']:.2f} | {s['rmse_deg']:.2f} | "
                     f"{s['bias_deg']:+.2f} | {s.get('slope', float('nan')):.2f} | {cov} | {sig} |")
    return "\n".join(lines)
