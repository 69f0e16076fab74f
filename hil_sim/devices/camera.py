"""A virtual camera for the wheeled inverted pendulum, and the same renderer as a pure function.

The robot's camera looks sideways along the wheel axle, so a lean of θ rotates the view by θ: the
scene (wall, floor, horizon, objects) turns about the image centre. Positive angles rotate the image
content clockwise, the convention of the rotated-image data set the seed work trained on.

:func:`render` ``(angle_rad, size, scene_seed, augment)`` is pure: the same arguments give the same
pixels. A scene seed fixes a procedurally generated room: a textured wall (plaster, bricks, panels,
stripes or tiles), a skirting board on the horizon, an optional ceiling band, a perspective floor
(checker, planks, tiles or carpet) fading with distance, 3-8 objects (doors, windows, frames, boxes,
balls, lamps) and the room's lighting (a gradient and a light pool). Scenes are generated once per
(seed, canvas size) and cached; a frame is one affine warp of the cached canvas (rotation, optional
offset and zoom) straight into the output size, then the augmentations: exposure gain, gamma, Gaussian
blur, motion blur, sensor noise, vignetting.

:class:`VirtualCamera` is a :class:`edge.drivers.camera_sources.FrameSource`: frames fall on the grid k / fps
of the clock, rendered from ``pose(t_s)`` (lean angle in rad, or a dict with ``angle_rad`` and
optionally ``offset_px`` (dx, dy)), with per-frame sensor noise, and with the camera faults of
:mod:`hil_sim.faults` (freeze, black frames, corrupt buffers).

Not modelled: lens distortion, rolling shutter, auto-exposure dynamics, colour processing of a real
ISP, depth parallax of objects when the robot translates (the offset is a 2-D shift).

Example::

    img = render(math.radians(12), size=96, scene_seed=3, augment=Augment(blur_sigma_px=0.8, noise_std=4))
    cam = VirtualCamera(lambda t: plant.pitch_rad, clock, size=128, fps=100)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

from edge.drivers.camera_sources import FrameSource
from hil_sim.faults import FaultSchedule

WALL_TEXTURES = ("plaster", "bricks", "panels", "stripes", "tiles")
FLOOR_TEXTURES = ("checker", "planks", "tiles", "carpet")


@dataclass(frozen=True)
class Augment:
    """Image augmentations, applied after the warp. ``exposure`` multiplies the light (1 = as
    rendered), ``gamma`` > 1 darkens mid-tones, ``blur_sigma_px`` Gaussian blur, ``motion_blur_px``
    the length of a linear blur at ``motion_angle_deg``, ``noise_std`` Gaussian noise in 0..255 units
    drawn from ``seed``, ``vignette`` the relative darkening at the corners."""

    exposure: float = 1.0
    gamma: float = 1.0
    blur_sigma_px: float = 0.0
    motion_blur_px: float = 0.0
    motion_angle_deg: float = 0.0
    noise_std: float = 0.0
    vignette: float = 0.0
    seed: int = 0

    @classmethod
    def random(cls, rng: np.random.Generator, strength: float = 1.0) -> "Augment":
        """Plausible camera conditions for training data; ``strength`` scales how far from clean."""
        s = float(strength)
        return cls(
            exposure=float(np.exp(rng.normal(0.0, 0.35 * s))),
            gamma=float(np.exp(rng.normal(0.0, 0.2 * s))),
            blur_sigma_px=float(abs(rng.normal(0.0, 0.8 * s))),
            motion_blur_px=float(abs(rng.normal(0.0, 2.0 * s))) if rng.random() < 0.3 else 0.0,
            motion_angle_deg=float(rng.uniform(0, 180)),
            noise_std=float(abs(rng.normal(0.0, 5.0 * s))),
            vignette=float(rng.uniform(0.0, 0.4 * s)),
            seed=int(rng.integers(0, 2**31 - 1)),
        )


# ---- procedural textures ------------------------------------------------------------------------
def _value_noise(rng: np.random.Generator, h: int, w: int, cell_px: float, octaves: int = 3) -> np.ndarray:
    """Smooth noise in [-1, 1] (upsampled random grids, summed over octaves)."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cell = max(1.0, cell_px / (2**o))
        gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
        grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
        up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)[:h, :w]
        out[: up.shape[0], : up.shape[1]] += amp * up
        total += amp
        amp *= 0.5
    return np.clip(out / total, -1, 1)


def _random_colour(rng: np.random.Generator, sat: tuple[float, float] = (0.1, 0.6), val: tuple[float, float] = (0.35, 0.9)) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _wall(rng: np.random.Generator, h: int, w: int, kind: str) -> np.ndarray:
    base = _random_colour(rng)
    second = _random_colour(rng)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    grain = _value_noise(rng, h, w, rng.uniform(6, 30))[..., None]
    if kind == "plaster":
        img = base + 25 * grain
    elif kind == "bricks":
        bh = rng.uniform(6, 14)
        bw = bh * rng.uniform(2.0, 3.0)
        row = np.floor(yy / bh)
        xs = xx + (row % 2) * bw / 2
        col = np.floor(xs / bw)
        jitter = np.random.default_rng(int(rng.integers(1 << 30))).uniform(-1, 1, (int(h / bh) + 2, int(w / bw) + 3)).astype(np.float32)
        brick = jitter[row.astype(int), col.astype(int)][..., None]
        mortar = ((yy % bh) < 1.2) | ((xs % bw) < 1.2)
        img = base + 22 * brick + 10 * grain
        img[mortar] = second * 0.4 + 140
    elif kind == "panels":
        pw = rng.uniform(10, 28)
        panel = np.floor(xx / pw)
        wood = np.sin(yy / rng.uniform(2, 6) + 5 * _value_noise(rng, h, w, 20)) [..., None]
        img = base + 14 * wood + 12 * np.cos(panel * 1.7)[..., None] + 8 * grain
        img[(xx % pw) < 1.0] *= 0.55
    elif kind == "stripes":
        sw = rng.uniform(4, 16)
        stripe = ((xx // sw) % 2)[..., None]
        img = base * (1 - stripe) + second * stripe + 10 * grain
    else:  # tiles
        t = rng.uniform(8, 20)
        grout = ((xx % t) < 1.0) | ((yy % t) < 1.0)
        img = base + 8 * grain + 10 * np.sign(np.sin(np.floor(xx / t) * 12.9898 + np.floor(yy / t) * 78.233))[..., None]
        img[grout] = second * 0.5 + 100
    return img


def _floor(rng: np.random.Generator, h: int, w: int, horizon_y: float, kind: str) -> np.ndarray:
    base = _random_colour(rng, sat=(0.05, 0.5), val=(0.25, 0.75))
    second = _random_colour(rng, sat=(0.05, 0.5), val=(0.2, 0.8))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dy = np.maximum(yy - horizon_y, 0.5)
    focal = w * rng.uniform(0.6, 1.0)
    cam_h = rng.uniform(0.2, 0.5)
    depth = cam_h * focal / dy  # metres along the floor
    fx = (xx - w / 2) * depth / focal
    scale = rng.uniform(0.15, 0.5)
    grain = _value_noise(rng, h, w, 8)[..., None]
    if kind == "checker":
        pattern = ((np.floor(fx / scale) + np.floor(depth / scale)) % 2)[..., None]
        img = base * (1 - pattern) + second * pattern
    elif kind == "planks":
        plank = np.floor(fx / (scale * 0.5))
        img = base + 18 * np.cos(plank * 2.3)[..., None] + 10 * np.sin(depth * 13 + plank)[..., None]
    elif kind == "tiles":
        grout = ((fx % scale) < scale * 0.06) | ((depth % scale) < scale * 0.06)
        img = np.broadcast_to(base, (h, w, 3)).copy()
        img[grout] = second * 0.6
    else:  # carpet
        img = base + 20 * grain + 10 * _value_noise(rng, h, w, 3, octaves=1)[..., None]
    # Far floor fades into its mean colour: hides the aliasing a real lens would blur away.
    fog = np.exp(-depth / rng.uniform(2.0, 6.0))[..., None]
    mean = img.reshape(-1, 3).mean(axis=0)
    return img * fog + mean * (1 - fog) + 6 * grain


def _objects(rng: np.random.Generator, img: np.ndarray, horizon_y: float) -> None:
    h, w = img.shape[:2]
    for _ in range(int(rng.integers(3, 9))):
        kind = rng.choice(["door", "window", "frame", "box", "ball", "lamp"])
        colour = tuple(float(c) for c in _random_colour(rng, sat=(0.2, 0.9), val=(0.2, 0.95)))
        x = int(rng.uniform(0.05, 0.95) * w)
        if kind == "door":
            dw, dh = int(w * rng.uniform(0.08, 0.16)), int(horizon_y * rng.uniform(0.5, 0.85))
            cv2.rectangle(img, (x, int(horizon_y) - dh), (x + dw, int(horizon_y)), colour, -1)
            cv2.rectangle(img, (x, int(horizon_y) - dh), (x + dw, int(horizon_y)), tuple(c * 0.5 for c in colour), 2)
            cv2.circle(img, (x + int(dw * 0.8), int(horizon_y) - dh // 2), 2, (220.0, 200.0, 80.0), -1)
        elif kind == "window":
            ww, wh = int(w * rng.uniform(0.08, 0.2)), int(horizon_y * rng.uniform(0.2, 0.4))
            y0 = int(horizon_y * rng.uniform(0.15, 0.5))
            sky = (rng.uniform(150, 230), rng.uniform(190, 240), 255.0)
            cv2.rectangle(img, (x, y0), (x + ww, y0 + wh), sky, -1)
            cv2.rectangle(img, (x, y0), (x + ww, y0 + wh), (235.0, 235.0, 235.0), 3)
            cv2.line(img, (x + ww // 2, y0), (x + ww // 2, y0 + wh), (235.0, 235.0, 235.0), 2)
            cv2.line(img, (x, y0 + wh // 2), (x + ww, y0 + wh // 2), (235.0, 235.0, 235.0), 2)
        elif kind == "frame":
            fw, fh = int(w * rng.uniform(0.05, 0.12)), int(horizon_y * rng.uniform(0.1, 0.25))
            y0 = int(horizon_y * rng.uniform(0.15, 0.6))
            cv2.rectangle(img, (x, y0), (x + fw, y0 + fh), colour, -1)
            cv2.rectangle(img, (x, y0), (x + fw, y0 + fh), (40.0, 30.0, 20.0), 2)
            cv2.line(img, (x + 2, y0 + fh - 3), (x + fw - 2, y0 + 3), tuple(255 - c for c in colour), 1)
        elif kind == "box":
            yb = int(horizon_y + rng.uniform(0.15, 0.9) * (h - horizon_y))
            s = (yb - horizon_y) * rng.uniform(0.4, 1.2)
            bw, bh = int(s * rng.uniform(0.8, 1.6)), int(s * rng.uniform(0.6, 1.2))
            cv2.rectangle(img, (x, yb - bh), (x + bw, yb), colour, -1)
            top = np.array([[x, yb - bh], [x + bw, yb - bh], [x + bw + bw // 5, yb - bh - bh // 5], [x + bw // 5, yb - bh - bh // 5]], np.int32)
            cv2.fillPoly(img, [top], tuple(min(255.0, c * 1.3) for c in colour))
            cv2.ellipse(img, (x + bw // 2, yb), (bw // 2 + 2, 3), 0, 0, 180, (20.0, 20.0, 20.0), -1)  # contact shadow
        elif kind == "ball":
            yb = int(horizon_y + rng.uniform(0.2, 0.9) * (h - horizon_y))
            r = max(3, int((yb - horizon_y) * rng.uniform(0.2, 0.5)))
            cv2.ellipse(img, (x, yb), (r, max(1, r // 4)), 0, 0, 360, (25.0, 25.0, 25.0), -1)
            cv2.circle(img, (x, yb - r), r, colour, -1)
            cv2.circle(img, (x - r // 3, yb - r - r // 3), max(1, r // 4), (250.0, 250.0, 250.0), -1)
        else:  # lamp: a bright shade on a pole
            yb = int(horizon_y + rng.uniform(0.05, 0.3) * (h - horizon_y))
            ph = int(horizon_y * rng.uniform(0.3, 0.6))
            cv2.line(img, (x, yb), (x, yb - ph), (50.0, 50.0, 50.0), 2)
            pts = np.array([[x - 8, yb - ph], [x + 8, yb - ph], [x + 5, yb - ph - 10], [x - 5, yb - ph - 10]], np.int32)
            cv2.fillPoly(img, [pts], (255.0, 240.0, 190.0))


@functools.lru_cache(maxsize=16)
def _scene(scene_seed: int, canvas_px: int) -> np.ndarray:
    """The lit, textured room for a seed, as a float32 canvas (read-only: shared by the cache)."""
    rng = np.random.default_rng([int(scene_seed), 0x5CE]) if scene_seed >= 0 else np.random.default_rng(0)
    c = canvas_px
    horizon_y = c * rng.uniform(0.42, 0.62)
    wall_kind = WALL_TEXTURES[int(rng.integers(len(WALL_TEXTURES)))]
    floor_kind = FLOOR_TEXTURES[int(rng.integers(len(FLOOR_TEXTURES)))]
    img = _wall(rng, c, c, wall_kind)
    if rng.random() < 0.5:  # a ceiling band: a second horizontal edge
        ceil_y = int(c * rng.uniform(0.06, 0.2))
        img[:ceil_y] = _random_colour(rng, sat=(0.0, 0.15), val=(0.7, 0.95)) + 6 * _value_noise(rng, ceil_y, c, 10)[..., None]
        img[ceil_y : ceil_y + 2] *= 0.6
    floor = _floor(rng, c, c, horizon_y, floor_kind)
    hy = int(round(horizon_y))
    img[hy:] = floor[hy:]
    board = max(2, int(c * rng.uniform(0.01, 0.035)))
    img[hy - board : hy] = _random_colour(rng, sat=(0.0, 0.3), val=(0.15, 0.95))
    img = np.ascontiguousarray(img, dtype=np.float32)
    _objects(rng, img, horizon_y)
    # Room lighting: a directional gradient plus a soft pool of light.
    yy, xx = np.mgrid[0:c, 0:c].astype(np.float32) / c
    gx, gy = rng.uniform(-0.5, 0.5, 2)
    light = 1.0 + gx * (xx - 0.5) + gy * (yy - 0.5)
    lx, ly, ls = rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.7), rng.uniform(0.15, 0.4)
    light += rng.uniform(0.1, 0.5) * np.exp(-((xx - lx) ** 2 + (yy - ly) ** 2) / (2 * ls**2))
    img *= (light * rng.uniform(0.7, 1.1))[..., None]
    out = np.clip(img, 0, 255).astype(np.float32)
    out.setflags(write=False)
    return out


def _canvas_px(w: int, h: int) -> int:
    # Big enough that any rotation of a w×h window about the centre stays inside, plus a margin
    # for offsets; rounded so nearby sizes share a cached scene.
    return int(math.ceil(math.hypot(w, h) * 1.15 / 16.0) * 16)


@functools.lru_cache(maxsize=8)
def _vignette(w: int, h: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - (w - 1) / 2) / (w / 2)) ** 2 + ((yy - (h - 1) / 2) / (h / 2)) ** 2
    return (r2 / 2.0)[..., None]


def render(
    angle_rad: float,
    size: int | tuple[int, int] = 96,
    *,
    scene_seed: int = 0,
    augment: Augment | None = None,
    offset_px: tuple[float, float] = (0.0, 0.0),
    zoom: float = 1.0,
) -> np.ndarray:
    """Render the view at lean ``angle_rad`` as an H×W×3 uint8 RGB image. ``size`` is one side of a
    square or (w, h); ``offset_px`` shifts the scene before the rotation (robot translation);
    ``zoom`` > 1 magnifies. Pure: equal arguments give equal pixels."""
    w, h = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if w < 8 or h < 8:
        raise ValueError(f"size must be at least 8 px, got {(w, h)}")
    if not math.isfinite(angle_rad):
        raise ValueError(f"angle_rad must be finite, got {angle_rad}")
    c = _canvas_px(w, h)
    scene = _scene(int(scene_seed), c)
    m = cv2.getRotationMatrix2D((c / 2.0, c / 2.0), -math.degrees(angle_rad), float(zoom))  # minus: clockwise
    m[0, 2] += offset_px[0] - (c - w) / 2.0
    m[1, 2] += offset_px[1] - (c - h) / 2.0
    img = cv2.warpAffine(scene, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if augment is not None:
        img = _augment(img, augment)
    return np.clip(img, 0, 255).astype(np.uint8) if img.dtype != np.uint8 else img


#: The largest lean a photo frame is cut for: the crop's side is the same at every lean up to it, so
#: neither a border nor the crop's scale tells the angle.
PHOTO_MAX_LEAN_RAD = math.radians(30.0)


def render_photo(
    photo: np.ndarray,
    angle_rad: float,
    size: int = 128,
    *,
    augment: Augment | None = None,
    zoom: float = 1.0,
    offset: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """The view of a real photograph ``photo`` (H×W×3 uint8 RGB, the scene behind the robot) at lean
    ``angle_rad``: the photo turned clockwise by the lean about the crop's centre and cut to a
    ``size``-px square that lies inside the photo at every lean up to :data:`PHOTO_MAX_LEAN_RAD`
    (no border, no corner shows the rotation). ``zoom`` ≥ 1 cuts a smaller square; ``offset`` in
    [-1, 1]² moves the crop's centre over the room the zoom leaves (fractions of it). Then the
    augmentations, as :func:`render`."""
    if not math.isfinite(angle_rad) or abs(angle_rad) > PHOTO_MAX_LEAN_RAD + 1e-9:
        raise ValueError(f"angle_rad must be finite and within ±{PHOTO_MAX_LEAN_RAD:.4f} rad for a photo frame, "
                         f"got {angle_rad}")
    if zoom < 1.0:
        raise ValueError(f"zoom must be >= 1 (a wider cut would show the photo's border), got {zoom}")
    h, w = photo.shape[:2]
    reach = math.cos(PHOTO_MAX_LEAN_RAD) + math.sin(PHOTO_MAX_LEAN_RAD)  # a turned square's extent / its side
    inner_w, inner_h = w - 4.0, h - 4.0  # 2 px inside the edge: bilinear samples never blend it in
    side = min(inner_w, inner_h) / reach / float(zoom)
    free_x, free_y = (inner_w - side * reach) / 2.0, (inner_h - side * reach) / 2.0
    cx = w / 2.0 + float(np.clip(offset[0], -1, 1)) * free_x
    cy = h / 2.0 + float(np.clip(offset[1], -1, 1)) * free_y
    m = cv2.getRotationMatrix2D((cx, cy), -math.degrees(angle_rad), size / side)  # minus: clockwise, as render
    m[0, 2] += size / 2.0 - cx
    m[1, 2] += size / 2.0 - cy
    img = cv2.warpAffine(photo, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if augment is not None:
        img = _augment(img, augment)
    return np.clip(img, 0, 255).astype(np.uint8) if img.dtype != np.uint8 else img


def _augment(img: np.ndarray, a: Augment) -> np.ndarray:
    h, w = img.shape[:2]
    if a.exposure != 1.0:
        img = img * a.exposure
    if a.gamma != 1.0:
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** a.gamma
    if a.blur_sigma_px > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), a.blur_sigma_px)
    if a.motion_blur_px >= 1.0:
        n = int(round(a.motion_blur_px)) | 1
        kernel = np.zeros((n, n), np.float32)
        kernel[n // 2, :] = 1.0 / n
        rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), a.motion_angle_deg, 1.0)
        kernel = cv2.warpAffine(kernel, rot, (n, n))
        kernel /= max(kernel.sum(), 1e-6)
        img = cv2.filter2D(img, -1, kernel)
    if a.vignette > 0:
        img = img * (1.0 - a.vignette * _vignette(w, h))
    if a.noise_std > 0:
        img = img + np.random.default_rng(a.seed).normal(0.0, a.noise_std, img.shape).astype(np.float32)
    return img


class VirtualCamera(FrameSource):
    """A camera on the plant: frames at ``fps`` on ``clock``, rendered from ``pose(t_s)``.

    ``size`` one side or (w, h) px; ``scene_seed`` the room; ``augment`` fixed conditions (its
    noise is replaced by ``noise_std`` sensor noise drawn fresh per frame from ``seed``); faults
    ``camera_freeze`` / ``black_frames`` / ``camera_corrupt`` targeted at ``name``. ``photo`` (H×W×3
    uint8 RGB, e.g. one of :func:`export.photos.load`) replaces the procedural room by a real
    photograph, rendered by :func:`render_photo` (square frames; leans beyond ±30° are clipped to it,
    and the pose's offset is ignored). On a clock with
    tickers the pose is taken when each frame falls due (``record_pose``), so a stateful plant is
    asked only about its present; otherwise ``pose(t)`` is called at read time for the frame's time.
    """

    name = "virtual"

    def __init__(
        self,
        pose: Callable[[float], Any],
        clock: Any,
        *,
        size: int | tuple[int, int] = 128,
        fps: float = 100.0,
        scene_seed: int = 0,
        augment: Augment | None = None,
        noise_std: float = 2.0,
        seed: int = 0,
        faults: FaultSchedule | None = None,
        name: str = "camera",
        record_pose: bool = True,
        photo: np.ndarray | None = None,
    ):
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.pose = pose
        self.clock = clock
        self.size = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.fps = float(fps)
        self.scene_seed = scene_seed
        if photo is not None and (photo.ndim != 3 or photo.shape[2] != 3 or self.size[0] != self.size[1]):
            raise ValueError(f"photo must be H×W×3 RGB and the frames square; got photo {photo.shape}, size {self.size}")
        self.photo = photo
        self.augment = augment or Augment()
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(seed)
        self.faults = faults if faults is not None else FaultSchedule()
        self.name = name
        self.frames_rendered = 0
        self._k = None
        self._latest: tuple[np.ndarray, float] | None = None
        # A stateful plant answers only for "now": on a clock with tickers the pose is recorded when
        # each frame falls due (the exposure instant) and rendered later, when a frame is read.
        self._poses: dict[int, Any] = {}
        self._ticker = None
        if record_pose and hasattr(clock, "add_ticker"):
            k0 = math.ceil(clock.now() * self.fps - 1e-9)
            self._ticker = clock.add_ticker(1.0 / self.fps, self._record, first_s=k0 / self.fps)

    def _record(self, t_s: float) -> None:
        k = round(t_s * self.fps)
        self._poses[k] = self.pose(t_s)
        for old in [j for j in self._poses if j < k - 1]:
            del self._poses[old]

    def _pose_at(self, k: int) -> Any:
        if self._ticker is not None and k in self._poses:
            return self._poses[k]
        return self.pose(k / self.fps)

    def detach(self) -> None:
        """Stop recording poses (removes the clock ticker). Safe to call twice."""
        if self._ticker is not None:
            self.clock.remove_ticker(self._ticker)
            self._ticker = None

    def _capture(self, timeout_s: float | None) -> tuple[np.ndarray, float] | None:
        k = math.floor(self.clock.now() * self.fps + 1e-9)
        if k == self._k:
            return self._latest
        self._k = k
        t_s = k / self.fps
        if self._latest is not None and self.faults.is_active("camera_freeze", t_s, self.name):
            return self._latest  # the sensor delivers nothing new: same pixels, same timestamp
        w, h = self.size
        if self.faults.is_active("black_frames", t_s, self.name):
            image = np.clip(self.rng.normal(2.0, self.noise_std, (h, w, 3)), 0, 255).astype(np.uint8)
        else:
            p = self._pose_at(k)
            angle, offset = (float(p.get("angle_rad", 0.0)), tuple(p.get("offset_px", (0.0, 0.0)))) if isinstance(p, dict) else (float(p), (0.0, 0.0))
            aug = Augment(**{**self.augment.__dict__, "noise_std": self.noise_std, "seed": int(self.rng.integers(0, 2**31 - 1))})
            if self.photo is not None:
                lean = float(np.clip(angle, -PHOTO_MAX_LEAN_RAD, PHOTO_MAX_LEAN_RAD))
                image = render_photo(self.photo, lean, self.size[0], augment=aug)
            else:
                image = render(angle, self.size, scene_seed=self.scene_seed, augment=aug, offset_px=offset)
        if self.faults.is_active("camera_corrupt", t_s, self.name):
            image = image[: h // 2]  # a truncated buffer
        self.frames_rendered += 1
        self._latest = (image, t_s)
        return self._latest
