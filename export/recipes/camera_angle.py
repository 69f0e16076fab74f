"""Recipe: the camera leaning-angle estimator (seed 004), trained from scratch on virtual-camera frames.

The robot's camera looks sideways, so a lean θ rotates its view by θ. Training frames come from
:func:`hil_sim.devices.camera.render` at the camera's native 128×128 px (the default of
:class:`~hil_sim.devices.camera.VirtualCamera` and :func:`edge.drivers.camera.open_camera`), at known
leans in ±30°, over thousands of procedurally generated rooms, each frame with its own camera
conditions (:meth:`Augment.random`: exposure, gamma, blur, motion blur, noise, vignetting), a small
translation and zoom. Each frame then goes through the device's own preprocessing,
:class:`edge.drivers.camera.Preprocessor` ``((size, size))`` with its defaults (area resize, no crop,
``pixel / 255``, NHWC float32), so training and the device see the same pixels.

Real photographs (``--photo-frames N``): N more training frames cut from the TRAINING photos of
:mod:`export.photos` (Debian's plasma and mate wallpapers) by
:func:`hil_sim.devices.camera.render_photo`: the photo turned by the lean and cut so that no border
shows it, random zoom (many crops per photo), crop centre and camera conditions, then the same
Preprocessor. ``photo_val_scenes`` of that source are held out for model selection (the epoch with
the lowest mean of the validation rooms' and photos' MAE). The TEST photos (another package, other
photographers) are never read here; ``--evaluate-photos`` measures a bundle on them
(:mod:`export.recipes.camera_photos`).

Variance (``--variance true``): a second head gives the lean's log-variance, trained by the Gaussian
negative log-likelihood of the (detached) residual beside the smooth-L1 on the lean, then its scale
calibrated on the held-out validation photos (:func:`calibrate_sigma`). ``--init-from BUNDLE`` starts
from that bundle's FP32 ONNX weights (BatchNorm folded, so kept frozen) and fine-tunes.

The bundle:

- input ``image``: ``(1, size, size, 3)`` NHWC float32, RGB in 0..1 (exactly what
  ``Preprocessor((size, size))`` returns for a 128×128 RGB frame); the normalisation to the network's
  units, ``(x - 0.5) / 0.25``, is inside the bundle.
- output ``lean_rad``: ``(1, 1)`` the lean θ in rad, the plant's sign (positive leaning forward;
  :meth:`hil_sim.plants.wip_robot.WipRobot.pose` ``angle_rad`` is what the virtual camera renders).
- with ``--variance``, output ``lean_log_variance``: ``(1, 1)`` ln(σ²/rad²) of the lean's error.

Scene seeds: training ``[0, n)``, validation from 1 000 000, test from 2 000 000; seeds from
3 000 000 (:data:`GUARD_SCENE_BASE`) are never used here and are left to the tests that guard the
shipped bundles. Test metrics (MAE, σ and bias of the error, overall and per |θ| band) are measured
on the test scenes through ``edge.runtime`` for every artifact and stored in the manifest's
``training.evaluation``; the recipe's configuration and command line in ``provenance``.

Example::

    python -m export.recipes.camera_angle --size 64 --out models/camera_angle_64.edgebundle
    python -m export.recipes.camera_angle --report models/camera_angle_64.edgebundle   # the table
    python -m export.recipes.camera_angle --evaluate models/camera_angle_64.edgebundle # re-measure

Deterministic: every random draw comes from ``--seed`` (numpy generators and ``torch.manual_seed``),
with ``--threads`` fixed; the same command on the same library versions gives the same weights.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

CAMERA_PX = 128  # the native frame side the device camera delivers (VirtualCamera / open_camera default)
TRAIN_SCENE_BASE = 0
VAL_SCENE_BASE = 1_000_000
TEST_SCENE_BASE = 2_000_000
GUARD_SCENE_BASE = 3_000_000  # never used by the recipe: held out for the tests of the shipped bundles
INPUT_MEAN = 0.5  # network units = (pixel/255 - mean) / std, inside the bundle
INPUT_STD = 0.25
LEAN_STD_RAD = 0.3  # the output normalisation: about the std of a lean uniform in ±30° (0.302 rad)
# The log-variance output: ln(σ² / rad²) = LOG_VAR_STD · z + LOG_VAR_MEAN for the network's raw z, so
# z = 0 is σ = LEAN_STD_RAD; the std 2 is about its spread (and sets its INT8 parity gate's scale).
LOG_VAR_MEAN = 2.0 * math.log(LEAN_STD_RAD)
LOG_VAR_STD = 2.0
LOG_VAR_MIN = -14.0  # normalised units (σ ≥ 0.0009 × 0.3 rad) in the training loss: keeps exp(-s) finite
BANDS_DEG: tuple[tuple[float, float], ...] = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 30.0))
ARTIFACTS = ("model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite")

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Recipe:
    """Everything that decides the trained bundle. Angles in degrees, sizes in px."""

    size: int = 64  # model input side (px); the camera frame is CAMERA_PX and is resized by the Preprocessor
    width_mult: float = 0.35
    last_channels: int = 1280
    train_frames: int = 40_000
    frames_per_scene: int = 8  # training frames rendered from one room before moving to the next
    val_frames: int = 1_000
    test_frames: int = 3_000
    eval_frames_per_scene: int = 4
    calibration_frames: int = 1_000  # drawn from the training frames
    parity_frames: int = 300  # of the validation frames: the pipeline's parity gate set
    epochs: int = 12
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 1e-4
    loss_beta: float = 1.0  # smooth-L1 beta in normalised lean units (1 = 17°: quadratic over most errors)
    bn_frames: int = 2048  # BatchNorm statistics recomputed over this many training frames after each epoch
    max_lean_deg: float = 30.0
    small_lean_deg: float = 10.0  # where the balancer lives: oversampled in training
    small_lean_fraction: float = 0.25  # of training frames drawn uniform in ±small_lean_deg (else ±max_lean_deg)
    augment_strength: float = 1.0
    max_offset_px: float = 6.0  # translation of the scene before the rotation, native px
    min_zoom: float = 0.95
    max_zoom: float = 1.2
    hflip: bool = True  # mirror half of each batch and negate its lean (a mirrored room is as plausible)
    photo_frames: int = 0  # training frames cut from the TRAINING photos (export.photos), besides the rooms
    photo_val_frames: int = 400  # validation frames cut from the held-out training-source scenes below
    photo_val_scenes: str = "Kite,Storm,LadyBird,Wood"  # training-source scenes kept for model selection only
    photo_max_zoom: float = 2.5  # photo crops zoom log-uniform in [1, this]: many crops per photo
    variance: bool = False  # a second output: the lean's log-variance, trained by a Gaussian NLL
    nll_weight: float = 0.5  # weight of the variance head's Gaussian NLL in the loss
    init_from: str = ""  # a camera bundle whose FP32 ONNX weights start the network (fine-tuning; BatchNorm frozen)
    frames_per_epoch: int = 0  # each epoch trains on a fresh random subset of this many frames (0: all)
    seed: int = 0
    threads: int = 1  # on the shared 2-core machine two threads ran slower than one (OpenMP contention)

    def __post_init__(self) -> None:
        if self.size % 32:
            raise ValueError(f"size must be a multiple of 32 (the network downsamples by 32), got {self.size}")
        if not 0 < self.size <= CAMERA_PX:
            raise ValueError(f"size must be in (0, {CAMERA_PX}] (frames are resized down from the camera's {CAMERA_PX} px)")
        if self.train_frames < self.calibration_frames or self.val_frames < self.parity_frames:
            raise ValueError("train_frames must be >= calibration_frames and val_frames >= parity_frames")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------------------------------
# Data: render at the native size, preprocess as the device does
# --------------------------------------------------------------------------------------------------


def device_preprocessor(size: int):
    """The preprocessing the device applies to a camera frame before this model: the bundle's input."""
    from edge.drivers.camera import Preprocessor

    return Preprocessor((size, size))


def to_model_input(frames_u8: np.ndarray) -> np.ndarray:
    """uint8 frames (N, H, W, 3) as stored -> the Preprocessor's float32 output, bit for bit (it
    copies the resized uint8 pixels to float32 and multiplies by float32(1/255))."""
    return frames_u8.astype(np.float32) * np.float32(1.0 / 255.0)


@dataclass
class FrameSet:
    """Preprocessed frames stored as uint8 (``to_model_input`` restores the float input exactly),
    the lean of each (rad) and the room it shows."""

    frames: np.ndarray  # (N, size, size, 3) uint8
    lean_rad: np.ndarray  # (N,) float32
    scene_seed: np.ndarray  # (N,) int64

    def __len__(self) -> int:
        return len(self.lean_rad)

    def take(self, index) -> "FrameSet":
        return FrameSet(self.frames[index], self.lean_rad[index], self.scene_seed[index])


def render_frames(n: int, size: int, scene_base: int, frames_per_scene: int, rng: np.random.Generator, *,
                  max_lean_deg: float = 30.0, small_lean_deg: float = 10.0, small_lean_fraction: float = 0.0,
                  augment_strength: float = 1.0, max_offset_px: float = 6.0, zoom: tuple[float, float] = (0.95, 1.2),
                  progress: Progress | None = None) -> FrameSet:
    """``n`` frames from rooms ``scene_base, scene_base + 1, ...`` (``frames_per_scene`` each), leans
    uniform in ±``max_lean_deg`` (a ``small_lean_fraction`` of them uniform in ±``small_lean_deg``),
    each rendered at :data:`CAMERA_PX` with its own random camera conditions, then preprocessed by
    :func:`device_preprocessor`."""
    from hil_sim.devices.camera import Augment, render

    pre = device_preprocessor(size)
    frames = np.empty((n, size, size, 3), np.uint8)
    small = rng.random(n) < small_lean_fraction
    lean_deg = np.where(small, rng.uniform(-small_lean_deg, small_lean_deg, n), rng.uniform(-max_lean_deg, max_lean_deg, n))
    lean_rad = np.radians(lean_deg).astype(np.float32)
    scenes = scene_base + np.arange(n) // frames_per_scene
    t0 = time.perf_counter()
    for i in range(n):
        aug = Augment.random(rng, augment_strength)
        offset = tuple(float(v) for v in rng.uniform(-max_offset_px, max_offset_px, 2))
        image = render(float(lean_rad[i]), CAMERA_PX, scene_seed=int(scenes[i]), augment=aug, offset_px=offset,
                       zoom=float(rng.uniform(*zoom)))
        x = pre(image)[0]
        frames[i] = np.rint(x * 255.0).astype(np.uint8)
        if i == 0 and not np.array_equal(to_model_input(frames[:1])[0], x):  # the uint8 store must be lossless
            raise AssertionError("stored frame does not reproduce the Preprocessor output exactly")
        if progress and (i + 1) % 5000 == 0:
            progress(f"[data] {i + 1}/{n} frames ({time.perf_counter() - t0:.0f} s)")
    return FrameSet(frames, lean_rad, scenes.astype(np.int64))


_NOT_DATA = ("epochs", "batch_size", "lr", "weight_decay", "hflip", "loss_beta", "bn_frames", "threads", "width_mult",
             "last_channels", "calibration_frames", "parity_frames", "variance", "nll_weight", "init_from",
             "frames_per_epoch")
_PHOTO_DATA = ("photo_frames", "photo_val_frames", "photo_val_scenes", "photo_max_zoom")  # not in the rooms' keys


def _data_key(recipe: Recipe, what: str) -> str:
    fields = {k: v for k, v in recipe.to_dict().items() if k not in _NOT_DATA + (() if what.startswith("photo") else _PHOTO_DATA)}
    version = 2 if what.startswith("photo") else 1  # photo frames: v2 = the crop 2 px inside the photo's edge
    return hashlib.sha256(json.dumps({"what": what, "v": version, **fields}, sort_keys=True).encode()).hexdigest()[:16]


def make_datasets(recipe: Recipe, cache_dir: str | Path | None = None, progress: Progress | None = None,
                  splits: Sequence[str] = ("train", "val", "test")) -> dict[str, FrameSet]:
    """Training, validation and test frames for ``recipe`` (rendered, or read from ``cache_dir``,
    keyed by a hash of everything that decides them); only ``splits`` of them (each split has its
    own random stream, so one can be rendered without the others). Test and validation leans are
    uniform in ±30°."""
    say = progress or (lambda _m: None)
    r = recipe
    plans = {
        "train": dict(n=r.train_frames, scene_base=TRAIN_SCENE_BASE, frames_per_scene=r.frames_per_scene,
                      small_lean_fraction=r.small_lean_fraction, stream=1),
        "val": dict(n=r.val_frames, scene_base=VAL_SCENE_BASE, frames_per_scene=r.eval_frames_per_scene,
                    small_lean_fraction=0.0, stream=2),
        "test": dict(n=r.test_frames, scene_base=TEST_SCENE_BASE, frames_per_scene=r.eval_frames_per_scene,
                     small_lean_fraction=0.0, stream=3),
    }
    if r.photo_frames:
        splits = tuple(splits) + tuple(f"photo_{n}" for n in ("train", "val") if n in splits)
    out: dict[str, FrameSet] = {}
    for name in ("train", "val", "test", "photo_train", "photo_val"):
        if name not in splits:
            continue
        path = Path(cache_dir) / f"camera_angle_{r.size}px_{name}_{_data_key(r, name)}.npz" if cache_dir else None
        if path is not None and path.exists():
            with np.load(path, allow_pickle=False) as z:
                out[name] = FrameSet(z["frames"], z["lean_rad"], z["scene_seed"])
            say(f"[data] {name}: {len(out[name])} frames from {path}")
            continue
        t0 = time.perf_counter()
        if name.startswith("photo_"):
            out[name] = _photo_split(r, name, say)
        else:
            plan = dict(plans[name])
            rng = np.random.default_rng([r.seed, plan.pop("stream")])
            out[name] = render_frames(plan.pop("n"), r.size, rng=rng, max_lean_deg=r.max_lean_deg,
                                      small_lean_deg=r.small_lean_deg, augment_strength=r.augment_strength,
                                      max_offset_px=r.max_offset_px, zoom=(r.min_zoom, r.max_zoom), progress=say, **plan)
        say(f"[data] {name}: made {len(out[name])} frames in {time.perf_counter() - t0:.0f} s")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, frames=out[name].frames, lean_rad=out[name].lean_rad, scene_seed=out[name].scene_seed)
            tmp.replace(path)
    return out


def photo_split_scenes(recipe: Recipe) -> dict[str, list[str]]:
    """The TRAINING photo source's scenes for training and for validation (never the TEST source)."""
    from export.photos import TRAINING

    held = [n for n in recipe.photo_val_scenes.split(",") if n]
    names = [scene for _, scene, _ in TRAINING.files]
    unknown = sorted(set(held) - set(names))
    if unknown:
        raise ValueError(f"photo_val_scenes names {unknown}, not scenes of the training source {TRAINING.name!r}; "
                         f"choose from {names}")
    return {"photo_train": [n for n in names if n not in held], "photo_val": held}


def _photo_split(recipe: Recipe, name: str, say: Progress) -> FrameSet:
    from export.photos import TRAINING, load
    from export.recipes.camera_photos import photo_frames

    r = recipe
    photos = load(TRAINING, photo_split_scenes(r)[name])
    train = name == "photo_train"
    rng = np.random.default_rng([r.seed, 4 if train else 5])
    return photo_frames(photos, r.photo_frames if train else r.photo_val_frames, r.size, rng, max_lean_deg=r.max_lean_deg,
                        small_lean_deg=r.small_lean_deg, small_lean_fraction=r.small_lean_fraction if train else 0.0,
                        max_zoom=r.photo_max_zoom, augment_strength=r.augment_strength, progress=say)


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def _stats(err_deg: np.ndarray) -> dict[str, float]:
    if err_deg.size == 0:
        return {"n": 0}
    return {
        "n": int(err_deg.size),
        "mae_deg": float(np.mean(np.abs(err_deg))),
        "sigma_deg": float(np.std(err_deg)),
        "bias_deg": float(np.mean(err_deg)),
        "p95_abs_deg": float(np.percentile(np.abs(err_deg), 95)),
        "max_abs_deg": float(np.max(np.abs(err_deg))),
    }


def angle_metrics(pred_rad: np.ndarray, true_rad: np.ndarray) -> dict[str, Any]:
    """MAE, σ (std of the signed error) and bias (mean error) in degrees, overall and per |θ| band."""
    pred = np.degrees(np.asarray(pred_rad, np.float64).reshape(-1))
    true = np.degrees(np.asarray(true_rad, np.float64).reshape(-1))
    err = pred - true
    out: dict[str, Any] = {"overall": _stats(err), "bands": {}}
    for lo, hi in BANDS_DEG:
        inside = (np.abs(true) >= lo) & ((np.abs(true) < hi) if hi < BANDS_DEG[-1][1] else (np.abs(true) <= hi))
        out["bands"][f"{lo:g}-{hi:g}"] = _stats(err[inside])
    return out


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def build_module(recipe: Recipe):
    from export.models.cnn import mobilenet_v2_angle

    return mobilenet_v2_angle(**factory_kwargs(recipe))


def factory_kwargs(recipe: Recipe) -> dict[str, Any]:
    kwargs = {"input_size": recipe.size, "width_mult": recipe.width_mult, "last_channels": recipe.last_channels,
              "zero_init_residual": True}
    if recipe.variance:
        kwargs["variance"] = True
    return kwargs


def _network_input(torch, frames_u8: np.ndarray):
    """uint8 NHWC frames -> normalised NCHW float tensor, the module's input (as the bundle computes it)."""
    x = torch.from_numpy(to_model_input(frames_u8))
    x = (x - INPUT_MEAN) / INPUT_STD
    return x.permute(0, 3, 1, 2).contiguous()


def predict_torch(module, frames_u8: np.ndarray, batch: int = 256, *, with_sigma: bool = False):
    """The trained module's lean (rad) for stored frames; ``with_sigma``: (lean, σ) in rad, σ NaN
    for a module without a variance head."""
    import torch

    module.eval()
    out, sigma = [], []
    with torch.no_grad():
        for s in range(0, len(frames_u8), batch):
            x = _network_input(torch, frames_u8[s:s + batch]).contiguous(memory_format=torch.channels_last)
            y = module(x)
            mean, z = (y[0], y[1]) if isinstance(y, tuple) else (y, None)
            out.append(mean.numpy()[:, 0] * LEAN_STD_RAD)
            sigma.append(np.exp(0.5 * (LOG_VAR_STD * z.numpy()[:, 0] + LOG_VAR_MEAN)) if z is not None
                         else np.full(len(x), np.nan))
    lean = np.concatenate(out).astype(np.float32)
    return (lean, np.concatenate(sigma).astype(np.float32)) if with_sigma else lean


def lean_loss(F, output, y, recipe: Recipe):
    """Smooth-L1 on the normalised lean, plus (variance head) ``nll_weight`` × the Gaussian negative
    log-likelihood of the residual under the predicted variance. The residual is detached in the NLL,
    so the mean is trained as without a variance and the variance head learns E[residual² | frame]."""
    if not isinstance(output, tuple):
        return F.smooth_l1_loss(output, y, beta=recipe.loss_beta)
    mean, z = output
    log_var = (LOG_VAR_STD * z).clamp(min=LOG_VAR_MIN)
    nll = 0.5 * ((-log_var).exp() * (y - mean.detach()) ** 2 + log_var)
    return F.smooth_l1_loss(mean, y, beta=recipe.loss_beta) + recipe.nll_weight * nll.mean()


def recompute_batchnorm(module, frames_u8: np.ndarray, batch: int = 128) -> None:
    """Replace every BatchNorm's running statistics by their average over ``frames_u8`` under the
    current weights. The running averages lag weights that change fast; across the network's 50
    BatchNorms the lag compounds, and in eval mode (and so in the export, which folds them) the
    activations shrank to a constant output early in training."""
    import torch
    from torch import nn

    norms = [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
    module.train()
    with torch.no_grad():
        for s in range(0, len(frames_u8), batch):
            module(_network_input(torch, frames_u8[s:s + batch]).contiguous(memory_format=torch.channels_last))
    for m, momentum in zip(norms, saved, strict=True):
        m.momentum = momentum


def load_folded_weights(module, bundle_path: str | Path) -> str:
    """Start ``module`` from the FP32 ONNX of a camera bundle built by this recipe (same width).
    The export folded each BatchNorm into its convolution, so each conv takes the folded weight and
    its BatchNorm becomes the identity plus the folded bias (mean 0, variance 1 − eps, scale 1); the
    BatchNorms must then stay frozen (eval) in training. Returns the bundle's sha256."""
    import onnx
    import torch
    from onnx import numpy_helper
    from torch import nn

    from edge.bundle import read_bundle

    raw = Path(bundle_path).read_bytes()
    graph = onnx.load_from_string(read_bundle(bundle_path).file("model.onnx")).graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    modules = list(module.modules())
    pairs = [(m, b) for m, b in zip(modules[:-1], modules[1:], strict=True) if isinstance(m, nn.Conv2d)]
    if len(convs) != len(pairs) or any(not isinstance(b, nn.BatchNorm2d) for _, b in pairs):
        raise ValueError(f"{bundle_path}: {len(convs)} convolutions in its ONNX, {len(pairs)} conv+BatchNorm pairs in "
                         "this recipe's network; expected the same architecture (width_mult, last_channels)")
    with torch.no_grad():
        for node, (conv, bn) in zip(convs, pairs, strict=True):
            weight, bias = init[node.input[1]], init[node.input[2]]
            if tuple(weight.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{bundle_path}: conv weight {weight.shape} where this network has {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(weight)))
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(np.array(bias)))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        module.head.weight.copy_(torch.from_numpy(np.array(init["head.weight"])))
        module.head.bias.copy_(torch.from_numpy(np.array(init["head.bias"])))
    return hashlib.sha256(raw).hexdigest()


def _freeze_batchnorm(module) -> None:
    from torch import nn

    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()


def _validation_mae(module, val_set: FrameSet, val_photos: FrameSet | None, history: dict[str, list]) -> float:
    """The model-selection figure: the validation rooms' MAE (°), averaged with the held-out training-source
    photos' MAE when there are any (their MAE and 90 % coverage go in ``history`` too)."""
    mae = float(np.degrees(np.mean(np.abs(predict_torch(module, val_set.frames) - val_set.lean_rad))))
    if val_photos is None:
        return mae
    lean, sigma = predict_torch(module, val_photos.frames, with_sigma=True)
    err = np.abs(lean - val_photos.lean_rad)
    photo_mae = float(np.degrees(np.mean(err)))
    history.setdefault("val_rooms_mae_deg", []).append(mae)
    history.setdefault("val_photos_mae_deg", []).append(photo_mae)
    if np.isfinite(sigma).all():
        history.setdefault("val_photos_coverage90", []).append(float(np.mean(err <= 1.6448536 * sigma)))
    return 0.5 * (mae + photo_mae)


def train(recipe: Recipe, train_set: FrameSet, val_set: FrameSet, progress: Progress | None = None,
          val_photos: FrameSet | None = None):
    """Train the CNN from scratch: AdamW, one-cycle learning rate, smooth-L1 on the normalised lean,
    mirrored half-batches, residual blocks starting as the identity; after each epoch the BatchNorm
    statistics are recomputed (:func:`recompute_batchnorm`) and the weights of the epoch with the
    lowest validation MAE are kept (:func:`_validation_mae`: rooms, and held-out training-source photos
    when given). With ``recipe.variance`` the loss adds the Gaussian NLL (:func:`lean_loss`). Returns
    (module, history)."""
    import torch
    import torch.nn.functional as F

    say = progress or (lambda _m: None)
    torch.set_num_threads(recipe.threads)
    torch.manual_seed(recipe.seed)
    rng = np.random.default_rng([recipe.seed, 10])
    # channels_last: PyTorch's CPU depthwise convolutions run about twice as fast in that memory
    # format; the weights (and so the export) are the same.
    module = build_module(recipe)
    history: dict[str, list] = {"epoch": [], "train_loss": [], "val_mae_deg": [], "seconds": []}
    if recipe.init_from:
        history["init_from_sha256"] = load_folded_weights(module, recipe.init_from)
    module = module.to(memory_format=torch.channels_last)
    per_epoch = min(recipe.frames_per_epoch or len(train_set), len(train_set))
    steps_per_epoch = math.ceil(per_epoch / recipe.batch_size)
    opt = torch.optim.AdamW(module.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.lr, total_steps=recipe.epochs * steps_per_epoch,
                                                pct_start=0.15, div_factor=20.0, final_div_factor=200.0)
    y_all = torch.from_numpy(train_set.lean_rad / LEAN_STD_RAD)
    best = (math.inf, None, -1)
    t_start = time.perf_counter()
    for epoch in range(recipe.epochs):
        t0 = time.perf_counter()
        module.train()
        if recipe.init_from:
            _freeze_batchnorm(module)
        order = rng.permutation(len(train_set))[:per_epoch]
        total, count = 0.0, 0
        for s in range(0, len(order), recipe.batch_size):
            idx = np.sort(order[s:s + recipe.batch_size])
            x = _network_input(torch, train_set.frames[idx])
            y = y_all[idx].unsqueeze(1).clone()
            if recipe.hflip:
                flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
                x[flip] = torch.flip(x[flip], dims=[3])
                y[flip] = -y[flip]
            x = x.contiguous(memory_format=torch.channels_last)
            loss = lean_loss(F, module(x), y, recipe)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        if not recipe.init_from:  # frozen BatchNorms keep the folded statistics
            bn_pick = rng.choice(len(train_set), min(recipe.bn_frames, len(train_set)), replace=False)
            recompute_batchnorm(module, train_set.frames[np.sort(bn_pick)])
        val_mae = _validation_mae(module, val_set, val_photos, history)
        history["epoch"].append(epoch + 1)
        history["train_loss"].append(total / count)
        history["val_mae_deg"].append(val_mae)
        history["seconds"].append(round(time.perf_counter() - t0, 1))
        if val_mae < best[0]:
            best = (val_mae, {k: v.detach().clone() for k, v in module.state_dict().items()}, epoch + 1)
        say(f"[train] epoch {epoch + 1}/{recipe.epochs}: loss {total / count:.4f}, val MAE {val_mae:.3f}° "
            f"({time.perf_counter() - t0:.0f} s)")
    module.load_state_dict(best[1])
    module = module.to(memory_format=torch.contiguous_format).eval()
    history["best_epoch"] = best[2]
    history["best_val_mae_deg"] = best[0]
    history["train_seconds"] = round(time.perf_counter() - t_start, 1)
    return module, history


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def spec_for(recipe: Recipe, training: Mapping[str, Any] | None = None) -> dict[str, Any]:
    s = recipe.size
    spec: dict[str, Any] = {
        "model": {"name": f"camera_angle_{s}", "version": "1.0.0", "task": "regression",
                  "description": f"Leaning angle of the two-wheeled robot from one side-camera frame (MobileNetV2-style "
                                 f"CNN, width {recipe.width_mult:g}, {s}x{s} px), trained from scratch on virtual-camera "
                                 f"frames at known leans in ±{recipe.max_lean_deg:g}° (seed 004)."},
        "rate_hz": 100,
        "inputs": [{"name": "image", "shape": [1, s, s, 3], "layout": "NHWC", "feature_names": ["r", "g", "b"],
                    "units": ["1"],
                    "description": f"RGB camera frame ({CAMERA_PX}x{CAMERA_PX} native) through "
                                   f"edge.drivers.camera.Preprocessor(({s}, {s})) with its defaults: area resize, "
                                   "no crop, pixel/255 in 0..1, NHWC float32",
                    "normalisation": {"kind": "standard", "mean": [INPUT_MEAN] * 3, "std": [INPUT_STD] * 3}}],
        "outputs": [{"name": "lean_rad", "shape": [1, 1], "feature_names": ["lean_rad"], "units": ["rad"],
                     "description": "lean θ from upright, rad, positive leaning forward (the plant's θ; the camera view "
                                    "turns clockwise by θ)",
                     "normalisation": {"kind": "standard", "mean": [0.0], "std": [LEAN_STD_RAD]}}],
    }
    if recipe.variance:
        spec["model"]["version"] = "2.0.0"
        spec["model"]["description"] += (" Also real photographs (export.photos.TRAINING); a second output is the "
                                         "lean's log-variance (Gaussian NLL).")
        spec["outputs"].append({
            "name": "lean_log_variance", "shape": [1, 1], "feature_names": ["lean_log_variance"], "units": ["ln(rad^2)"],
            "description": "natural log of the variance of lean_rad's error, ln(σ²/rad²): σ = exp(0.5·value) rad; "
                           "large where the frame does not show which way is up",
            "normalisation": {"kind": "standard", "mean": [LOG_VAR_MEAN], "std": [LOG_VAR_STD]}})
    if training is not None:
        spec["training"] = dict(training)
    return spec


def recorded_command(args: Sequence[str]) -> str:
    return shlex.join(["python", "-m", "export.recipes.camera_angle", *args])


def _lean_of(output: Any) -> float:
    """The lean from one model call: the only output, or the first of (lean, log-variance)."""
    return float(np.asarray(output[0] if isinstance(output, (tuple, list)) else output).reshape(-1)[0])


def evaluate_models(models: Mapping[str, Any], test: FrameSet, progress: Progress | None = None) -> dict[str, Any]:
    """Per artifact: :func:`angle_metrics` of its lean on ``test``, each frame fed as the device feeds it."""
    say = progress or (lambda _m: None)
    x = to_model_input(test.frames)
    out: dict[str, Any] = {}
    for file, model in models.items():
        t0 = time.perf_counter()
        pred = np.array([_lean_of(model(x[i:i + 1])) for i in range(len(x))], np.float32)
        out[file] = angle_metrics(pred, test.lean_rad)
        say(f"[eval] {file}: MAE {out[file]['overall']['mae_deg']:.3f}° over {len(x)} test frames "
            f"({time.perf_counter() - t0:.0f} s)")
    return out


def export_samples(recipe: Recipe, data: Mapping[str, FrameSet]) -> tuple[np.ndarray, np.ndarray]:
    """(calibration, parity) model inputs of the export: ``calibration_frames`` spread evenly over the
    training frames, and the first ``parity_frames`` validation frames."""
    pick = np.linspace(0, len(data["train"]) - 1, recipe.calibration_frames).round().astype(int)
    return to_model_input(data["train"].frames[pick]), to_model_input(data["val"].frames[: recipe.parity_frames])


def requantize(path: str | Path, *, cache_dir: str | Path | None = None, progress: Progress | None = None) -> Path:
    """Rebuild ``path``'s INT8 ONNX artifact with the current scheme from its own FP32 ONNX
    (:mod:`export.requantize`), over the export's calibration and parity frames, rendered again from
    the recipe recorded in the bundle (no training; every other artifact is kept), and its test-scene
    metrics measured again on the same test frames."""
    from edge.bundle import read_bundle
    from export.data import SampleSet
    from export.requantize import requantize_bundle

    recorded = read_bundle(path).manifest.raw["training"]["recipe"]
    recipe = Recipe(**recorded)
    data = make_datasets(recipe, cache_dir, progress)
    calibration, parity = export_samples(recipe, data)
    return requantize_bundle(path, SampleSet({"image": calibration}, None, "<calibration arrays>"),
                             SampleSet({"image": parity}, None, "<evaluation arrays>"), progress=progress,
                             evaluate=lambda models: evaluate_models(models, data["test"], progress))


def calibrate_sigma(module, val_set: FrameSet, coverage: float = 0.9) -> float:
    """Scale the variance head so that ±Z90·σ covers ``coverage`` of ``val_set``'s errors (the
    training source's held-out scenes: the residuals of frames it trained on are smaller than those of
    scenes it never saw). Folds ln(scale²) into the head's bias; returns the σ scale."""
    import torch

    lean, sigma = predict_torch(module, val_set.frames, with_sigma=True)
    ratio = np.abs(lean - val_set.lean_rad) / sigma
    scale = float(np.quantile(ratio, coverage) / 1.6448536269514722)
    with torch.no_grad():
        module.var_head.bias += 2.0 * math.log(scale) / LOG_VAR_STD
    return scale


def _concat(a: FrameSet, b: FrameSet) -> FrameSet:
    return FrameSet(np.concatenate([a.frames, b.frames]), np.concatenate([a.lean_rad, b.lean_rad]),
                    np.concatenate([a.scene_seed, b.scene_seed]))


def _photo_record(recipe: Recipe, data: Mapping[str, FrameSet]) -> dict[str, Any]:
    """The manifest's note of the photo frames: source, packages, licence, scenes of each split."""
    if "photo_train" not in data:
        return {}
    from export.photos import TEST, TRAINING

    scenes = photo_split_scenes(recipe)
    return {"photos": {
        "source": TRAINING.name, "apt_packages": list(TRAINING.apt_packages), "licence": TRAINING.licence,
        "train": {"frames": len(data["photo_train"]), "scenes": scenes["photo_train"]},
        "validation": {"frames": len(data["photo_val"]), "scenes": scenes["photo_val"]},
        "never_used": f"the test source {TEST.name!r} ({', '.join(TEST.apt_packages)})",
        "cut": "hil_sim.devices.camera.render_photo at 128 px (no border at any lean up to 30°), then the Preprocessor",
    }}


def build(recipe: Recipe, out: str | Path, *, cache_dir: str | Path | None = None, command: str | None = None,
          progress: Progress | None = None, edgetpu: str = "auto", gates: Mapping[str, Any] | None = None):
    """Render, train, export to ``out`` and measure on the test scenes. Returns the ExportResult.
    ``gates``: the export's parity gates (default :class:`export.Gates`: INT8 RMSE against torch
    within 5 % of the output scale, 0.86°)."""
    from safetensors.torch import save_file

    from export import ExportOptions, Gates, export_bundle

    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    data = make_datasets(recipe, cache_dir, say)
    data_seconds = time.perf_counter() - t0
    rooms_train = len(data["train"])
    if "photo_train" in data:  # one training set: calibration frames then spread over rooms and photos too
        data["train"] = _concat(data["train"], data["photo_train"])
    module, history = train(recipe, data["train"], data["val"], say, val_photos=data.get("photo_val"))
    if recipe.variance:
        history["sigma_scale"] = calibrate_sigma(module, data.get("photo_val") or data["val"])
        say(f"[train] σ scaled by {history['sigma_scale']:.3f} for 90 % coverage on the validation frames")
    torch_test = angle_metrics(predict_torch(module, data["test"].frames), data["test"].lean_rad)
    say(f"[train] torch FP32 test MAE {torch_test['overall']['mae_deg']:.3f}°")

    calibration, parity = export_samples(recipe, data)
    training = {
        "recipe": recipe.to_dict(),
        "data": {
            "renderer": "hil_sim.devices.camera.render at the camera's native size, then the device Preprocessor",
            "camera_px": CAMERA_PX,
            "train": {"frames": rooms_train, "scene_seeds": [TRAIN_SCENE_BASE, int(data["train"].scene_seed.max()) + 1]},
            **_photo_record(recipe, data),
            "validation": {"frames": len(data["val"]), "scene_seeds": [VAL_SCENE_BASE, int(data["val"].scene_seed.max()) + 1]},
            "test": {"frames": len(data["test"]), "scene_seeds": [TEST_SCENE_BASE, int(data["test"].scene_seed.max()) + 1],
                     "lean": f"uniform in ±{recipe.max_lean_deg:g}°"},
            "never_used_scene_seeds_from": GUARD_SCENE_BASE,
            "render_seconds": round(data_seconds, 1),
        },
        "history": history,
        "torch_fp32_test": torch_test,
        "metrics_note": "errors in degrees on the test scenes: mae = mean |error|, sigma = std of the signed error, "
                        "bias = mean signed error (prediction - truth); bands by |true lean|",
    }
    with tempfile.TemporaryDirectory(prefix="camera_angle_") as tmp:
        weights = Path(tmp) / f"camera_angle_{recipe.size}.safetensors"
        save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(weights))
        result = export_bundle(
            "export.models.cnn:mobilenet_v2_angle", spec_for(recipe, training), {"image": calibration}, out,
            weights=weights, factory_kwargs=factory_kwargs(recipe), evaluation={"image": parity},
            options=ExportOptions(edgetpu=edgetpu, gates=Gates.from_dict(gates)), progress=say,
            provenance={"command": command or recorded_command(["--size", str(recipe.size), "--out", str(out)]),
                        "recipe": "export.recipes.camera_angle"},
            evaluate=lambda models: evaluate_models(models, data["test"], say),
        )
    return result


# --------------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------------


def table_rows(manifest: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Rows (size, precision, band, n, mae, sigma, bias) from a bundle manifest's stored test metrics:
    FP32 = the FP32 TFLite artifact, INT8 = the INT8 TFLite artifact (the device's)."""
    ev = manifest["training"]["evaluation"]
    size = manifest["inputs"][0]["shape"][1]
    rows = []
    for precision, file in (("FP32", "model_fp32.tflite"), ("INT8", "model_int8.tflite")):
        m = ev[file]
        for band, s in [("all", m["overall"])] + [(f"{k}°", v) for k, v in m["bands"].items()]:
            rows.append({"size": size, "precision": precision, "band": band, **s})
    return rows


def format_table(manifests: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of MAE / σ / bias per |θ| band, FP32 and INT8, for each bundle."""
    bands = ["all"] + [f"{lo:g}-{hi:g}°" for lo, hi in BANDS_DEG]
    head = "| model | precision | " + " | ".join(f"{b} MAE / σ / bias" for b in bands) + " |"
    lines = [head, "|" + "---|" * (2 + len(bands))]
    for manifest in manifests:
        rows = table_rows(manifest)
        for precision in ("FP32", "INT8"):
            cells = []
            for b in bands:
                r = next(r for r in rows if r["precision"] == precision and r["band"] == b)
                cells.append(f"{r['mae_deg']:.2f} / {r['sigma_deg']:.2f} / {r['bias_deg']:+.2f}")
            lines.append(f"| {manifest['model']['name']} | {precision} | " + " | ".join(cells) + " |")
    n = manifests[0]["training"]["evaluation"]["model_int8.tflite"]["overall"]["n"] if manifests else 0
    lines.append("")
    lines.append(f"Degrees, on {n} frames of held-out test rooms per model (leans uniform in ±30°); "
                 "σ = std of the signed error, bias = mean (prediction − truth).")
    return "\n".join(lines)


def evaluate_bundle(path: str | Path, frames: int = 1000, scene_base: int = GUARD_SCENE_BASE, seed: int = 7,
                    frames_per_scene: int = 4, progress: Progress | None = None) -> dict[str, Any]:
    """Re-measure a bundle on freshly rendered rooms (from ``scene_base``; default: the guard seeds the
    recipe never uses), every CPU artifact through ``edge.runtime.load``."""
    import edge.runtime
    from edge.bundle import read_bundle

    manifest = read_bundle(path).manifest.raw
    size = manifest["inputs"][0]["shape"][1]
    test = render_frames(frames, size, scene_base, frames_per_scene, np.random.default_rng(seed))
    models = {f: edge.runtime.load(path, artifact=f, num_threads=1) for f in ARTIFACTS}
    return evaluate_models(models, test, progress)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m export.recipes.camera_angle", description=__doc__.split("\n\n")[0])
    defaults = Recipe()
    p.add_argument("--size", type=int, default=defaults.size, help="model input side, px (64 or 96)")
    p.add_argument("--out", help="bundle to write (.edgebundle)")
    for field in dataclasses.fields(Recipe):
        if field.name == "size":
            continue
        flag = "--" + field.name.replace("_", "-")
        if field.type in ("bool", bool):
            p.add_argument(flag, type=lambda v: v.lower() in ("1", "true", "yes"), default=field.default, metavar="BOOL")
        else:
            p.add_argument(flag, type=type(field.default), default=field.default)
    p.add_argument("--cache", help="directory to keep the rendered frames in (outside the repo), reused when the data "
                                   "settings match")
    p.add_argument("--no-edgetpu", action="store_true", help="do not run edgetpu_compiler even if it is on PATH")
    p.add_argument("--report", nargs="+", metavar="BUNDLE", help="print the test-metric table stored in these bundles")
    p.add_argument("--evaluate", nargs="+", metavar="BUNDLE", help="re-measure these bundles on fresh rooms (guard seeds)")
    p.add_argument("--eval-frames", type=int, default=1000, help="frames for --evaluate")
    p.add_argument("--evaluate-photos", nargs="+", metavar="BUNDLE",
                   help="measure these bundles on the real photographs of the test source (export.photos.TEST)")
    p.add_argument("--photo-angles", type=int, default=20, help="leans per test photo for --evaluate-photos")
    p.add_argument("--requantize", nargs="+", metavar="BUNDLE",
                   help="rebuild these bundles' INT8 ONNX artifact with the current quantisation scheme from their own "
                        "FP32 ONNX, on the recipe's own calibration frames (no training; other artifacts kept)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)

    def say(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    if args.report:
        from edge.bundle import read_bundle

        print(format_table([read_bundle(b).manifest.raw for b in args.report]))
        return 0
    if args.evaluate:
        results = {}
        for b in args.evaluate:
            results[b] = evaluate_bundle(b, args.eval_frames, progress=say)
        print(json.dumps(results, indent=1))
        return 0
    if args.evaluate_photos:
        from export.recipes.camera_photos import evaluate_photos, format_photo_table, format_scene_table

        results = [evaluate_photos(b, args.photo_angles, progress=say) for b in args.evaluate_photos]
        print(json.dumps(results, indent=1) if args.json else format_photo_table(results) + "\n\n"
              + "\n\n".join(format_scene_table(r) for r in results))
        return 0
    if args.requantize:
        for b in args.requantize:
            requantize(b, cache_dir=args.cache, progress=say)
        return 0
    if not args.out:
        p.error("--out is required to build a bundle")
    recipe = Recipe(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Recipe)})
    # Recorded command: the flags that differ from the defaults, so it rebuilds the same bundle
    # (--cache, --quiet and --json do not change the bundle).
    parts = ["--size", str(recipe.size), "--out", args.out]
    for f in dataclasses.fields(Recipe):
        if f.name != "size" and getattr(recipe, f.name) != f.default:
            parts += ["--" + f.name.replace("_", "-"), str(getattr(recipe, f.name))]
    if args.no_edgetpu:
        parts.append("--no-edgetpu")
    result = build(recipe, args.out, cache_dir=args.cache, command=recorded_command(parts), progress=say,
                   edgetpu="off" if args.no_edgetpu else "auto")
    say(format_table([result.manifest]))
    if args.json:
        summary = result.summary()
        summary["evaluation"] = result.manifest["training"]["evaluation"]
        print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
