"""Shared fixtures. Tests never touch real hardware unless marked ``hardware``."""

from __future__ import annotations

import shutil
import tempfile

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def can_root():
    """A fresh directory for the ``edge_sim`` CAN medium, removed afterwards (under /tmp: a Unix socket
    path must fit in 107 bytes, and pytest's tmp_path may not)."""
    root = tempfile.mkdtemp(prefix="es", dir="/tmp")
    yield root
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def buses(can_root):
    """``buses(channel="veh")`` opens an ``edge_sim`` bus on ``can_root``; every one is shut down after the test."""
    import can

    made = []

    def bus(channel: str = "veh"):
        made.append(can.Bus(interface="edge_sim", channel=channel, root=can_root))
        return made[-1]

    yield bus
    for b in made:
        b.shutdown()
