"""Off-device: model definitions, training, torch -> ONNX -> INT8 ONNX / INT8 TFLite, parity, bundling.

Needs the ``export`` extra (torch, onnx, onnx2tf, TensorFlow). Never imported by the device core.

Example::

    from export import ExportSpec, ExportOptions, export_bundle
    export_bundle("export.models.mlp:roll_sideslip_mlp", ExportSpec.from_file("spec.json"),
                  calibration="calib.npz", out="models/roll_sideslip.edgebundle", weights="w.safetensors")
"""

from export.errors import CalibrationError, ParityGateError, SpecError, StageError, TraceError
from export.spec import ExportSpec, Gates

__all__ = [
    "CalibrationError", "ExportOptions", "ExportResult", "ExportSpec", "Gates", "ParityGateError", "SpecError",
    "StageError", "TraceError", "export_bundle", "load_module",
]


def __getattr__(name):  # the pipeline pulls in torch: import it only when used
    if name in ("export_bundle", "ExportOptions", "ExportResult", "load_module"):
        from export import pipeline

        return getattr(pipeline, name)
    raise AttributeError(name)
