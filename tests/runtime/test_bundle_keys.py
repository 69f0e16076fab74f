"""Trusted keys in the standard forms (PEM SubjectPublicKeyInfo, OpenSSH) besides 64 hex digits, and
``edge keygen`` (issue 13, item 16)."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from edge.bundle import key_id, load_signing_key, load_trusted_keys, public_key_hex, read_bundle, write_bundle
from edge.cli import main
from edge.errors import EdgeError, SignatureError
from tests.runtime.test_bundle import small_manifest


def _serialization():
    from cryptography.hazmat.primitives import serialization

    return serialization


def _pem(key) -> bytes:
    s = _serialization()
    return key.public_key().public_bytes(s.Encoding.PEM, s.PublicFormat.SubjectPublicKeyInfo)


def _openssh(key) -> bytes:
    s = _serialization()
    return key.public_key().public_bytes(s.Encoding.OpenSSH, s.PublicFormat.OpenSSH) + b" pi@robot\n"


@pytest.mark.parametrize("form", ["hex", "PEM", "OpenSSH"])
def test_a_public_key_in_each_form_verifies_a_signature(tmp_path, signing_key, form):
    text = {"hex": public_key_hex(signing_key).encode() + b"\n", "PEM": _pem(signing_key),
            "OpenSSH": _openssh(signing_key)}[form]
    key_file = tmp_path / "lab.pub"
    key_file.write_bytes(text)
    raw = bytes.fromhex(public_key_hex(signing_key))
    assert load_trusted_keys([key_file]) == [raw]
    assert load_trusted_keys([text.decode()]) == [raw]  # the key itself, as a string
    assert load_trusted_keys([text]) == [raw]  # or as bytes
    path = write_bundle(tmp_path / "s.edgebundle", small_manifest(), {"model.onnx": b"x"}, signing_key=signing_key)
    assert read_bundle(path, trusted_keys=[key_file]).signed_by == key_id(raw)


@pytest.mark.skipif(shutil.which("openssl") is None or shutil.which("ssh-keygen") is None,
                    reason="needs the openssl and ssh-keygen commands")
def test_keys_made_by_openssl_and_ssh_keygen_are_accepted(tmp_path):
    """The forms as the standard tools write them, not as cryptography does."""
    private = tmp_path / "k.pem"
    subprocess.run(["openssl", "genpkey", "-algorithm", "ed25519", "-out", str(private)], check=True)
    pem = subprocess.run(["openssl", "pkey", "-in", str(private), "-pubout"], check=True, capture_output=True).stdout
    key = load_signing_key(private)
    raw = bytes.fromhex(public_key_hex(key))
    assert load_trusted_keys([pem]) == [raw]
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", "lab", "-f", str(tmp_path / "id")],
                   check=True)
    ssh_line = (tmp_path / "id.pub").read_text()
    assert ssh_line.startswith("ssh-ed25519 AAAA")
    assert len(load_trusted_keys([tmp_path / "id.pub"])[0]) == 32


def test_a_key_of_another_algorithm_is_refused_by_name(tmp_path):
    from cryptography.hazmat.primitives.asymmetric import ec

    other = ec.generate_private_key(ec.SECP256R1())
    with pytest.raises(SignatureError, match="not an Ed25519 key"):
        load_trusted_keys([_pem(other)])


def test_a_private_key_given_as_trusted_key_is_refused_with_the_fix(tmp_path, signing_key):
    s = _serialization()
    pem = signing_key.private_bytes(s.Encoding.PEM, s.PrivateFormat.PKCS8, s.NoEncryption())
    with pytest.raises(SignatureError, match="is a private key"):
        load_trusted_keys([pem])


def test_a_damaged_pem_is_refused(tmp_path, signing_key):
    pem = _pem(signing_key).replace(b"MC", b"MD", 1)
    with pytest.raises(SignatureError, match="not a readable public key"):
        load_trusted_keys([pem])


def test_edge_keygen_writes_a_key_pair_that_signs_and_verifies(tmp_path, capsys):
    out = tmp_path / "keys" / "lab"
    old_umask = os.umask(0)  # the private key is 0600 whatever the umask
    try:
        assert main(["keygen", str(out)]) == 0
    finally:
        os.umask(old_umask)
    printed = capsys.readouterr().out
    public = tmp_path / "keys" / "lab.pub"
    assert out.stat().st_mode & 0o777 == 0o600
    assert out.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")  # PEM, PKCS8, unencrypted
    key = load_signing_key(out)
    hex_key = public_key_hex(key)
    assert public.read_text().strip() == hex_key
    assert hex_key in printed and key_id(bytes.fromhex(hex_key)) in printed
    path = write_bundle(tmp_path / "s.edgebundle", small_manifest(), {"model.onnx": b"x"}, signing_key=key)
    assert read_bundle(path, trusted_keys=[public]).signed_by


@pytest.mark.parametrize("existing", ["private", "public"])
def test_edge_keygen_never_overwrites_a_key(tmp_path, capsys, existing):
    out = tmp_path / "lab"
    target = out if existing == "private" else tmp_path / "lab.pub"
    target.write_bytes(b"precious")
    assert main(["keygen", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert target.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_generate_signing_key_refuses_to_overwrite(tmp_path):
    from edge.bundle import generate_signing_key

    generate_signing_key(tmp_path / "k.pem", tmp_path / "k.pub")
    with pytest.raises(EdgeError, match="already exists"):
        generate_signing_key(tmp_path / "k.pem", tmp_path / "other.pub")
