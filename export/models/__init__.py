"""Model definitions the project exports, one module per family.

- :mod:`export.models.mlp` — feature-vector MLPs (van roll + sideslip, EV brake pressure).
- :mod:`export.models.recurrent` — fixed-window GRU / LSTM models with an unrolled export form.
- :mod:`export.models.cnn` — MobileNetV2-style CNN for the camera leaning-angle estimator.

A model may define ``export_form()`` returning the module that is traced to ONNX instead of itself
(the recurrent models return their unrolled graph); the export pipeline proves its parity with the
trained module before anything else.
"""
