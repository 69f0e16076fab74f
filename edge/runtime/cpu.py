"""Which family of integer kernels this CPU gets from onnxruntime (MLAS) and TFLite, by instruction set.

An INT8 answer is only as portable as the kernel that computed it: onnxruntime's x86-64 kernels run
uint8 x int8 products through VPMADDUBSW on AVX2 and AVX-512 hosts without VNNI, whose int16 pair sums
can saturate, while VNNI hosts and ARM cores accumulate in int32 directly. The export records the
kernel class its parity was measured on (``parity.measured_on`` in the manifest) and a failed probe
names this machine's, so a difference between two machines can be read off the two lines.

The class is read from ``/proc/cpuinfo`` (Linux); elsewhere it is the bare machine name.

Example::

    >>> kernel_class()          # doctest: +SKIP
    'x86-64 AVX2 (no VNNI)'
"""

from __future__ import annotations

import platform
from functools import lru_cache

# x86 flags in the order MLAS prefers them for its quantised GEMM (the first present wins).
_X86_CLASSES = (
    ("avx512_vnni", "x86-64 AVX-512-VNNI"),
    ("avx_vnni", "x86-64 AVX-VNNI"),
    ("avx512bw", "x86-64 AVX-512 (no VNNI)"),
    ("avx2", "x86-64 AVX2 (no VNNI)"),
    ("sse4_1", "x86-64 SSE4.1"),
)
# aarch64 features (``Features`` line): int8 matrix multiply, then the ARMv8.2 dot product.
_ARM_CLASSES = (
    ("i8mm", "aarch64 I8MM"),
    ("asimddp", "aarch64 dot product (ARMv8.2+)"),
)


def _cpu_flags(cpuinfo_text: str) -> set[str]:
    for line in cpuinfo_text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return set(value.split())
    return set()


def classify(machine: str, cpuinfo_text: str) -> str:
    """The kernel class for a machine name (``platform.machine()``) and the text of its /proc/cpuinfo."""
    flags = _cpu_flags(cpuinfo_text)
    if machine in ("x86_64", "AMD64", "amd64"):
        return next((name for flag, name in _X86_CLASSES if flag in flags), "x86-64 (no SSE4.1)")
    if machine in ("aarch64", "arm64"):
        return next((name for flag, name in _ARM_CLASSES if flag in flags), "aarch64 ARMv8.0 NEON (no dot product)")
    return machine or "unknown"


@lru_cache(maxsize=1)
def kernel_class() -> str:
    """This machine's kernel class (see the module docstring); read once."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError:
        text = ""
    return classify(platform.machine(), text)
