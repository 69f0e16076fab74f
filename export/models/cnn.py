"""MobileNetV2-style CNN for the camera leaning-angle estimator (the angle in rad, optionally its log-variance).

Inverted residual blocks (1x1 expand -> 3x3 depthwise -> 1x1 linear projection, residual when the
stride is 1 and the width is unchanged), ReLU6, a width multiplier, global average pooling and a
linear head. BatchNorm folds into the convolutions when exported in eval mode, so the exported graph
is CONV_2D / DEPTHWISE_CONV_2D / ADD / MEAN / FULLY_CONNECTED: all EdgeTPU-mappable.

The module takes NCHW (PyTorch's layout); the bundle's user-facing layout is NHWC (camera frames are
HWC) and the export pipeline records the permutation.

Example::

    model = mobilenet_v2_angle(input_size=64, width_mult=0.35)
    angle = model(torch.zeros(1, 3, 64, 64))     # (1, 1), normalised angle
    frames, angle_rad = tilted_bar_frames(np.random.default_rng(0), n=160, size=32, bar_width=0.08)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

# (expansion t, output channels c, repeats n, first stride s), as in MobileNetV2.
MOBILENET_V2_SETTINGS: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


def _make_divisible(value: float, divisor: int = 8) -> int:
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def _conv_bn_relu6(c_in: int, c_out: int, kernel: int, stride: int, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU6(inplace=True),
    )


class InvertedResidual(nn.Module):
    """MobileNetV2 block: expand (1x1) -> depthwise (3x3, stride) -> project (1x1, linear)."""

    def __init__(self, c_in: int, c_out: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = c_in * expansion
        self.use_residual = stride == 1 and c_in == c_out
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(_conv_bn_relu6(c_in, hidden, 1, 1))
        layers += [
            _conv_bn_relu6(hidden, hidden, 3, stride, groups=hidden),
            nn.Conv2d(hidden, c_out, 1, 1, 0, bias=False),
            nn.BatchNorm2d(c_out),
        ]
        self.block = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.use_residual else y


class MobileNetV2Regressor(nn.Module):
    """MobileNetV2 backbone with a regression head of ``n_outputs`` values.

    ``width_mult`` scales every width; ``settings`` lets small variants drop stages;
    ``last_channels`` is the width of the final 1x1 conv before pooling; ``zero_init_residual``
    zeroes the last BatchNorm scale of every residual block (Goyal et al. 2017), without which the
    leaning-angle regression sat for tens of thousands of frames predicting a constant.
    ``variance_head`` adds a second linear head on the same pooled features, the log-variance of the
    first output: ``forward`` then returns ``(value, log_variance)``, two tensors, so each is its own
    output with its own INT8 scale (one shared tensor would quantise the angle at the log-variance's
    much wider range).
    """

    def __init__(self, n_outputs: int = 1, width_mult: float = 1.0, in_channels: int = 3,
                 settings: Sequence[tuple[int, int, int, int]] = MOBILENET_V2_SETTINGS,
                 last_channels: int = 1280, dropout_p: float = 0.2, zero_init_residual: bool = False,
                 variance_head: bool = False) -> None:
        super().__init__()
        c = _make_divisible(32 * width_mult)
        features: list[nn.Module] = [_conv_bn_relu6(in_channels, c, 3, 2)]
        for t, ch, n, s in settings:
            c_out = _make_divisible(ch * width_mult)
            for i in range(n):
                features.append(InvertedResidual(c, c_out, s if i == 0 else 1, t))
                c = c_out
        last = _make_divisible(last_channels * max(1.0, width_mult))
        features.append(_conv_bn_relu6(c, last, 1, 1))
        self.features = nn.Sequential(*features)
        self.dropout = nn.Dropout(dropout_p)
        self.head = nn.Linear(last, n_outputs)
        self.var_head = nn.Linear(last, n_outputs) if variance_head else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:  # each residual block starts as the identity: a deep net trains from scratch
            for m in self.modules():
                if isinstance(m, InvertedResidual) and m.use_residual:
                    nn.init.zeros_(m.block[-1].weight)
        if self.var_head is not None:  # start at log-variance 0: unit variance in normalised units
            nn.init.zeros_(self.var_head.weight)
            nn.init.zeros_(self.var_head.bias)

    def forward(self, image: torch.Tensor):
        x = self.features(image)
        x = self.dropout(x.mean(dim=(2, 3)))  # global average pooling -> MEAN over H, W (EdgeTPU supports it)
        if self.var_head is None:
            return self.head(x)
        return self.head(x), self.var_head(x)


def mobilenet_v2_angle(input_size: int = 64, width_mult: float = 0.35, last_channels: int = 1280,
                       zero_init_residual: bool = False, variance: bool = False) -> MobileNetV2Regressor:
    """Leaning-angle CNN for 64/96/128 px camera frames: the angle (rad, normalised) and, with
    ``variance``, its log-variance (in normalised units) as a second output.

    ``input_size`` is informational (the network is fully convolutional); it must be a multiple of 32.
    """
    if input_size % 32:
        raise ValueError(f"input_size must be a multiple of 32 (the network downsamples by 32), got {input_size}")
    return MobileNetV2Regressor(1, width_mult=width_mult, last_channels=last_channels, zero_init_residual=zero_init_residual,
                                variance_head=variance)


def tiny_cnn(width_mult: float = 0.25, last_channels: int = 64) -> MobileNetV2Regressor:
    """A three-stage MobileNetV2-style net for tests and examples (downsamples by 8)."""
    settings = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 1, 2))
    return MobileNetV2Regressor(1, width_mult=width_mult, settings=settings, last_channels=last_channels)


def tilted_bar_frames(rng: np.random.Generator, n: int, size: int, bar_width: float) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic task for the angle CNN (tests, benchmarks): ``n`` NHWC float32 frames (0..255, noise
    σ 5) of a bright bar through the centre, tilted by an angle drawn uniformly in ±0.4 rad, and those
    angles (rad, shape ``(n,)``). ``bar_width``: the bar's Gaussian half-width as a fraction of the
    frame. Draws the angles first, then each frame's noise, from ``rng``."""
    angle_rad = rng.uniform(-0.4, 0.4, n).astype(np.float32)
    yy, xx = np.mgrid[0:size, 0:size] / size - 0.5
    frames = np.empty((n, size, size, 3), np.float32)
    for i, a in enumerate(angle_rad):
        distance = np.abs(np.cos(a) * xx - np.sin(a) * yy)
        frames[i] = (255 * np.exp(-(distance / bar_width) ** 2)[..., None] * np.array([1.0, 0.8, 0.6])
                     + rng.normal(0, 5, (size, size, 3)))
    return frames, angle_rad
