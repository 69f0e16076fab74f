"""Ed25519 keys and the manifest's signature: make and load keys, sign a manifest, verify a signature.

A bundle's ``manifest.sig`` signs the exact bytes of ``manifest.json``; since the manifest records every
file's size and sha256, that signs the whole bundle. The ``cryptography`` package (the ``signing`` extra)
is imported only when a key or a signature is handled.

Key files: the private key is PEM (PKCS8, unencrypted, mode 0600); :func:`generate_signing_key` writes the
public key as 64 hex digits, the form a target's ``edge-target.json`` stores and every edge version reads.
Trusted public keys are also accepted as PEM (``openssl pkey -pubout``) and OpenSSH (``ssh-ed25519 AAAA...``).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any, Iterable

from edge.bundle.files import read_regular
from edge.bundle.manifest import SIGNATURE_NAME, json_depth_exceeds
from edge.errors import EdgeValueError, OperationError, SignatureError, missing_extra

KEY_FILE_LIMIT_BYTES = 64 * 1024  # a public key file is under 1 KB in every accepted form
KEY_FORMS = ("64 hex digits, a PEM public key (`openssl pkey -pubout`) or an OpenSSH line (`ssh-ed25519 AAAA...`)"
             ", or a file holding one")
_HEX_KEY = re.compile(rb"[0-9a-fA-F]{64}")


def _ed25519():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise missing_extra("Bundle signing (the cryptography package)", "signing", exc) from exc
    return ed25519, serialization, InvalidSignature


def generate_signing_key(private_path: str | os.PathLike, public_path: str | os.PathLike) -> str:
    """Write a new Ed25519 key pair: the PEM (PKCS8) private key, mode 0600 (never more, whatever the
    umask), and the public key as 64 hex digits; returns the public key's hex. Refuses
    (:class:`EdgeValueError`) to overwrite either file: an overwritten private key cannot be recovered."""
    private_path, public_path = Path(private_path), Path(public_path)
    ed25519, serialization, _ = _ed25519()
    key = ed25519.Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    public_hex = public_key_hex(key)
    try:
        _write_new(private_path, pem, 0o600)
        try:
            _write_new(public_path, (public_hex + "\n").encode(), 0o644)
        except BaseException:
            private_path.unlink()  # half a pair is no use; leave the name free for a second try
            raise
    except FileExistsError as exc:
        raise EdgeValueError(f"{exc.filename} already exists; refusing to overwrite a key. Choose another name, "
                             "or move the old key away first if you really mean to replace it") from None
    except OSError as exc:
        raise OperationError(f"could not write the key pair ({exc}); check the directory and its permissions"
                             ) from exc
    return public_hex


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` (never an existing file: O_EXCL) with at most ``mode`` (less under a umask), fsynced."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), mode)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def load_signing_key(path_or_pem: str | os.PathLike | bytes):
    """Load an Ed25519 private key from a PEM file (or PEM bytes)."""
    ed25519, serialization, _ = _ed25519()
    pem = path_or_pem if isinstance(path_or_pem, bytes) else Path(path_or_pem).read_bytes()
    key = serialization.load_pem_private_key(pem, password=None)
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise SignatureError(f"signing key: expected an Ed25519 private key, got {type(key).__name__}")
    return key


def public_key_hex(private_key) -> str:
    _, serialization, _ = _ed25519()
    raw = private_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return raw.hex()


def key_id(public_raw: bytes) -> str:
    """Short identifier of a public key: the first 16 hex digits of its sha256."""
    return hashlib.sha256(public_raw).hexdigest()[:16]


def load_trusted_keys(items: Iterable[str | bytes | os.PathLike] | str | bytes | os.PathLike) -> list[bytes]:
    """The raw 32 bytes of each trusted Ed25519 public key. Each item is raw 32 bytes, or the key as text
    (str or bytes): 64 hex digits, PEM (``openssl pkey -pubout``) or OpenSSH (``ssh-ed25519 AAAA...``), or
    the path of a regular file holding one. A single item may be given bare. Raises :class:`SignatureError`
    saying which item is wrong and why."""
    if isinstance(items, (str, bytes, bytearray, os.PathLike)):
        items = [items]
    return [_load_trusted_key(item) for item in items]


def _load_trusted_key(item: Any) -> bytes:
    if isinstance(item, (bytes, bytearray)):
        if len(item) == 32:
            return bytes(item)
        raw = _parse_public_key(bytes(item), "given as bytes")
        if raw is not None:
            return raw
        item = os.fsdecode(bytes(item))  # a path given as bytes
    if isinstance(item, str):
        raw = _parse_public_key(item.encode("utf-8", "surrogateescape"), "given as text")
        if raw is not None:
            return raw
    if not isinstance(item, (str, os.PathLike)):
        raise SignatureError(f"trusted key: expected {KEY_FORMS}; got {type(item).__name__} {item!r:.40}")
    try:
        data = read_regular(item, "trusted key", KEY_FILE_LIMIT_BYTES, SignatureError)
    except SignatureError as exc:
        raise SignatureError(f"trusted key: {exc}. A trusted key is {KEY_FORMS}") from None
    shown = os.fsdecode(item)
    raw = _parse_public_key(data, f"in {shown}")
    if raw is None:
        raise SignatureError(f"trusted key file {shown} holds {data[:24]!r}...; expected {KEY_FORMS}")
    return raw


def _parse_public_key(data: bytes, where: str) -> bytes | None:
    """The raw key in ``data`` (hex, PEM or OpenSSH), None when ``data`` is none of these forms at all."""
    text = data.strip()
    if _HEX_KEY.fullmatch(text):
        return bytes.fromhex(text.decode())
    if text.startswith(b"-----BEGIN"):
        if b"PRIVATE KEY-----" in text.split(b"\n", 1)[0]:
            raise SignatureError(f"trusted key {where} is a private key; give its public half (the .pub file "
                                 "`edge keygen` wrote, or `openssl pkey -in KEY -pubout`), and keep the private "
                                 "key off the device")
        return _raw_public_key(text, where, "load_pem_public_key")
    if text.startswith(b"ssh-"):
        return _raw_public_key(text, where, "load_ssh_public_key")
    return None


def _raw_public_key(text: bytes, where: str, loader: str) -> bytes:
    ed25519, serialization, _ = _ed25519()
    from cryptography.exceptions import UnsupportedAlgorithm

    try:
        key = getattr(serialization, loader)(text)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
        raise SignatureError(f"trusted key {where} is not a readable public key ({exc}); expected {KEY_FORMS}"
                             ) from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise SignatureError(f"trusted key {where} is not an Ed25519 key ({type(key).__name__.lstrip('_')}); "
                             "bundles are signed with Ed25519: make a key pair with `edge keygen`")
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def sign_manifest(manifest_bytes: bytes, private_key) -> bytes:
    """The ``manifest.sig`` member: JSON {algorithm, key_id, signature (base64)} over ``manifest_bytes``."""
    _, serialization, _ = _ed25519()
    public_raw = private_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    sig = {
        "algorithm": "ed25519",
        "key_id": key_id(public_raw),
        "signature": base64.b64encode(private_key.sign(manifest_bytes)).decode(),
    }
    return json.dumps(sig, indent=1).encode()


def verify_signature(manifest_bytes: bytes, sig_bytes: bytes | None, trusted_keys: list[bytes], source: str) -> str:
    """The key id of the trusted key whose signature ``sig_bytes`` is; raises :class:`SignatureError`."""
    if sig_bytes is None:
        raise SignatureError(
            f"{source}: bundle is unsigned, but this device requires a signature from one of "
            f"{len(trusted_keys)} trusted key(s); sign it with `edge export --sign KEY` or remove the requirement"
        )
    if json_depth_exceeds(sig_bytes, 4):
        raise SignatureError(f"{source}: {SIGNATURE_NAME} is nested too deeply; expected the flat JSON object "
                             "`edge export --sign` writes; sign the bundle again")
    try:
        sig = json.loads(sig_bytes)
        signature = base64.b64decode(sig["signature"], validate=True)
        algorithm = sig["algorithm"]
    except (ValueError, KeyError, TypeError, RecursionError) as exc:
        raise SignatureError(f"{source}: {SIGNATURE_NAME} is malformed ({exc!r:.200}); expected the JSON "
                             "`edge export --sign` writes; sign the bundle again") from exc
    if algorithm != "ed25519":
        raise SignatureError(f"{source}: expected an ed25519 signature, got {algorithm!r}")
    ed25519, _, InvalidSignature = _ed25519()
    for raw in trusted_keys:
        try:
            ed25519.Ed25519PublicKey.from_public_bytes(raw).verify(signature, manifest_bytes)
            return key_id(raw)
        except InvalidSignature:
            continue
    raise SignatureError(
        f"{source}: signature (key id {sig.get('key_id')!r}) does not verify against any trusted key "
        f"{[key_id(k) for k in trusted_keys]}; the bundle was altered or signed with another key"
    )
