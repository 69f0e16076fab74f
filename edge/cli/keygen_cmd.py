"""``edge keygen OUT``: make an Ed25519 key pair for signing bundles.

``OUT`` gets the private key (PEM, PKCS8, unencrypted, mode 0600: keep it on the workstation that exports),
``OUT.pub`` the public key as 64 hex digits: the form a target's ``edge-target.json`` stores and every edge
version reads (``--trusted-key`` also takes PEM and OpenSSH public keys made by other tools). Neither file
is ever overwritten.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from edge.bundle import generate_signing_key, key_id


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="where to write the private key; the public key goes to OUT.pub")


def run(args: argparse.Namespace) -> int:
    private = Path(args.out)
    public = private.with_name(private.name + ".pub")
    if not private.parent.is_dir():
        os.makedirs(private.parent, mode=0o700, exist_ok=True)
    public_hex = generate_signing_key(private, public)
    print(f"private key: {private}  (mode 0600; keep it secret, off the robots)")
    print(f"public key:  {public}")
    print(f"fingerprint: {public_hex}  (key id {key_id(bytes.fromhex(public_hex))}, as `edge info` shows it)")
    print(f"sign:        edge export ... --sign {private}")
    print(f"trust:       edge flash --init --target TARGET --require-signature --trusted-key {public}")
    return 0
