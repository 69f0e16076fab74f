"""Ed25519 keys and the manifest's signature: make and load keys, sign a manifest, verify a signature.

A bundle's ``manifest.sig`` signs the exact bytes of ``manifest.json``; since the manifest records every
file's size and sha256, that signs the whole bundle. The ``cryptography`` package (the ``signing`` extra)
is imported only when a key or a signature is handled.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Iterable

from edge.bundle.manifest import SIGNATURE_NAME
from edge.errors import SignatureError, missing_extra


def _ed25519():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric import ed25519
        from cryptography.hazmat.primitives import serialization
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise missing_extra("Bundle signing (the cryptography package)", "signing", exc) from exc
    return ed25519, serialization, InvalidSignature


def generate_signing_key(private_path: str | os.PathLike, public_path: str | os.PathLike) -> None:
    """Write a new Ed25519 key pair: PEM private key (mode 0600) and raw-hex public key."""
    ed25519, serialization, _ = _ed25519()
    key = ed25519.Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(os.fspath(private_path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    Path(public_path).write_text(public_key_hex(key) + "\n")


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


def load_trusted_keys(items: Iterable[str | bytes | os.PathLike]) -> list[bytes]:
    """Normalise trusted public keys given as raw 32 bytes, 64-char hex strings, or files holding hex."""
    keys = []
    for item in items:
        if isinstance(item, bytes) and len(item) == 32:
            keys.append(item)
            continue
        text = item.decode() if isinstance(item, bytes) else os.fspath(item)
        if not re.fullmatch(r"[0-9a-fA-F]{64}", text.strip()):
            text = Path(text).read_text()
        text = text.strip()
        if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
            raise SignatureError(
                f"trusted key: expected 64 hex digits (an Ed25519 public key), got {text[:20]!r}...")
        keys.append(bytes.fromhex(text))
    return keys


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
    try:
        sig = json.loads(sig_bytes)
        signature = base64.b64decode(sig["signature"], validate=True)
        algorithm = sig["algorithm"]
    except (ValueError, KeyError, TypeError) as exc:
        raise SignatureError(f"{source}: {SIGNATURE_NAME} is malformed ({exc})") from exc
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
