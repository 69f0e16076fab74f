"""The scene renderer: purity, variety, the rotation convention, sizes and augmentations."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hil_sim.clock import SimClock
from hil_sim.devices.camera import Augment, VirtualCamera, render


def test_render_is_pure_and_seeds_make_different_rooms():
    a = render(0.1, 96, scene_seed=4)
    assert np.array_equal(a, render(0.1, 96, scene_seed=4))
    others = [render(0.1, 96, scene_seed=s) for s in range(5, 10)]
    assert all(np.abs(a.astype(int) - o).mean() > 10 for o in others)


@pytest.mark.parametrize("size", [64, 96, 128, (320, 240)])
def test_sizes_and_dtype(size):
    img = render(-0.3, size, scene_seed=1)
    w, h = (size, size) if isinstance(size, int) else size
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    assert img.std() > 15  # textured, not flat


def test_positive_angle_rotates_the_content_clockwise():
    """Rendering at θ equals rotating the θ = 0 view clockwise by θ about the centre (in the middle
    of the image, where both are defined)."""
    theta = math.radians(20)
    upright = render(0.0, 128, scene_seed=2).astype(np.float32)
    m = cv2.getRotationMatrix2D((63.5, 63.5), -math.degrees(theta), 1.0)  # OpenCV: positive = counter-clockwise
    expected = cv2.warpAffine(upright, m, (128, 128))
    got = render(theta, 128, scene_seed=2).astype(np.float32)
    centre = (slice(34, 94), slice(34, 94))
    err_cw = np.abs(got[centre] - expected[centre]).mean()
    m_ccw = cv2.getRotationMatrix2D((63.5, 63.5), math.degrees(theta), 1.0)
    err_ccw = np.abs(got[centre] - cv2.warpAffine(upright, m_ccw, (128, 128))[centre]).mean()
    assert err_cw < 6 and err_ccw > 3 * err_cw


def test_angles_are_distinguishable_a_cnn_has_something_to_learn():
    base = render(0.0, 64, scene_seed=3).astype(int)
    diffs = [np.abs(render(math.radians(d), 64, scene_seed=3).astype(int) - base).mean() for d in (1, 5, 15)]
    assert 0 < diffs[0] < diffs[1] < diffs[2]


def test_augmentations_change_the_image_deterministically():
    clean = render(0.2, 96, scene_seed=5)
    aug = Augment(exposure=0.5, blur_sigma_px=1.5, noise_std=8, vignette=0.3, motion_blur_px=5, seed=9)
    a = render(0.2, 96, scene_seed=5, augment=aug)
    assert np.array_equal(a, render(0.2, 96, scene_seed=5, augment=aug))
    assert a.mean() < 0.7 * clean.mean()  # darker exposure
    def lap(im):
        return cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()
    assert lap(render(0.2, 96, scene_seed=5, augment=Augment(blur_sigma_px=2.0))) < 0.5 * lap(clean)
    rng = np.random.default_rng(0)
    randoms = [Augment.random(rng) for _ in range(20)]
    assert len({r.seed for r in randoms}) == 20 and all(r.exposure > 0 for r in randoms)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        render(float("nan"))
    with pytest.raises(ValueError):
        render(0.0, 4)


def test_virtual_camera_takes_the_pose_at_each_frame_instant():
    clock = SimClock()
    asked = []
    cam = VirtualCamera(lambda t: asked.append(t) or {"angle_rad": 0.1, "offset_px": (2.0, 0.0)}, clock, size=32, fps=50, noise_std=0)
    clock.sleep(0.05)
    assert asked == [pytest.approx(t) for t in (0.0, 0.02, 0.04)]  # on the frame grid, as they fall due
    image, t_s = cam.capture()
    assert t_s == pytest.approx(0.04) and len(asked) == 3  # rendering reuses the recorded pose
    assert np.array_equal(image, render(0.1, 32, scene_seed=0, offset_px=(2.0, 0.0)))  # noise off: the pure render
    again = cam.capture()
    assert again[1] == t_s and again[0] is image  # the same frame until the next one is due


def test_virtual_camera_without_recording_asks_the_pose_for_the_read_frame():
    clock = SimClock()
    asked = []
    cam = VirtualCamera(lambda t: asked.append(t) or 0.0, clock, size=16, fps=50, record_pose=False)
    clock.sleep(0.05)
    cam.capture()
    assert asked == [pytest.approx(0.04)]


def _framed_photo(h: int = 300, w: int = 420) -> np.ndarray:
    """Mid-grey with a one-pixel black frame: any frame that reaches past the photo shows black."""
    photo = np.full((h, w, 3), 128, np.uint8)
    photo[0, :] = photo[-1, :] = photo[:, 0] = photo[:, -1] = 0
    return photo


@pytest.mark.parametrize("lean_deg", [-30.0, -12.0, 0.0, 30.0])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (1.0, 1.0), (-1.0, 1.0), (1.0, -1.0)])
def test_a_photo_frame_never_shows_the_photos_border(lean_deg, offset):
    from hil_sim.devices.camera import render_photo

    for zoom in (1.0, 1.7):
        img = render_photo(_framed_photo(), math.radians(lean_deg), 128, zoom=zoom, offset=offset)
        assert img.shape == (128, 128, 3) and img.min() > 100


def test_a_photo_turns_clockwise_with_a_positive_lean_as_the_rooms_do():
    from hil_sim.devices.camera import render_photo

    photo = np.zeros((300, 420, 3), np.uint8)
    photo[:150] = 220                                  # bright sky over a dark ground: a level horizon
    img = render_photo(photo, math.radians(10.0), 128).astype(float).mean(axis=2)
    def horizon_row(col):
        return int(np.argmax(img[:, col] < 110))
    assert horizon_row(110) > horizon_row(18) + 10     # clockwise: the right side of the horizon went down
    with pytest.raises(ValueError):
        render_photo(photo, math.radians(31.0), 128)   # beyond the lean the crop is cut for
    with pytest.raises(ValueError):
        render_photo(photo, 0.0, 128, zoom=0.9)


def test_the_virtual_camera_can_look_at_a_photo():
    from hil_sim.clock import SimClock
    from hil_sim.devices.camera import VirtualCamera, render_photo

    photo = _framed_photo()
    clock = SimClock()
    cam = VirtualCamera(lambda t: math.radians(5.0), clock, size=128, fps=100, noise_std=0.0, photo=photo)
    image, _ = cam.capture()
    np.testing.assert_allclose(image.astype(float), render_photo(photo, math.radians(5.0), 128).astype(float), atol=1)
