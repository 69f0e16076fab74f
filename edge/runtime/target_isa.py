"""Target-ISA cost: guest instructions per inference on an emulated Raspberry Pi CPU, deterministic.

A wall clock under emulation says little about a Pi, but the number of aarch64 instructions a call
executes is the same on every run and follows the instruction set QEMU emulates (``cortex-a72``: Pi 4,
ARMv8.0; ``cortex-a76``: Pi 5, ARMv8.2 with the dot product): the kernels onnxruntime and TFLite pick
from the CPU's HWCAP bits really run. A QEMU TCG plugin (``benchmarks/qemu_insn_plugin.c``, compiled
here with gcc into a cache dir) counts the instructions between two marks the guest sets with a failing
``lseek(-1, MARK, 0)``.

Two halves, both in this module:

- the **host** side (:func:`count_bundle`) builds the plugin, runs this module in the guest under
  ``qemu-aarch64`` once per CPU and reads the counts back;
- the **guest** side (``python -m edge.runtime.target_isa guest ...``) loads each artifact with one
  thread (the plugin's counter is exact for one guest thread, and a thread pool's spinning is not the
  model's work), warms it up outside the marks, then counts ``calls`` edge calls ``model(x)`` and
  ``calls`` raw backend invokes on the same inputs (TFLite's ``interpreter.invoke()`` with the tensors
  already set, onnxruntime's ``run_with_iobinding``): the difference is the runtime's own share.

The counts include Python's loop around the call (``loop_insns_per_call``, a few hundred). They repeat
exactly from run to run because three sources of variation are removed: Python's hash seed is pinned
(``PYTHONHASHSEED=0``; with a random seed the same loop differs by ~3 %), address randomisation is off
(``setarch -R``: numpy and memcpy take alignment-dependent paths) and only the thread that set the start
mark is counted (a leftover thread's instructions otherwise land in a region now and then).

Example::

    counts = count_bundle("models/roll_sideslip.edgebundle", "cortex-a72", ["model_int8.tflite"])
    counts["model_int8.tflite"]["edge_insns_per_call"]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Sequence

MARK_START = 0x4544474500000001  # "EDGE" + 1; the plugin watches for these (keep in step with it)
MARK_STOP = 0x4544474500000002
CPUS = ("cortex-a72", "cortex-a76")
ARTIFACTS = ("model.onnx", "model_int8.onnx", "model_fp32.tflite", "model_int8.tflite")
REPO_ROOT = Path(__file__).resolve().parents[2]
PLUGIN_SOURCE = REPO_ROOT / "benchmarks" / "qemu_insn_plugin.c"
_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "edge-aarch64"


# What a Pi's /proc/cpuinfo says per emulated CPU (Features, CPU variant, CPU part, Model), as in .ci/aarch64.sh.
# QEMU passes the host's x86 file through, on which onnxruntime segfaults; XNNPACK and MLAS read the part
# number to choose among micro-kernels tuned per core, so each CPU gets its own.
PI_CPUINFO = {
    "cortex-a72": ("fp asimd evtstrm crc32 cpuid", "0x0", "0xd08", "Raspberry Pi 4 Model B"),
    "cortex-a76": ("fp asimd evtstrm crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp", "0x4", "0xd0b",
                   "Raspberry Pi 5 Model B"),
}


def pi_cpuinfo(cpu: str) -> str:
    features, variant, part, model = PI_CPUINFO[cpu]
    core = ("processor\t: {n}\nBogoMIPS\t: 108.00\nFeatures\t: {f}\nCPU implementer\t: 0x41\nCPU architecture: 8\n"
            "CPU variant\t: {v}\nCPU part\t: {p}\nCPU revision\t: 1\n\n")
    return "".join(core.format(n=n, f=features, v=variant, p=part) for n in range(4)) + f"Model\t\t: {model}\n"


def default_rootfs() -> Path:
    """``$EDGE_AARCH64_ROOTFS``, else the rootfs ``.ci/aarch64.sh`` builds, else /work/cache/arm64-rootfs."""
    if os.environ.get("EDGE_AARCH64_ROOTFS"):
        return Path(os.environ["EDGE_AARCH64_ROOTFS"])
    candidates = [_CACHE / "rootfs", Path("/work/cache/arm64-rootfs")]
    return next((p for p in candidates if (p / "usr/bin/python3.11").exists()), candidates[0])


@dataclass
class Guest:
    """Where the emulated Pi's pieces are: QEMU, an arm64 userland with Python and the wheels, gcc."""

    rootfs: Path = field(default_factory=default_rootfs)
    qemu: str = "qemu-aarch64"
    python: str = "usr/bin/python3.11"  # inside the rootfs
    gcc: str = "gcc"
    plugin_source: Path = PLUGIN_SOURCE
    cache_dir: Path = _CACHE / "plugin"
    pythonpath: Path = REPO_ROOT  # this checkout's edge comes first in the guest

    def prefix(self, cpu: str) -> Path:
        """QEMU_LD_PREFIX for ``cpu``: the rootfs seen through symlinks, with that Pi's own /proc/cpuinfo
        (the shared rootfs's file is left alone: other processes may be reading it); the rootfs itself
        for a CPU without a known cpuinfo."""
        if cpu not in PI_CPUINFO:
            return Path(self.rootfs)
        rootfs = Path(self.rootfs).resolve()
        prefix = Path(self.cache_dir) / f"prefix-{hashlib.sha256(str(rootfs).encode()).hexdigest()[:8]}-{cpu}"
        (prefix / "proc").mkdir(parents=True, exist_ok=True)
        for entry in rootfs.iterdir():
            link = prefix / entry.name
            if entry.name != "proc" and not link.is_symlink():
                try:
                    link.symlink_to(entry)
                except FileExistsError:  # another worker made it meanwhile
                    pass
        cpuinfo = prefix / "proc" / "cpuinfo"
        if not cpuinfo.exists() or cpuinfo.read_text() != pi_cpuinfo(cpu):
            tmp = cpuinfo.with_suffix(f".{os.getpid()}-{threading.get_ident()}")
            tmp.write_text(pi_cpuinfo(cpu))
            tmp.replace(cpuinfo)
        return prefix

    def missing(self) -> str | None:
        """Why the guest cannot run here (None when it can)."""
        if shutil.which(self.qemu) is None:
            return f"{self.qemu} is not installed (apt install qemu-user)"
        if shutil.which(self.gcc) is None:
            return f"{self.gcc} is not installed (it builds the QEMU plugin)"
        if not (Path(self.rootfs) / self.python).exists():
            return (f"no arm64 Python at {Path(self.rootfs) / self.python} "
                    "(.ci/aarch64.sh builds one; or set EDGE_AARCH64_ROOTFS)")
        if not Path(self.plugin_source).exists():
            return f"the plugin source {self.plugin_source} is missing (it is in the repository's benchmarks/)"
        return None


def build_plugin(guest: Guest) -> Path:
    """The compiled plugin, built once per source version into ``guest.cache_dir``."""
    source = Path(guest.plugin_source).read_bytes()
    target = Path(guest.cache_dir) / f"libinsn-{hashlib.sha256(source).hexdigest()[:16]}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_suffix(f".{os.getpid()}-{threading.get_ident()}.tmp")  # several builders may race
        subprocess.run([guest.gcc, "-shared", "-fPIC", "-O2", "-o", str(tmp), str(guest.plugin_source)],
                       check=True, capture_output=True, text=True)
        tmp.replace(target)
    return target


def parse_plugin_output(text: str) -> list[dict[str, Any]]:
    """The plugin's file: one dict per region, ``insns`` and (with tbs=1) ``tbs`` as (vaddr, n_insns, execs)."""
    regions: list[dict[str, Any]] = []
    for line in text.splitlines():
        kind, *values = line.split()
        if kind == "region":
            regions.append({"insns": int(values[0]), "tbs": []})
        elif kind == "tb":
            regions[-1]["tbs"].append((int(values[0], 16), int(values[1]), int(values[2])))
    return regions


def run_guest(guest: Guest, cpu: str, argv: Sequence[str], tbs: bool = False,
              timeout_s: float = 3600.0) -> tuple[list[dict[str, Any]], str]:
    """Run the guest's Python with ``argv`` on ``cpu`` under the plugin: (its regions, its stdout)."""
    plugin = build_plugin(guest)
    with tempfile.TemporaryDirectory(prefix="edge-isa-") as tmp:
        out = Path(tmp) / "regions.txt"
        plugin_arg = f"{plugin},out={out}" + (",tbs=1" if tbs else "")
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "QEMU_", "EDGE_NUM_THREADS"))}
        env.update(QEMU_LD_PREFIX=str(guest.prefix(cpu)), QEMU_CPU=cpu, PYTHONHASHSEED="0",
                   PYTHONPATH=str(guest.pythonpath), PYTHONDONTWRITEBYTECODE="1")
        cmd = [guest.qemu, "-plugin", plugin_arg, str(Path(guest.rootfs) / guest.python), *argv]
        if shutil.which("setarch"):  # no address randomisation: alignment-dependent paths then repeat exactly
            cmd = ["setarch", platform.machine(), "-R", *cmd]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
            raise RuntimeError(f"the guest on {cpu} failed (exit {proc.returncode}): {' '.join(argv)}\n{tail}")
        regions = parse_plugin_output(out.read_text()) if out.exists() else []
    return regions, proc.stdout


def count_bundle(bundle: str | os.PathLike, cpu: str, artifacts: Sequence[str] = ARTIFACTS, calls: int = 20,
                 warmup: int = 5, guest: Guest | None = None) -> dict[str, dict[str, Any]]:
    """Guest instructions per call of each artifact of ``bundle`` on ``cpu``: artifact ->
    ``edge_insns_per_call``, ``raw_insns_per_call``, ``runtime_share`` (1 - raw/edge), ``selection``."""
    guest = guest or Guest()
    argv = ["-m", "edge.runtime.target_isa", "guest", str(Path(bundle).resolve()), "--calls", str(calls),
            "--warmup", str(warmup), "--artifacts", ",".join(artifacts)]
    regions, stdout = run_guest(guest, cpu, argv)
    labels = json.loads(stdout.strip().splitlines()[-1])
    if len(labels["regions"]) != len(regions):
        raise RuntimeError(f"the guest marked {len(labels['regions'])} regions, the plugin counted {len(regions)}")
    per_call = {(r["artifact"], r["what"]): region["insns"] / calls
                for r, region in zip(labels["regions"], regions, strict=True)}
    loop = per_call.pop(("", "loop"))
    result = {}
    for name in artifacts:
        edge_n, raw_n = per_call[(name, "edge")], per_call[(name, "raw")]
        result[name] = {"cpu": cpu, "calls": calls, "edge_insns_per_call": edge_n, "raw_insns_per_call": raw_n,
                        "runtime_share": 1.0 - raw_n / edge_n, "loop_insns_per_call": loop,
                        "selection": labels["selections"][name], "kernel_class": labels["kernel_class"]}
    return result


def int8_ratios(counts: dict[str, dict[str, Any]]) -> dict[str, float]:
    """INT8 / FP32 edge-call instructions per format present in ``count_bundle``'s result."""
    pairs = {"tflite": ("model_int8.tflite", "model_fp32.tflite"), "onnx": ("model_int8.onnx", "model.onnx")}
    return {fmt: counts[i8]["edge_insns_per_call"] / counts[f32]["edge_insns_per_call"]
            for fmt, (i8, f32) in pairs.items() if i8 in counts and f32 in counts}


def format_count(n: float) -> str:
    """An instruction count the way the tables print it: 74.8 k, 2.91 M."""
    if n >= 1e6:
        return f"{n / 1e6:.2f} M"
    if n >= 1e3:
        return f"{n / 1e3:.1f} k"
    return f"{n:.0f}"


def bench_rows(bundle: str | os.PathLike, artifacts: Sequence[str], cpus: Sequence[str], calls: int = 20,
               guest: Guest | None = None) -> tuple[list[list[str]], dict[str, dict[str, Any]]]:
    """``edge bench --target-isa``: per CPU a row of guest instructions per edge call and one per raw
    invoke, a cell per entry of ``artifacts`` (an artifact file name, or "" for a bare model file);
    and the counts themselves, CPU -> artifact -> :func:`count_bundle`'s figures."""
    from edge.errors import UnavailableError

    guest = guest or Guest()
    why = guest.missing()
    if why is not None:
        raise UnavailableError(f"--target-isa: cannot run the emulated Pi: {why}")
    unique = list(dict.fromkeys(artifacts))
    counts = {cpu: count_bundle(bundle, cpu, unique, calls=calls, guest=guest) for cpu in cpus}
    rows = []
    for cpu in cpus:
        for label, key in ((f"guest insns/call {cpu}", "edge_insns_per_call"),
                           (f"  raw invoke {cpu}", "raw_insns_per_call")):
            rows.append([label, *(format_count(counts[cpu][a][key]) for a in artifacts)])
    return rows, counts


# --------------------------------------------------------------------------------------------------
# The guest side
# --------------------------------------------------------------------------------------------------


def mark(value: int) -> None:
    """One mark for the plugin: lseek on fd -1 fails with EBADF and changes nothing."""
    try:
        os.lseek(-1, value, 0)
    except OSError:
        pass


def count_calls(fn: Callable[[], Any], calls: int) -> None:
    """``calls`` calls of ``fn`` between a start and a stop mark."""
    mark(MARK_START)
    for _ in range(calls):
        fn()
    mark(MARK_STOP)


def raw_invoke(model) -> Callable[[], None]:
    """The backend library's own invoke on the inputs the model's last call left in place."""
    backend = model.backend
    interpreter = getattr(backend, "_interpreter", None)
    if interpreter is not None:  # TFLite: the tensors were set by the last call
        return interpreter.invoke
    return partial(backend._session.run_with_iobinding, backend._binding)  # onnxruntime, inputs bound once


def _guest_main(args: argparse.Namespace) -> int:
    import edge.runtime as rt
    from edge.runtime.bench import bench_inputs
    from edge.runtime.cpu import kernel_class

    regions = [{"artifact": "", "what": "loop"}]
    count_calls(lambda: None, args.calls)
    selections = {}
    for name in args.artifacts.split(","):
        model = rt.load(args.bundle, artifact=name or None, num_threads=1)
        selections[name] = str(model.selection)
        call = partial(model, *bench_inputs(model, count=1)[0])
        raw = raw_invoke(model)
        for fn, what in ((call, "edge"), (raw, "raw")):
            for _ in range(args.warmup):
                fn()
            count_calls(fn, args.calls)
            regions.append({"artifact": name, "what": what})
        model.close()
    print(json.dumps({"regions": regions, "selections": selections, "kernel_class": kernel_class()}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m edge.runtime.target_isa",
                                description="guest side of the target-ISA counts (under qemu-aarch64 with the plugin)")
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("guest", help="count each artifact's calls between marks")
    g.add_argument("bundle")
    g.add_argument("--artifacts", default=",".join(ARTIFACTS))
    g.add_argument("--calls", type=int, default=20)
    g.add_argument("--warmup", type=int, default=5)
    return _guest_main(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
