"""Target-ISA cost of every shipped bundle: guest aarch64 instructions per inference on emulated Pi CPUs.

For each bundle, artifact (model.onnx, model_int8.onnx, model_fp32.tflite, model_int8.tflite) and CPU
(cortex-a72 = Pi 4, ARMv8.0; cortex-a76 = Pi 5, ARMv8.2 + dot product) it counts, under qemu-aarch64 with
the plugin of ``benchmarks/qemu_insn_plugin.c`` (see ``edge.runtime.target_isa``), the instructions of
``--calls`` edge calls ``model(x)`` and of as many raw backend invokes on the same inputs, after warm-up,
one inference thread. Counts are deterministic: the same command gives the same numbers.

Prints a markdown table (per call: edge, raw invoke, the runtime's share) and the INT8/FP32 ratios
(TFLite INT8 vs TFLite FP32, ONNX INT8 vs ONNX FP32); ``--json`` writes every figure.

Usage::

    python benchmarks/target_isa.py [BUNDLE ...] [--cpus cortex-a72,cortex-a76] [--calls 20] [--json isa.json]
        [--rootfs /work/cache/arm64-rootfs] [--qemu qemu-aarch64] [--jobs 2]

``--breakdown`` (with one bundle, one CPU) instead counts per translation block in the guest, maps each
block to the loaded library and its nearest dynamic symbol, and prints where one artifact's instructions
go; ``--no-xnnpack`` runs TFLite with the builtin kernels only (XNNPACK off) for comparison.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.runtime.target_isa import (  # noqa: E402
    ARTIFACTS,
    CPUS,
    Guest,
    build_plugin,
    count_bundle,
    default_rootfs,
    format_count,
    int8_ratios,
)


def count_all(bundles: list[Path], cpus: list[str], artifacts: list[str], calls: int, warmup: int, guest: Guest,
              jobs: int) -> list[dict]:
    """One guest process per (bundle, CPU), ``jobs`` at a time; rows in bundle then CPU order."""
    tasks = [(b, cpu) for b in bundles for cpu in cpus]
    build_plugin(guest)  # once, before the workers need it

    def one(task):
        bundle, cpu = task
        print(f"  counting {bundle.name} on {cpu}", file=sys.stderr, flush=True)
        counts = count_bundle(bundle, cpu, artifacts, calls=calls, warmup=warmup, guest=guest)
        return {"bundle": bundle.name.removesuffix(".edgebundle"), "cpu": cpu, "artifacts": counts,
                "int8_over_fp32": int8_ratios(counts)}

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(one, tasks))


def _cell(artifacts: dict, name: str) -> str:
    return format_count(artifacts[name]["edge_insns_per_call"]) if name in artifacts else "-"


def markdown(rows: list[dict]) -> str:
    lines = ["| CPU | bundle | artifact | edge call | raw invoke | runtime share |", "|---|---|---|---:|---:|---:|"]
    for row in rows:
        for name, c in row["artifacts"].items():
            lines.append(f"| {row['cpu']} | {row['bundle']} | {name} | {format_count(c['edge_insns_per_call'])} | "
                         f"{format_count(c['raw_insns_per_call'])} | {100 * c['runtime_share']:.0f} % |")
    lines += ["", "| CPU | bundle | TFLite INT8 | TFLite FP32 | INT8/FP32 | ONNX INT8 | ONNX FP32 | INT8/FP32 |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        a, r = row["artifacts"], row["int8_over_fp32"]
        cell = partial(_cell, a)
        lines.append(f"| {row['cpu']} | {row['bundle']} | {cell('model_int8.tflite')} | {cell('model_fp32.tflite')} | "
                     f"{r.get('tflite', float('nan')):.2f} | {cell('model_int8.onnx')} | {cell('model.onnx')} | "
                     f"{r.get('onnx', float('nan')):.2f} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Where one artifact's instructions go: per translation block -> library -> symbol
# --------------------------------------------------------------------------------------------------


def guest_breakdown(argv: list[str]) -> int:
    """In the guest: count one artifact's edge calls (tbs on) and print the guest's memory map."""
    p = argparse.ArgumentParser()
    p.add_argument("bundle")
    p.add_argument("artifact")
    p.add_argument("--calls", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-xnnpack", action="store_true")
    p.add_argument("--latest-features", action="store_true")
    args = p.parse_args(argv)
    import edge.runtime as rt
    from edge.runtime.bench import bench_inputs
    from edge.runtime.target_isa import count_calls

    module = rt.import_tflite()
    if args.no_xnnpack:  # every TFLite interpreter edge makes gets the builtin kernels only
        module.Interpreter = partial(module.Interpreter, experimental_op_resolver_type=(
            module.OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES))
    if args.latest_features:  # XNNPACK with its newest operators and flags (TFLite's own switch)
        module.Interpreter = partial(module.Interpreter, experimental_default_delegate_latest_features=True)
    model = rt.load(args.bundle, artifact=args.artifact, num_threads=1)
    call = partial(model, *bench_inputs(model, count=1)[0])
    for _ in range(args.warmup):
        call()
    count_calls(call, args.calls)
    print(json.dumps({"selection": str(model.selection), "maps": Path("/proc/self/maps").read_text()}))
    return 0


def _mappings(maps_text: str) -> list[tuple[int, int, int, str]]:
    """(start, end, load base, path) of each executable file mapping in a /proc/self/maps text."""
    bases: dict[str, int] = {}
    rows = []
    for line in maps_text.splitlines():
        parts = line.split()
        if len(parts) < 6 or not parts[5].startswith("/"):
            continue
        start, end = (int(v, 16) for v in parts[0].split("-"))
        offset, path = int(parts[2], 16), parts[5]
        if offset == 0:
            bases.setdefault(path, start)
        if "x" in parts[1]:
            rows.append((start, end, path))
    return [(s, e, bases.get(path, s), path) for s, e, path in rows]


def _symbols(path: Path) -> tuple[list[int], list[str]]:
    """Sorted function addresses and names of an aarch64 ELF (full table, else dynamic), demangled."""
    import subprocess

    names: dict[int, str] = {}
    for extra in ([], ["-D"]):
        out = subprocess.run(["aarch64-linux-gnu-nm", "-C", "--defined-only", *extra, str(path)],
                             capture_output=True, text=True).stdout
        for line in out.splitlines():
            parts = line.split(" ", 2)
            if len(parts) == 3 and parts[1] in "tTwW" and parts[0].strip():
                names.setdefault(int(parts[0], 16), parts[2])
        if names:
            break
    addrs = sorted(names)
    return addrs, [names[a] for a in addrs]


def attribute(tbs: list[tuple[int, int, int]], maps_text: str, rootfs: Path) -> dict[tuple[str, str], int]:
    """Instructions per (library, symbol) for the plugin's (vaddr, n_insns, execs) triples."""
    import bisect

    mappings = sorted(_mappings(maps_text))
    starts = [m[0] for m in mappings]
    tables: dict[str, tuple[list[int], list[str]]] = {}
    totals: dict[tuple[str, str], int] = {}
    for vaddr, n, execs in tbs:
        i = bisect.bisect_right(starts, vaddr) - 1
        if i < 0 or vaddr >= mappings[i][1]:
            key = ("[anonymous: JIT or unmapped]", "")
        else:
            _, _, base, path = mappings[i]
            if path not in tables:
                host = rootfs / path.lstrip("/")
                tables[path] = _symbols(host if host.exists() else Path(path))
            addrs, names = tables[path]
            j = bisect.bisect_right(addrs, vaddr - base) - 1
            key = (Path(path).name, names[j] if j >= 0 else f"+{vaddr - base:#x}")
        totals[key] = totals.get(key, 0) + n * execs
    return totals


def kernel_family(library: str, symbol: str) -> str:
    """A coarse name for a symbol: XNNPACK micro-kernel family, TFLite kernel namespace, or the library."""
    if symbol.startswith("xnn_"):
        return "_".join(symbol.split("__")[0].split("_")[:3]) + " (XNNPACK)"
    for space in ("optimized_integer_ops", "reference_integer_ops", "optimized_ops", "reference_ops", "ruy",
                  "gemmlowp", "cpu_backend_gemm", "tensor_utils", "MlasGemm", "MlasConv", "Mlas"):
        if space in symbol:
            return f"{space} ({library})"
    if "python3" in library or library.startswith("lib") and "python" in library:
        return "python interpreter"
    return library


def breakdown(bundle: Path, cpu: str, artifact: str, guest: Guest, calls: int, warmup: int, xnnpack: bool,
              top: int, latest_features: bool = False) -> dict:
    """Count ``artifact``'s edge calls per translation block on ``cpu``; print and return the breakdown."""
    from edge.runtime.target_isa import run_guest

    argv = [str(Path(__file__).resolve()), "guest-breakdown", str(bundle.resolve()), artifact,
            "--calls", str(calls), "--warmup", str(warmup)] + ([] if xnnpack else ["--no-xnnpack"])
    argv += ["--latest-features"] if latest_features else []
    regions, stdout = run_guest(guest, cpu, argv, tbs=True)
    info = json.loads(stdout.strip().splitlines()[-1])
    totals = attribute(regions[0]["tbs"], info["maps"], Path(guest.rootfs))
    per_call = regions[0]["insns"] / calls
    families: dict[str, int] = {}
    for (lib, sym), n in totals.items():
        families[kernel_family(lib, sym)] = families.get(kernel_family(lib, sym), 0) + n
    print(f"{bundle.name} {artifact} on {cpu}, XNNPACK {'on' if xnnpack else 'off'}"
          + (" with its latest features" if latest_features else "") + ": "
          f"{format_count(per_call)} instructions per edge call ({info['selection']})")
    print("\n| kernel family | per call | share |\n|---|---:|---:|")
    for fam, n in sorted(families.items(), key=lambda kv: -kv[1])[:top]:
        print(f"| {fam} | {format_count(n / calls)} | {100 * n / regions[0]['insns']:.1f} % |")
    print("\n| library | symbol | per call | share |\n|---|---|---:|---:|")
    for (lib, sym), n in sorted(totals.items(), key=lambda kv: -kv[1])[:top]:
        print(f"| {lib} | {sym[:90]} | {format_count(n / calls)} | {100 * n / regions[0]['insns']:.1f} % |")
    return {"bundle": bundle.name, "cpu": cpu, "artifact": artifact, "xnnpack": xnnpack, "per_call": per_call,
            "families": {k: v / calls for k, v in families.items()},
            "symbols": [[lib, sym, n / calls] for (lib, sym), n in sorted(totals.items(), key=lambda kv: -kv[1])]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundles", nargs="*", type=Path, help="default: models/*.edgebundle")
    p.add_argument("--cpus", default=",".join(CPUS))
    p.add_argument("--artifacts", default=",".join(ARTIFACTS))
    p.add_argument("--calls", type=int, default=20, help="counted calls per artifact (default 20)")
    p.add_argument("--warmup", type=int, default=5, help="uncounted calls before (default 5)")
    p.add_argument("--rootfs", type=Path, default=default_rootfs(), help="arm64 userland with Python 3.11")
    p.add_argument("--qemu", default="qemu-aarch64", help="QEMU user mode with plugin support")
    p.add_argument("--jobs", type=int, default=2, help="guest processes at a time")
    p.add_argument("--json", type=Path, default=None, help="write every figure here")
    p.add_argument("--breakdown", default=None, metavar="ARTIFACT",
                   help="per library and symbol for this artifact (one bundle, the first CPU)")
    p.add_argument("--no-xnnpack", action="store_true", help="with --breakdown: TFLite builtin kernels only")
    p.add_argument("--latest-features", action="store_true",
                   help="with --breakdown: TFLite's experimental_default_delegate_latest_features=True")
    p.add_argument("--top", type=int, default=25, help="with --breakdown: symbols listed")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["guest-breakdown"]:
        return guest_breakdown(argv[1:])
    args = p.parse_args(argv)
    guest = Guest(rootfs=args.rootfs, qemu=args.qemu)
    if (why := guest.missing()) is not None:
        print(f"cannot run the guest: {why}", file=sys.stderr)
        return 2
    bundles = args.bundles or sorted((REPO / "models").glob("*.edgebundle"))
    cpus = args.cpus.split(",")
    if args.breakdown:
        result = breakdown(bundles[0], cpus[0], args.breakdown, guest, calls=args.calls, warmup=args.warmup,
                           xnnpack=not args.no_xnnpack, top=args.top, latest_features=args.latest_features)
        if args.json:
            args.json.write_text(json.dumps(result, indent=1))
        return 0
    rows = count_all(bundles, cpus, args.artifacts.split(","), args.calls, args.warmup, guest, args.jobs)
    print(markdown(rows))
    if args.json:
        args.json.write_text(json.dumps({"calls": args.calls, "warmup": args.warmup, "rows": rows}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
