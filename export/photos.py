"""Real photographs that Debian packages ship, for training and judging the camera lean-angle model.

Two disjoint sources, each a fixed list of the package's files that are photographs (the packages'
other files are drawings and renders, left out):

- :data:`TRAINING` — ``plasma-workspace-wallpapers`` (KDE Visual Design Group, GPL-2+) and
  ``mate-backgrounds`` (the MATE artists' nature set, GPL-2+): landscapes, close-ups, objects.
- :data:`TEST` — ``lomiri-wallpapers-16.04`` and ``lomiri-wallpapers-20.04`` (the Ubuntu Touch
  community's photo contest: other photographers, CC-BY-4.0 / CC-BY-SA-4.0 / CC0-1.0 per file, see
  ``/usr/share/doc/lomiri-wallpapers-16.04/copyright``). Training and model selection never read it.

Each photo is one distinct scene. ``shows_up`` says whether the picture shows which way is up (a
horizon, trees, buildings, a standing object); the others (a top-down view of objects, an abstract
texture, a blank wall of leaves) are the *ambiguous* scenes, where the model's variance must be
large. The labels were set by looking at each picture once, before any model was run on it.

Nothing is downloaded: :func:`load` reads the files where the packages install them and raises
:class:`PhotosMissing` naming the ``apt-get install`` line when they are absent. Photos are shrunk
(area resampling) to :data:`WORKING_SHORT_SIDE_PX` on their short side once, at load.

Example::

    photos = load(TEST)                 # list[Photo], RGB uint8
    print(len(photos), sum(p.shows_up for p in photos))
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from edge.errors import UnavailableError

WORKING_SHORT_SIDE_PX = 400  # a 128 px frame crops at most ~290 px of it: warps never alias far
ROOT_ENV = "EDGE_PHOTO_ROOT"  # a prefix to look under instead of / (an unpacked .deb: dpkg -x PKG.deb DIR)


class PhotosMissing(UnavailableError):
    """The packages that ship a photo source are not installed."""


@dataclass(frozen=True)
class PhotoSource:
    """A named list of photographs: (path as installed, scene name, shows which way is up)."""

    name: str
    apt_packages: tuple[str, ...]
    licence: str
    files: tuple[tuple[str, str, bool], ...]

    @property
    def apt_line(self) -> str:
        return "apt-get install -y --no-install-recommends " + " ".join(self.apt_packages)


@dataclass(frozen=True)
class Photo:
    scene: str
    source: str
    shows_up: bool
    image: np.ndarray  # (H, W, 3) uint8 RGB, short side WORKING_SHORT_SIDE_PX
    path: str


_PLASMA = "/usr/share/wallpapers/{}/contents/images/"
_MATE = "/usr/share/backgrounds/mate/nature/{}.jpg"
_LOMIRI = "/usr/share/backgrounds/{}.jpg"

TRAINING = PhotoSource(
    name="debian-plasma-mate",
    apt_packages=("plasma-workspace-wallpapers", "mate-backgrounds"),
    licence="GPL-2+ (both packages' debian/copyright)",
    files=tuple([(_PLASMA.format(n), n, up) for n, up in (
        ("BytheWater", True), ("ColdRipple", True), ("ColorfulCups", False), ("DarkestHour", True),
        ("EveningGlow", True), ("FallenLeaf", True), ("Grey", False), ("Kite", True), ("OneStandsOut", False),
        ("Path", True), ("summer_1am", True))]
        + [(_MATE.format(n), n, up) for n, up in (
            ("Aqua", True), ("Blinds", True), ("Dune", True), ("FreshFlower", False), ("Garden", True),
            ("GreenMeadow", True), ("LadyBird", True), ("RainDrops", True), ("Storm", True), ("TwoWings", True),
            ("Wood", False), ("YellowFlower", True))]),
)

TEST = PhotoSource(
    name="debian-lomiri",
    apt_packages=("lomiri-wallpapers-16.04", "lomiri-wallpapers-20.04"),
    licence="CC-BY-4.0, CC-BY-SA-4.0 or CC0-1.0 per file (debian/copyright)",
    files=tuple((_LOMIRI.format(n), n.split("_by_")[0], up) for n, up in (
        ("aitzgorri_by_Aitzol_Berasategi", True), ("Bridge_by_Sander_Klootwijk", True), ("Dragonfly_by_Bolly", True),
        ("free_by_Peter_Nerlich", True), ("friends_by_Aitzol_Berasategi", True), ("greentock_by_Peter_Nerlich", True),
        ("life_by_Aitzol_Berasategi", True), ("picosdeeuropa_by_Aitzol_Berasategi", True),
        ("Picture_1A_by_freespace", True), ("seeding_by_Clements_Engelhardt", True),
        ("sunset_by_Aitzol_Berasategi", True), ("Wine_by_Jakkub_Mede", True), ("Kleiber_by_Lukas_Baubkus", True),
        ("Picture_0B_by_freespace", False),          # a bowl seen from above: no up
        ("analogpattern_by_Peter_Nerlich", False))),  # an abstract texture
)

SOURCES = {s.name: s for s in (TRAINING, TEST)}


def _root() -> Path:
    return Path(os.environ.get(ROOT_ENV) or "/")


def _resolve(path: str) -> Path | None:
    """The installed file; a Plasma wallpaper directory resolves to its image nearest 1280 px wide."""
    p = _root() / path.lstrip("/")
    if path.endswith("/"):
        if not p.is_dir():
            return None
        images = sorted(p.glob("*.jpg")) + sorted(p.glob("*.png"))
        if not images:
            return None
        return min(images, key=lambda f: abs(int(f.stem.split("x")[0]) - 1280) if f.stem.split("x")[0].isdigit() else 1e9)
    return p if p.is_file() else None


def available(source: PhotoSource) -> bool:
    """Every file of ``source`` is installed."""
    return all(_resolve(f) is not None for f, _, _ in source.files)


def shrink(image: np.ndarray, short_side_px: int = WORKING_SHORT_SIDE_PX) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    k = short_side_px / min(h, w)
    if k >= 1.0:
        return np.ascontiguousarray(image)
    return cv2.resize(image, (round(w * k), round(h * k)), interpolation=cv2.INTER_AREA)


def load(source: PhotoSource, scenes: Sequence[str] | None = None) -> list[Photo]:
    """The photos of ``source`` (only ``scenes`` if given), RGB uint8, shrunk by :func:`shrink`.
    Raises :class:`PhotosMissing` with the install line if a file is absent."""
    import cv2

    missing = [f for f, _, _ in source.files if _resolve(f) is None]
    if missing:
        raise PhotosMissing(
            f"photo source {source.name!r}: expected {len(source.files)} photographs under {_root()}, "
            f"{len(missing)} absent (first: {missing[0]}); install them with `{source.apt_line}` "
            f"(or point {ROOT_ENV} at a directory where the .deb files are unpacked)")
    out = []
    for f, scene, up in source.files:
        if scenes is not None and scene not in scenes:
            continue
        path = _resolve(f)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise PhotosMissing(f"photo {path} of source {source.name!r} is installed but unreadable as an image; "
                                f"reinstall it with `{source.apt_line}`")
        out.append(Photo(scene, source.name, up, shrink(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)), str(path)))
    return out
