"""Where a bundle came from: the manifest's ``provenance`` block (tool, time, git revision, module,
weights digest, data sources, options, tool versions) and the helpers it is made of.

The export pipeline (:mod:`export.pipeline`) writes :func:`export_provenance` into every manifest;
the recipes (:mod:`export.recipes`) read :func:`git_revision` before they write anything, so that
their own output does not make the work tree look dirty.

Example::

    prov = export_provenance("export.models.mlp:tiny_mlp", "w.safetensors", calib, evalset, options, None)
    print(prov["git_revision"], prov["versions"]["torch"])
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import os
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from export.data import SampleSet

if TYPE_CHECKING:  # the options live with the pipeline, which imports this module
    from export.pipeline import ExportOptions


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 hex digest of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_revision() -> str | None:
    """``HEAD`` of the checkout holding this package, ``-dirty`` when it has changes; None outside git."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=here)
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, timeout=5, cwd=here)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def tool_versions() -> dict[str, str]:
    """Python's, numpy's and each installed converter's version."""
    out = {"python": sys.version.split()[0], "numpy": np.__version__}
    for name in ("torch", "onnx", "onnxruntime", "onnx2tf", "tensorflow"):
        mod = sys.modules.get(name)
        if mod is None:
            try:
                mod = importlib.import_module(name)
            except ImportError:
                continue
        out[name] = getattr(mod, "__version__", "?")
    return out


def export_provenance(model_ref: Any, weights: str | os.PathLike | None, calib: SampleSet, evalset: SampleSet,
                      options: ExportOptions, extra: Mapping[str, Any] | None) -> dict[str, Any]:
    """The manifest's ``provenance`` of one export; ``extra`` (e.g. a recipe's command and seeds) is
    merged over it."""
    module = model_ref if isinstance(model_ref, str) else f"{type(model_ref).__module__}.{type(model_ref).__qualname__}"
    prov: dict[str, Any] = {
        "tool": "edge export",
        "exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "git_revision": git_revision(),
        "module": module,
        "weights": None if weights is None else {"file": Path(weights).name, "sha256": file_sha256(weights)},
        "calibration": {"source": calib.source, "samples": len(calib)},
        "evaluation": {"source": evalset.source, "samples": len(evalset)},
        "options": {"opset": options.opset, "per_channel": options.per_channel, "activations": options.activations,
                    "eval_fraction": options.eval_fraction},
        "versions": tool_versions(),
    }
    if extra:
        prov.update(dict(extra))
    return prov
