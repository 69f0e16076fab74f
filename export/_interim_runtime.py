"""Interim: user-facing evaluation of a written bundle until edge.runtime.load lands on main."""

from __future__ import annotations

import numpy as np

from edge.bundle import read_bundle

from export.evaluators import OnnxRaw, TfliteRaw
from export.spec import denormalise, normalise


def load(path, backend="auto", precision=None, num_threads=None):
    bundle = read_bundle(path)
    m = bundle.manifest
    fmt = {"onnx": "onnx", "tflite": "tflite"}[backend]
    art = next(a for a in m.models if a.format == fmt and (precision is None or a.precision == precision)
               and not a.raw.get("delegate"))
    raw = OnnxRaw(bundle.file(art.file)) if fmt == "onnx" else TfliteRaw(bundle.file(art.file))
    ins = {b.name: b for b in art.input_bindings}
    outs = {b.name: b for b in art.output_bindings}

    def call(*arrays):
        feeds = {}
        for spec, x in zip(m.inputs, arrays):
            b = ins[spec.name]
            xn = normalise(np.asarray(x, np.float32), spec.normalisation)
            feeds[b.tensor] = xn if b.perm is None else np.transpose(xn, b.perm)
        res = raw(feeds)
        if isinstance(res, list):
            res = dict(zip(raw.output_names, res))
        out = tuple(denormalise(res[outs[s.name].tensor], s.normalisation) for s in m.outputs)
        return out[0] if len(out) == 1 else out

    return call
