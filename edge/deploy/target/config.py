"""``edge-target.json``: what a target demands of a bundle (signatures by trusted keys) and how much
history it keeps (``keep_versions``).
"""

from __future__ import annotations

import re

from .base import CONFIG_NAME, DEFAULT_KEEP_VERSIONS, EdgeValueError


class TargetConfig:
    """What a target demands of a bundle and how much history it keeps.

    ``require_signature``: only bundles signed by one of ``trusted_keys`` (Ed25519 public keys, 64 hex
    digits) are installed and loaded. ``keep_versions``: the current version plus its predecessors kept
    for rollback (>= 1).
    """

    def __init__(self, require_signature: bool = False, trusted_keys=(), keep_versions: int = DEFAULT_KEEP_VERSIONS):
        self.require_signature = bool(require_signature)
        self.trusted_keys = tuple(str(k).strip().lower() for k in trusted_keys)
        self.keep_versions = int(keep_versions)

    @classmethod
    def from_dict(cls, data, source: str = CONFIG_NAME) -> "TargetConfig":
        if not isinstance(data, dict):
            raise EdgeValueError("%s: expected a JSON object, got %s" % (source, type(data).__name__))
        problems = []
        unknown = sorted(set(data) - {"require_signature", "trusted_keys", "keep_versions", "comment"})
        if unknown:
            problems.append("unknown keys %s (expected require_signature, trusted_keys, keep_versions)" % unknown)
        req = data.get("require_signature", False)
        if not isinstance(req, bool):
            problems.append("require_signature: expected true or false, got %r" % (req,))
        keys = data.get("trusted_keys", [])
        if not isinstance(keys, list) or not all(isinstance(k, str) and re.fullmatch(r"[0-9a-fA-F]{64}", k.strip())
                                                 for k in keys):
            problems.append("trusted_keys: expected a list of Ed25519 public keys as 64 hex digits, got %r" % (keys,))
        keep = data.get("keep_versions", DEFAULT_KEEP_VERSIONS)
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            problems.append("keep_versions: expected an integer >= 1, got %r" % (keep,))
        if req is True and isinstance(keys, list) and not keys:
            problems.append("require_signature is true but trusted_keys is empty: nothing could ever be installed")
        if problems:
            raise EdgeValueError("%s: %s. Fix the file or rewrite it with `edge flash --init`."
                                 % (source, "; ".join(problems)))
        return cls(req, keys, keep)

    def to_dict(self) -> dict:
        return {"require_signature": self.require_signature, "trusted_keys": list(self.trusted_keys),
                "keep_versions": self.keep_versions}

    def __eq__(self, other) -> bool:
        return isinstance(other, TargetConfig) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return "TargetConfig(%r)" % (self.to_dict(),)
