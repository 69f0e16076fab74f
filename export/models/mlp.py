"""Feature-vector MLPs: the van roll + sideslip estimator and the EV brake-pressure estimator.

Inputs and outputs are *normalised* tensors; the bundle's manifest carries the normalisation and the
device runtime applies it, so the module never sees physical units.

Example::

    model = roll_sideslip_mlp()            # 6 -> 30 -> 60 -> 90 -> 180 -> 90 -> 2, ReLU
    y = model(torch.zeros(1, 6))           # (1, 2): normalised roll, sideslip
    brake = brake_pressure_mlp(in_features=18, dropout_p=0.2)
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class MLP(nn.Module):
    """Fully connected network: Linear -> ReLU (-> Dropout) per hidden layer, then a linear head.

    ``dropout_p`` applies after every hidden activation (and to the input when ``input_dropout``);
    dropout is inactive in ``eval()`` and so never reaches the exported graph.
    """

    def __init__(self, in_features: int, hidden: Sequence[int], out_features: int, dropout_p: float = 0.0,
                 input_dropout: bool = False) -> None:
        super().__init__()
        if in_features <= 0 or out_features <= 0 or any(h <= 0 for h in hidden):
            raise ValueError(f"MLP sizes must be positive: in={in_features}, hidden={list(hidden)}, out={out_features}")
        if not 0.0 <= dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {dropout_p}")
        self.in_features = in_features
        self.out_features = out_features
        layers: list[nn.Module] = []
        if input_dropout and dropout_p > 0:
            layers.append(nn.Dropout(dropout_p))
        width = in_features
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            if dropout_p > 0:
                layers.append(nn.Dropout(dropout_p))
            width = h
        layers.append(nn.Linear(width, out_features))
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


def roll_sideslip_mlp(in_features: int = 6, out_features: int = 2) -> MLP:
    """The van estimator: (ax, ay, roll rate, yaw rate, steering angle, vx) -> (roll, sideslip).

    6 -> 30 -> 60 -> 90 -> 180 -> 90 -> 2 with ReLU, as in the roll/sideslip study.
    """
    return MLP(in_features, (30, 60, 90, 180, 90), out_features)


def brake_pressure_mlp(in_features: int = 18, out_features: int = 1, dropout_p: float = 0.2,
                       input_dropout: bool = True) -> MLP:
    """The EV brake-pressure estimator: CAN features scaled 0..1 -> wheel-cylinder pressure.

    Three hidden layers 60 -> 40 -> 20, ReLU, dropout on the input and hidden layers (the study found
    that placement best). ``in_features`` depends on the running mean/std features chosen.
    """
    return MLP(in_features, (60, 40, 20), out_features, dropout_p=dropout_p, input_dropout=input_dropout)


def tiny_mlp(in_features: int = 6, out_features: int = 2, hidden: int = 16) -> MLP:
    """A small MLP for tests and examples."""
    return MLP(in_features, (hidden, hidden), out_features)
