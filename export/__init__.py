"""Off-device: model definitions, training, torch -> ONNX -> INT8 ONNX / INT8 TFLite, parity, bundling.

Needs the ``export`` extra (torch, onnx, onnx2tf, TensorFlow). Never imported by the device core."""
