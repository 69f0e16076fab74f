"""Traction-loss labels from wheel slip with hysteresis, as seed 001 §2.4.2 defines them.

Per time step the slip of each wheel is wheel speed − ground speed (m/s); s_t is the largest
magnitude over the four wheels (the seed writes max of the slips; a locked wheel's slip is negative,
so lock-ups would never label with a signed max: we take magnitudes). The event is entered when the
instantaneous s_t ≥ T and left when the rolling mean s̄_t of a short history falls under β·T::

    prep label given            → reset phase and history, label PREP
    not in event and s_t ≥ T    → EVENT           not in event and s_t < T  → GRIP
    in event and s̄_t < β·T      → GRIP            in event and s̄_t ≥ β·T    → EVENT

s̄_t = (1/N_t)·Σ s_i over the current history (at most ``history`` samples, N_t its length). The seed
does not give the history length; 5 samples (0.25 s at the dataset's 20 Hz) is our assumption. The
history keeps filling in every phase (the seed resets it only on a prep label).

Example::

    labels = slip_hysteresis_labels(max_slip, threshold_mps=2.0, exit_multiplier=0.5, event="LOCKUP")
"""

from __future__ import annotations

from collections import deque

import numpy as np

from edge.errors import EdgeValueError

GRIP = "GRIP"
PREP = "PREP"


class SlipHysteresisLabeller:
    """The seed's live state machine: feed one s_t per step, get its label."""

    def __init__(self, threshold_mps: float, exit_multiplier: float, event: str = "EVENT", history: int = 5):
        if not threshold_mps > 0:
            raise EdgeValueError(f"threshold_mps must be > 0, got {threshold_mps}")
        if not 0 < exit_multiplier <= 1:
            raise EdgeValueError(f"exit_multiplier (β) must be in (0, 1], got {exit_multiplier}")
        if history < 1:
            raise EdgeValueError(f"history must be >= 1 sample, got {history}")
        self.threshold_mps = float(threshold_mps)
        self.exit_threshold_mps = float(exit_multiplier) * self.threshold_mps
        self.event = event
        self._history: deque[float] = deque(maxlen=int(history))
        self.in_event = False

    def update(self, max_slip_mps: float, prep: bool = False) -> str:
        if prep:
            self.in_event = False
            self._history.clear()
            return PREP
        slip = abs(float(max_slip_mps))
        self._history.append(slip)
        if not self.in_event:
            self.in_event = slip >= self.threshold_mps
        else:
            self.in_event = sum(self._history) / len(self._history) >= self.exit_threshold_mps
        return self.event if self.in_event else GRIP


def max_wheel_slip(wheel_slips_mps: np.ndarray) -> np.ndarray:
    """s_t from per-wheel slips shaped (4, T) or (T, 4) → (T,): largest magnitude across wheels."""
    slips = np.asarray(wheel_slips_mps, dtype=float)
    if slips.ndim != 2 or 4 not in slips.shape:
        raise EdgeValueError(f"expected per-wheel slips shaped (4, T) or (T, 4), got {slips.shape}")
    axis = 0 if slips.shape[0] == 4 else 1
    return np.max(np.abs(slips), axis=axis)


def slip_hysteresis_labels(
    max_slip_mps: np.ndarray,
    threshold_mps: float,
    exit_multiplier: float,
    event: str = "EVENT",
    history: int = 5,
    prep: np.ndarray | None = None,
) -> np.ndarray:
    """Label one run's s_t sequence (T,) → string labels (T,)."""
    labeller = SlipHysteresisLabeller(threshold_mps, exit_multiplier, event, history)
    slips = np.asarray(max_slip_mps, dtype=float)
    prep_mask = np.zeros(slips.shape, dtype=bool) if prep is None else np.asarray(prep, dtype=bool)
    width = max(len(event), len(GRIP), len(PREP))
    out = np.empty(slips.shape, dtype=f"<U{width}")
    for k, (slip, is_prep) in enumerate(zip(slips, prep_mask, strict=True)):
        out[k] = labeller.update(slip, prep=bool(is_prep))
    return out
