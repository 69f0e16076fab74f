"""``edge info BUNDLE``: the manifest as a readable table, or ``--json``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from edge.bundle import Manifest, TensorSpec, read_bundle
from edge.runtime.parity_table import parity_lines


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", help="an .edgebundle file")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.add_argument("--trusted-key", action="append", default=None, metavar="KEY",
                   help="require a signature from this Ed25519 public key (64 hex digits, PEM or OpenSSH, "
                        "or a file holding one, e.g. the .pub of `edge keygen`); repeatable")


def _norm(spec: TensorSpec, i: int) -> str:
    n = spec.normalisation
    if n is None:
        return "-"
    off = n.offset[i] if len(n.offset) > 1 else n.offset[0]
    sc = n.scale[i] if len(n.scale) > 1 else n.scale[0]
    return f"mean {off:.4g} std {sc:.4g}" if n.kind == "standard" else f"min {off:.4g} max {off + sc:.4g}"


def _tensor_lines(kind: str, specs: tuple[TensorSpec, ...]) -> list[str]:
    lines = []
    for s in specs:
        layout = f" {s.layout}" if s.layout else ""
        lines.append(f"  {kind} {s.name}: {s.dtype}{list(s.shape)}{layout}" + (f"  ({s.description})" if s.description else ""))
        width = s.shape[-1]
        if s.feature_names:
            rows = [(s.feature_names[i], (s.units[i] if s.units and len(s.units) > 1 else (s.units[0] if s.units else "")),
                     _norm(s, i)) for i in range(width)]
            w0 = max(len(r[0]) for r in rows)
            w1 = max(len(r[1]) for r in rows)
            lines += [f"      {a.ljust(w0)}  {b.ljust(w1)}  {c}" for a, b, c in rows]
        elif s.normalisation is not None:
            lines.append(f"      normalisation: {s.normalisation.to_dict()}")
        if s.class_labels:
            lines.append(f"      classes: {', '.join(s.class_labels)}")
    return lines


def _flat(d: Any, prefix: str = "") -> list[tuple[str, str]]:
    if isinstance(d, dict):
        out = []
        for k, v in d.items():
            out += _flat(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(d, float):
        return [(prefix, f"{d:.6g}")]
    return [(prefix, json.dumps(d) if isinstance(d, list) else str(d))]


def _op_count(ops: Any) -> str:
    """The total of an artifact's ``ops`` (operator type -> count), "-" when absent, "?" when it is not
    counts: the field is informational and unvalidated, so the display must not trust it."""
    if not isinstance(ops, dict):
        return "-"
    counts = list(ops.values())
    if not all(isinstance(n, int) and not isinstance(n, bool) for n in counts):
        return "?"
    return str(sum(counts))


def _envelope_lines(m: Manifest) -> list[str]:
    """The input envelope (:mod:`edge.runtime.envelope`) per input, or that the bundle has none."""
    from edge.errors import BundleError
    from edge.runtime.envelope import envelope_from_entry

    entries = {e.get("name"): e for e in m.raw.get("inputs", []) if isinstance(e, dict)}
    lines = []
    for spec in m.inputs:
        try:
            env = envelope_from_entry(entries.get(spec.name, {}), spec, "manifest")
        except BundleError as exc:
            lines.append(f"  envelope {spec.name}: malformed ({exc})")
            continue
        lines.append(f"  envelope {env.summary()}" if env is not None else
                     f"  envelope {spec.name}: none recorded (exported before the envelope): no out-of-envelope check")
    return lines


def format_manifest(m: Manifest, signed_by: str | None = None) -> str:
    raw = m.raw
    lines = [f"{m.name} {m.version} ({m.task})" + (f" — {raw['model']['description']}" if raw["model"].get("description") else "")]
    lines.append(f"  rate: {m.rate_hz:g} Hz" if m.rate_hz else "  rate: -")
    lines.append(f"  signature: {'verified, key ' + signed_by if signed_by else 'not checked (pass --trusted-key)'}")
    lines += _tensor_lines("input", m.inputs)
    lines += _tensor_lines("output", m.outputs)
    lines += _envelope_lines(m)
    lines.append("  artifacts:")
    rows = [("file", "role", "format", "precision", "size", "sha256", "ops", "MACs")]
    for a in m.artifacts:
        n_ops = _op_count(a.raw.get("ops"))
        macs = a.raw.get("macs")
        rows.append((a.file, a.role, a.format, a.precision or "-", f"{a.size_bytes / 1024:.1f} KiB", a.sha256[:12],
                     n_ops, f"{macs:,}" if isinstance(macs, int) else "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines += ["    " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    if raw.get("parity"):
        lines += parity_lines(raw["parity"])
    for key in ("training", "provenance"):
        if raw.get(key):
            lines.append(f"  {key}:")
            lines += [f"    {k}: {v}" for k, v in _flat(raw[key])]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    bundle = read_bundle(args.bundle, trusted_keys=args.trusted_key)
    if args.json:
        print(json.dumps(bundle.manifest.to_dict(), indent=2))
    else:
        print(format_manifest(bundle.manifest, bundle.signed_by))
    return 0
