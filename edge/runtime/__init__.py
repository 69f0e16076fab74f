"""Load a bundle (or a bare .onnx/.tflite) and run it: ``edge.runtime.load``.

:mod:`~edge.runtime.loader` picks the backend and artifact (its docstring says how ``backend`` and
``precision`` choose), :mod:`~edge.runtime.backends` wraps the inference libraries, and
:mod:`~edge.runtime.model` is the loaded :class:`Model` that takes and returns physical units.

Example::

    model = edge.runtime.load("models/roll_sideslip.edgebundle", backend="auto", num_threads=1)
    print(model.selection)
    y = model(x)
"""

from edge.runtime.backends import available_backends, import_tflite
from edge.runtime.loader import BACKEND_CHOICES, load, split_backend
from edge.runtime.model import Model, Selection

__all__ = ["load", "Model", "Selection", "available_backends", "import_tflite", "split_backend", "BACKEND_CHOICES"]
