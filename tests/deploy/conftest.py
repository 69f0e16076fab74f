"""Bundles for the deploy tests: the known MLP of tests/model_factory.py as ONNX (fast, no TensorFlow),
with a probe whose expected outputs come from the MLP's own maths, so a test knows which version runs."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from tests.model_factory import Mlp, make_mlp, mlp_manifest, mlp_onnx


def make_bundle(path: Path, mlp: Mlp, version: str = "1.0.0", *, probe: str | None = "good", signing_key=None,
                n_in: int | None = None, probe_samples: int = 8, tolerance: float | None = None,
                name: str = "test_mlp") -> Path:
    """Write an ONNX bundle of ``mlp``. ``probe``: "good" (expected = the MLP's outputs), "wrong" (expected
    outputs of another MLP: the parity self-test must fail) or None (no probe)."""
    from edge.bundle import write_bundle

    files = {"model.onnx": mlp_onnx(mlp)}
    manifest = mlp_manifest(mlp, files)
    manifest["model"].update(name=name, version=version)
    if probe is not None:
        rng = np.random.default_rng(7)
        xs = mlp.sample_inputs(probe_samples, rng)
        source = mlp if probe == "good" else make_mlp(n_in=mlp.n_in, hidden=mlp.w1.shape[1], n_out=mlp.n_out, seed=999)
        expected = source.physical(xs.astype(np.float64)).astype(np.float32)
        buf = io.BytesIO()
        np.savez(buf, **{"inputs/features": xs, "outputs/model.onnx/state": expected})
        files["probe.npz"] = buf.getvalue()
        manifest["artifacts"].append({"file": "probe.npz", "role": "probe", "format": "npz"})
        manifest["probe"] = {"file": "probe.npz", "samples": probe_samples}
        if tolerance is not None:
            manifest["probe"]["tolerance"] = {"model.onnx": {"state": tolerance}}
    return write_bundle(path, manifest, files, signing_key=signing_key)


# The tests that run `edge flash` or the agent in a child process (about 2 s each) run after the in-process ones:
# under `pytest -x`, and in a mutation run (mutmut runs each mutant's tests with -x, in no set order), a broken
# install is then reported by a fast test first. A stable sort: everything else keeps its order.
CHILD_PROCESS_MODULES = ("test_flash_interrupted.py", "test_target_agent.py", "test_flash_remote.py")


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.path.name in CHILD_PROCESS_MODULES)


@pytest.fixture(scope="session")
def mlps() -> dict[str, Mlp]:
    """Three versions of one interface (6 -> 2), each with different weights, and one with 7 inputs."""
    return {"v1": make_mlp(seed=1), "v2": make_mlp(seed=2), "v3": make_mlp(seed=3), "wide": make_mlp(n_in=7, seed=4)}


@pytest.fixture(scope="session")
def bundles(tmp_path_factory, mlps) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("deploy-bundles")
    return {
        "v1": make_bundle(d / "v1.edgebundle", mlps["v1"], "1.0.0"),
        "v2": make_bundle(d / "v2.edgebundle", mlps["v2"], "2.0.0"),
        "v3": make_bundle(d / "v3.edgebundle", mlps["v3"], "3.0.0"),
        "wide": make_bundle(d / "wide.edgebundle", mlps["wide"], "9.0.0"),
        "bad_parity": make_bundle(d / "bad_parity.edgebundle", mlps["v2"], "2.1.0", probe="wrong"),
        "no_probe": make_bundle(d / "no_probe.edgebundle", mlps["v2"], "2.2.0", probe=None),
    }


@pytest.fixture(scope="session")
def keys():
    """Two Ed25519 key pairs: ``trusted`` (the target lists it) and ``stranger``."""
    from cryptography.hazmat.primitives.asymmetric import ed25519

    from edge.bundle import public_key_hex

    trusted, stranger = ed25519.Ed25519PrivateKey.generate(), ed25519.Ed25519PrivateKey.generate()
    return {"trusted": trusted, "stranger": stranger, "trusted_hex": public_key_hex(trusted),
            "stranger_hex": public_key_hex(stranger)}


@pytest.fixture(scope="session")
def signed_bundles(tmp_path_factory, mlps, keys) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("deploy-signed")
    return {
        "trusted": make_bundle(d / "trusted.edgebundle", mlps["v2"], "2.0.0", signing_key=keys["trusted"]),
        "stranger": make_bundle(d / "stranger.edgebundle", mlps["v2"], "2.0.0", signing_key=keys["stranger"]),
    }


def physical(mlp: Mlp, x: np.ndarray) -> np.ndarray:
    return mlp.physical(np.asarray(x, np.float64))


def which_version(model, mlps: dict[str, Mlp], x: np.ndarray | None = None) -> str:
    """Name of the MLP whose outputs the model reproduces (to 1e-4), or "?"."""
    if x is None:
        x = np.asarray(mlps["v1"].mean, np.float32)[None] + 0.5
    got = np.asarray(model(x), np.float64)
    for name, mlp in mlps.items():
        if mlp.n_in == x.shape[-1] and np.allclose(got, physical(mlp, x), atol=1e-4, rtol=1e-4):
            return name
    return "?"


def tree(directory: Path) -> list[str]:
    """Every path under ``directory`` (relative), links shown with their target, for before/after checks."""
    out = []
    for root, dirs, files in os.walk(directory):
        for n in sorted(dirs + files):
            p = Path(root) / n
            rel = str(p.relative_to(directory))
            out.append(f"{rel} -> {os.readlink(p)}" if p.is_symlink() else rel)
    return sorted(out)
