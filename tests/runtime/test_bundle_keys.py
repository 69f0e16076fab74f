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


# ---- the signing module's details (each held against a mutation run: benchmarks/mutation_score.py) -----------

def _signed(tmp_path, key, name="s.edgebundle"):
    return write_bundle(tmp_path / name, small_manifest(), {"model.onnx": b"x"}, signing_key=key)


def test_a_key_pair_is_written_whole_before_it_is_synced(tmp_path, monkeypatch):
    """Each key file holds all its bytes when fsync runs (a power cut after keygen keeps a usable pair)."""
    from edge.bundle import generate_signing_key

    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.fstat(fd).st_size)
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    public_hex = generate_signing_key(tmp_path / "k.pem", tmp_path / "k.pub")
    assert synced == [(tmp_path / "k.pem").stat().st_size, 65]
    assert (tmp_path / "k.pub").read_text() == public_hex + "\n" and len(public_hex) == 64
    assert (tmp_path / "k.pub").stat().st_mode & 0o777 == 0o644 & ~_umask()
    assert load_signing_key(tmp_path / "k.pem") and (tmp_path / "k.pem").read_bytes().startswith(
        b"-----BEGIN PRIVATE KEY-----")


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def test_a_failed_public_key_write_leaves_no_private_key(tmp_path):
    from edge.bundle import generate_signing_key

    with pytest.raises(EdgeError):
        generate_signing_key(tmp_path / "k.pem", tmp_path / "missing-dir" / "k.pub")
    assert not (tmp_path / "k.pem").exists()
    generate_signing_key(tmp_path / "k.pem", tmp_path / "k.pub")  # the name is free for a second try


def test_a_signing_key_loads_from_pem_bytes_and_only_ed25519(tmp_path, signing_key):
    s = _serialization()
    pem = signing_key.private_bytes(s.Encoding.PEM, s.PrivateFormat.PKCS8, s.NoEncryption())
    assert public_key_hex(load_signing_key(pem)) == public_key_hex(signing_key)
    from cryptography.hazmat.primitives.asymmetric import ec

    other = ec.generate_private_key(ec.SECP256R1()).private_bytes(s.Encoding.PEM, s.PrivateFormat.PKCS8,
                                                                  s.NoEncryption())
    with pytest.raises(SignatureError, match="expected an Ed25519 private key"):
        load_signing_key(other)


def test_a_key_id_is_the_first_16_hex_digits_of_the_keys_sha256():
    import hashlib

    raw = bytes(range(32))
    assert key_id(raw) == hashlib.sha256(raw).hexdigest()[:16]


def test_trusted_keys_in_every_accepted_shape(tmp_path, signing_key):
    hex_key = public_key_hex(signing_key)
    raw = bytes.fromhex(hex_key)
    key_file = tmp_path / "k.pub"
    key_file.write_text("  " + hex_key.upper() + "\n")
    shapes = [raw, bytearray(raw), hex_key, hex_key.encode(), "\n" + hex_key + " ", key_file, str(key_file),
              os.fsencode(key_file), _pem(signing_key), _openssh(signing_key).decode()]
    assert load_trusted_keys(shapes) == [raw] * len(shapes)
    assert load_trusted_keys(hex_key) == [raw] and load_trusted_keys(raw) == [raw]  # one key given bare
    assert load_trusted_keys(key_file) == [raw] and load_trusted_keys(bytearray(raw)) == [raw]


@pytest.mark.parametrize("item", [b"x" * 31, b"x" * 33, 7, None, ["nested"]])
def test_a_trusted_key_of_no_accepted_shape_is_a_signature_error(tmp_path, item):
    with pytest.raises(SignatureError):
        load_trusted_keys([item])


def test_a_key_file_holding_something_else_is_refused_with_its_first_bytes(tmp_path):
    path = tmp_path / "notes.pub"
    path.write_bytes(b"my robot key, ask Sam\n")
    with pytest.raises(SignatureError) as info:
        load_trusted_keys([path])
    assert str(info.value).startswith(f"trusted key file {path} holds b'my robot key, ask Sam\\n'...")


def test_private_key_is_recognised_only_by_the_pem_header_line(tmp_path, signing_key):
    """A public PEM with "PRIVATE KEY-----" further down (a comment pasted below it) is still read as public."""
    text = _pem(signing_key) + b"\nnot a PRIVATE KEY-----\n"
    assert load_trusted_keys([text]) == [bytes.fromhex(public_key_hex(signing_key))]


def test_the_signature_member_is_the_documented_json(tmp_path, signing_key):
    import base64
    import json
    import tarfile

    from edge.bundle.signing import sign_manifest

    sig = json.loads(sign_manifest(b"{}", signing_key))
    assert sig["algorithm"] == "ed25519" and sig["key_id"] == key_id(bytes.fromhex(public_key_hex(signing_key)))
    signing_key.public_key().verify(base64.b64decode(sig["signature"]), b"{}")
    with tarfile.open(_signed(tmp_path, signing_key)) as tar:
        assert tar.extractfile("manifest.sig").read() == sign_manifest(
            tar.extractfile("manifest.json").read(), signing_key)


def _with_signature(tmp_path, signing_key, sig_bytes: bytes):
    import io
    import tarfile

    src = _signed(tmp_path, signing_key)
    dst = tmp_path / "edited.edgebundle"
    with tarfile.open(src) as tin, tarfile.open(dst, "w") as tout:
        for member in tin:
            data = tin.extractfile(member).read()
            if member.name == "manifest.sig":
                data = sig_bytes
                member.size = len(data)
            tout.addfile(member, io.BytesIO(data))
    return dst


def _good_signature(signing_key) -> dict:
    import json

    from edge.bundle.signing import sign_manifest

    return json.loads(sign_manifest(b"", signing_key))


@pytest.mark.parametrize("edit, words", [
    (lambda sig: {**sig, "algorithm": "rsa"}, "expected an ed25519 signature, got 'rsa'"),
    (lambda sig: {**sig, "signature": sig["signature"][:-4] + "!!!="}, "is malformed"),
    (lambda sig: {k: v for k, v in sig.items() if k != "algorithm"}, "is malformed"),
    (lambda sig: [sig], "is malformed"),
    (lambda sig: {"a": {"b": {"c": {}}}, **sig}, "does not verify"),  # 4 levels deep: read, then checked
    (lambda sig: {"a": {"b": {"c": {"d": {}}}}, **sig}, "nested too deeply"),
])
def test_a_damaged_signature_member_is_refused_saying_how(tmp_path, signing_key, edit, words):
    import json

    path = _with_signature(tmp_path, signing_key, json.dumps(edit(_good_signature(signing_key))).encode())
    with pytest.raises(SignatureError) as info:
        read_bundle(path, trusted_keys=[public_key_hex(signing_key)])
    assert words in str(info.value)


def test_the_signer_is_found_among_several_trusted_keys(tmp_path, signing_key):
    from cryptography.hazmat.primitives.asymmetric import ed25519

    others = [public_key_hex(ed25519.Ed25519PrivateKey.generate()) for _ in range(2)]
    mine = public_key_hex(signing_key)
    bundle = read_bundle(_signed(tmp_path, signing_key), trusted_keys=[others[0], mine, others[1]])
    assert bundle.signed_by == key_id(bytes.fromhex(mine))
    with pytest.raises(SignatureError) as info:
        read_bundle(_signed(tmp_path, signing_key, "again.edgebundle"), trusted_keys=others)
    assert "does not verify against any trusted key" in str(info.value)
    assert all(key_id(bytes.fromhex(k)) in str(info.value) for k in others)
