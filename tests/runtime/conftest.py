from __future__ import annotations

import pytest

from tests.model_factory import build_mlp_bundle, make_mlp


@pytest.fixture(scope="session")
def mlp_bundle(tmp_path_factory):
    """A bundle with model.onnx, model_fp32.tflite and model_int8.tflite of one known MLP (built once)."""
    path, mlp = build_mlp_bundle(tmp_path_factory.mktemp("mlp"), make_mlp(n_in=6, hidden=32, n_out=2))
    return path, mlp


@pytest.fixture(scope="session")
def signing_key():
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519.Ed25519PrivateKey.generate()
