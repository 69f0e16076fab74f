"""The ``edge`` commands' shared option types: a backend name, a duration and a rate, checked by the
command line before anything runs (no model loaded, no rig built, no header printed).

Each is an ``argparse`` ``type=``: it returns the parsed value or raises
:class:`argparse.ArgumentTypeError`, whose message argparse prints after ``argument --NAME:``. The
backend's check is the runtime's own (:func:`edge.runtime.loader.split_backend`), so a command
accepts exactly what ``edge.runtime.load`` does.

Example::

    parser.add_argument("--backend", type=backend_name, default="auto", help=BACKEND_HELP)
    parser.add_argument("--duration", type=positive_seconds, default=None)
    parser.add_argument("--rate", type=positive_hz, default=None)
"""

from __future__ import annotations

import argparse
import math

from edge.runtime.loader import BACKEND_CHOICES, split_backend

__all__ = ["BACKEND_HELP", "backend_name", "positive_seconds", "positive_hz"]

#: The ``--backend`` help every command shows.
BACKEND_HELP = (f"{' | '.join(BACKEND_CHOICES)}, optionally with -fp32 or -int8 (e.g. tflite-fp32); "
                "default auto: the EdgeTPU or INT8 TFLite artifact when it loads, else ONNX")


def backend_name(text: str) -> str:
    """``text`` if ``edge.runtime.load`` takes it as a backend (``tflite``, ``onnx-int8``...)."""
    try:
        split_backend(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("backend: ")) from None   # argparse names the option
    return text


def _positive(text: str, unit: str) -> float:
    """``text`` as a float, refused unless finite and > 0 ("nan", "inf", "0", "-5", "soon" all are)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number of {unit} > 0, got {text!r} "
                                         "(leave the option out for its default)")
    return value


def positive_seconds(text: str) -> float:
    """A duration in seconds: finite and > 0 (leaving the option out is how a command runs until
    Ctrl-C or for its scenario's length)."""
    return _positive(text, "seconds")


def positive_hz(text: str) -> float:
    """A rate in Hz: finite and > 0 (a rate of 0 would be an infinite period, a negative one a
    negative budget)."""
    return _positive(text, "Hz")
