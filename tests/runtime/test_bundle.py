"""Bundle round trip, tamper detection, signatures, unsafe archives, schema errors by field.

Errors are matched on the message's own words (phrases with spaces), never on a single word: pytest's tmp
dir names contain the test's name, and the messages contain the bundle's path."""

from __future__ import annotations

import io
import json
import tarfile

import pytest

from edge.bundle import (
    MANIFEST_LIMIT_BYTES,
    Manifest,
    generate_signing_key,
    load_signing_key,
    public_key_hex,
    read_bundle,
    write_bundle,
)
from edge.errors import BundleError, IntegrityError, SignatureError


def small_manifest(**overrides):
    m = {
        "model": {"name": "unit", "version": "1.2.3", "task": "regression"},
        "rate_hz": 100.0,
        "inputs": [{"name": "x", "shape": [1, 3], "feature_names": ["a", "b", "c"], "units": ["m", "m/s", "rad"],
                    "normalisation": {"kind": "minmax", "min": [0, 0, -1], "max": [1, 2, 1]}}],
        "outputs": [{"name": "y", "shape": [1, 1], "units": ["MPa"]}],
        "artifacts": [{"file": "model.onnx", "role": "model", "format": "onnx", "precision": "fp32",
                       "tensor_map": {"inputs": [{"name": "x", "tensor": "x"}], "outputs": [{"name": "y", "tensor": "y"}]}}],
        "training": {"rmse_mpa": 0.048},
        "provenance": {"command": "edge export ...", "git_revision": "abc123"},
    }
    m.update(overrides)
    return m


def test_round_trip_keeps_manifest_and_bytes(tmp_path):
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"\x08\x01payload"})
    bundle = read_bundle(path)
    assert bundle.file("model.onnx") == b"\x08\x01payload"
    m = bundle.manifest
    assert (m.name, m.version, m.rate_hz) == ("unit", "1.2.3", 100.0)
    assert m.inputs[0].feature_names == ("a", "b", "c")
    assert m.inputs[0].normalisation.kind == "minmax"
    assert m.inputs[0].normalisation.scale == (1.0, 2.0, 2.0)
    assert m.artifacts[0].size_bytes == 9
    assert m.raw["training"]["rmse_mpa"] == 0.048
    assert bundle.signed_by is None


def test_writer_is_reproducible(tmp_path):
    a = write_bundle(tmp_path / "a.edgebundle", small_manifest(), {"model.onnx": b"x"}).read_bytes()
    b = write_bundle(tmp_path / "b.edgebundle", small_manifest(), {"model.onnx": b"x"}).read_bytes()
    assert a == b


def _rewrite(path, mutate):
    """Rebuild the tar with mutate(name, bytes) -> bytes applied to each member."""
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for m, data in members:
            data = mutate(m.name, data)
            m.size = len(data)
            tar.addfile(m, io.BytesIO(data))
    path.write_bytes(buf.getvalue())


def test_flipped_artifact_byte_is_detected(tmp_path):
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"0123456789"})
    _rewrite(path, lambda n, d: (b"0123X56789" if n == "model.onnx" else d))
    with pytest.raises(IntegrityError, match="sha256"):
        read_bundle(path)


def test_raw_byte_flip_in_file_is_detected(tmp_path):
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"A" * 5000})
    raw = bytearray(path.read_bytes())
    pos = raw.index(b"A" * 100) + 50
    raw[pos] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(IntegrityError):
        read_bundle(path)


def test_truncated_bundle_is_reported(tmp_path):
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"A" * 5000})
    path.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(BundleError, match="archive is corrupt or truncated"):
        read_bundle(path)


def test_foreign_file_is_reported(tmp_path):
    path = tmp_path / "m.edgebundle"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    with pytest.raises(BundleError, match="not an edge bundle"):
        read_bundle(path)


def test_signed_bundle_verifies_and_tamper_or_wrong_key_fails(tmp_path, signing_key):
    from cryptography.hazmat.primitives.asymmetric import ed25519

    path = write_bundle(tmp_path / "s.edgebundle", small_manifest(), {"model.onnx": b"x"}, signing_key=signing_key)
    trusted = [public_key_hex(signing_key)]
    assert read_bundle(path, trusted_keys=trusted).signed_by is not None
    other = ed25519.Ed25519PrivateKey.generate()
    with pytest.raises(SignatureError, match="does not verify"):
        read_bundle(path, trusted_keys=[public_key_hex(other)])
    # Altering the manifest (e.g. pointing at a different hash) breaks the signature.
    def edit(name, data):
        if name != "manifest.json":
            return data
        m = json.loads(data)
        m["rate_hz"] = 1000.0
        return json.dumps(m).encode()
    _rewrite(path, edit)
    with pytest.raises(SignatureError):
        read_bundle(path, trusted_keys=trusted)


def test_unsigned_bundle_refused_when_keys_are_required(tmp_path, signing_key):
    path = write_bundle(tmp_path / "u.edgebundle", small_manifest(), {"model.onnx": b"x"})
    with pytest.raises(SignatureError, match="bundle is unsigned, but"):
        read_bundle(path, trusted_keys=[public_key_hex(signing_key)])
    with pytest.raises(SignatureError, match="no trusted keys"):
        read_bundle(path, trusted_keys=[])


def test_key_files_round_trip(tmp_path):
    generate_signing_key(tmp_path / "k.pem", tmp_path / "k.pub")
    key = load_signing_key(tmp_path / "k.pem")
    path = write_bundle(tmp_path / "s.edgebundle", small_manifest(), {"model.onnx": b"x"}, signing_key=key)
    assert read_bundle(path, trusted_keys=[tmp_path / "k.pub"]).signed_by
    assert (tmp_path / "k.pem").stat().st_mode & 0o777 == 0o600


def _evil_tar(path, members):
    with tarfile.open(path, "w") as tar:
        for info, data in members:
            if data is not None:
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
            else:
                tar.addfile(info)


@pytest.mark.parametrize("name", ["/etc/passwd", "../escape", "sub/model.onnx", "..", "a\\b"])
def test_unsafe_member_names_rejected(tmp_path, name):
    path = tmp_path / "evil.edgebundle"
    _evil_tar(path, [(tarfile.TarInfo(name), b"x")])
    with pytest.raises(BundleError, match=r"is unsafe \(absolute"):
        read_bundle(path)


def test_links_and_directories_rejected(tmp_path):
    link = tarfile.TarInfo("model.onnx")
    link.type = tarfile.SYMTYPE
    link.linkname = "/etc/passwd"
    path = tmp_path / "link.edgebundle"
    _evil_tar(path, [(link, None)])
    with pytest.raises(BundleError, match="is a link; bundles hold only"):
        read_bundle(path)
    d = tarfile.TarInfo("dir")
    d.type = tarfile.DIRTYPE
    _evil_tar(path, [(d, None)])
    with pytest.raises(BundleError, match="is a directory; bundles hold only"):
        read_bundle(path)


def test_hard_links_and_special_files_rejected_by_kind(tmp_path):
    path = tmp_path / "kinds.edgebundle"
    for kind, tar_type in (("link", tarfile.LNKTYPE), ("special file", tarfile.FIFOTYPE),
                           ("special file", tarfile.CHRTYPE)):
        info = tarfile.TarInfo("model.onnx")
        info.type = tar_type
        info.linkname = "manifest.json" if tar_type == tarfile.LNKTYPE else ""
        _evil_tar(path, [(info, None)])
        with pytest.raises(BundleError, match=f"is a {kind}; bundles hold only"):
            read_bundle(path)


def test_duplicate_and_oversized_members_rejected(tmp_path):
    path = tmp_path / "dup.edgebundle"
    _evil_tar(path, [(tarfile.TarInfo("model.onnx"), b"a"), (tarfile.TarInfo("model.onnx"), b"b")])
    with pytest.raises(BundleError, match="twice"):
        read_bundle(path)
    big = write_bundle(tmp_path / "big.edgebundle", small_manifest(), {"model.onnx": b"z" * 4096})
    with pytest.raises(BundleError, match="limit"):
        read_bundle(big, member_limit_bytes=1024)


def test_a_manifest_over_its_cap_is_refused_unread(tmp_path):
    """Valid JSON one byte over the cap (the real manifest padded with spaces): only the cap refuses it."""
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"x"})

    def pad(name, data, size):
        return data + b" " * (size - len(data)) if name == "manifest.json" else data

    _rewrite(path, lambda n, d: pad(n, d, MANIFEST_LIMIT_BYTES))
    assert read_bundle(path).manifest.name == "unit"  # at the cap: read
    _rewrite(path, lambda n, d: pad(n, d, MANIFEST_LIMIT_BYTES + 1))
    with pytest.raises(BundleError, match=f"'manifest.json' is {MANIFEST_LIMIT_BYTES + 1} bytes, over the "
                                          f"{MANIFEST_LIMIT_BYTES}-byte limit"):
        read_bundle(path)


def test_unlisted_member_rejected(tmp_path):
    path = write_bundle(tmp_path / "m.edgebundle", small_manifest(), {"model.onnx": b"x"})
    with tarfile.open(path, "a") as tar:
        info = tarfile.TarInfo("extra.bin")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"!"))
    with pytest.raises(BundleError, match="not listed"):
        read_bundle(path)


def test_schema_errors_name_every_field():
    bad = small_manifest(rate_hz=-5)
    bad["format"] = "edge-bundle"
    bad["schema_version"] = 1
    bad["inputs"][0]["shape"] = [1, -1]
    bad["outputs"][0]["dtype"] = "complex64"
    bad["artifacts"][0].update(size_bytes=1, sha256="nothex", precision="int4")
    with pytest.raises(BundleError) as info:
        Manifest.from_dict(bad)
    text = str(info.value)
    for field in ("manifest.rate_hz", "manifest.inputs[0].shape", "manifest.outputs[0].dtype",
                  "manifest.artifacts[0].sha256", "manifest.artifacts[0].precision"):
        assert field in text, field


def test_schema_rejects_newer_version_with_hint():
    m = small_manifest()
    m.update(format="edge-bundle", schema_version=99)
    m["artifacts"][0].update(size_bytes=1, sha256="0" * 64)
    with pytest.raises(BundleError, match="upgrade edge"):
        Manifest.from_dict(m)


def test_feature_names_must_match_width_and_std_positive():
    m = small_manifest()
    m.update(format="edge-bundle", schema_version=1)
    m["artifacts"][0].update(size_bytes=1, sha256="0" * 64)
    m["inputs"][0]["feature_names"] = ["a", "b"]
    m["outputs"][0]["normalisation"] = {"kind": "standard", "mean": [0.0], "std": [0.0]}
    with pytest.raises(BundleError) as info:
        Manifest.from_dict(m)
    assert "manifest.inputs[0].feature_names" in str(info.value)
    assert "manifest.outputs[0].normalisation.std" in str(info.value)


def test_writer_refuses_unlisted_or_missing_files(tmp_path):
    with pytest.raises(BundleError, match="not listed"):
        write_bundle(tmp_path / "a.edgebundle", small_manifest(), {"model.onnx": b"x", "other.onnx": b"y"})
    with pytest.raises(BundleError, match="no file was given"):
        write_bundle(tmp_path / "b.edgebundle", small_manifest(), {})
    assert not list(tmp_path.iterdir())


def test_classification_needs_class_labels():
    m = small_manifest()
    m.update(format="edge-bundle", schema_version=1)
    m["model"]["task"] = "classification"
    m["artifacts"][0].update(size_bytes=1, sha256="0" * 64)
    with pytest.raises(BundleError, match="class_labels"):
        Manifest.from_dict(m)


# Found by mutation testing: the manifest's accessors that only the exporter and the apps called.


def test_normalisation_to_dict_writes_back_what_the_schema_read():
    from tests.runtime.hostile import real_manifest

    m = real_manifest()
    width = len(m["inputs"][0]["normalisation"]["min"])
    minmax = {"kind": "minmax", "min": [-1.0, 0.5] * (width // 2), "max": [1.0, 2.5] * (width // 2)}
    m["inputs"][0]["normalisation"] = minmax
    m["outputs"][0]["normalisation"] = {"kind": "standard", "mean": [0.5], "std": [0.25]}
    manifest = Manifest.from_dict(m)
    assert manifest.inputs[0].normalisation.to_dict() == minmax
    assert manifest.outputs[0].normalisation.to_dict() == {"kind": "standard", "mean": [0.5], "std": [0.25]}


def test_manifest_artifact_finds_each_file_and_refuses_an_unknown_one():
    from tests.runtime.hostile import REAL_BUNDLE

    manifest = read_bundle(REAL_BUNDLE).manifest
    assert [manifest.artifact(a.file).file for a in manifest.artifacts] == [a.file for a in manifest.artifacts]
    assert manifest.artifact("probe.npz").role == "probe" and len(manifest.artifacts) > 1
    with pytest.raises(BundleError, match="has no artifact"):
        manifest.artifact("absent.onnx")


def test_manifest_to_dict_is_a_deep_copy_of_what_was_read():
    from tests.runtime.hostile import real_manifest

    manifest = Manifest.from_dict(real_manifest())
    exported = manifest.to_dict()
    assert exported == real_manifest()
    exported["artifacts"][0]["file"] = "renamed.onnx"  # editing the copy (as export/requantize.py does) ...
    assert manifest.raw["artifacts"][0]["file"] == real_manifest()["artifacts"][0]["file"]  # ... not the read one
