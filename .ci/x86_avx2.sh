#!/usr/bin/env bash
# INT8 answers on an x86 CPU with AVX2 but without AVX-512/VNNI (issue 14), whatever this host is.
#
# onnxruntime picks its integer kernels by CPUID: U8S8 goes through the saturating VPMADDUBSW on AVX2 and
# AVX-512 hosts without VNNI, so a parity figure measured on a VNNI host says nothing about an AVX2 one.
# QEMU 7.2's user mode emulates AVX2 but not AVX-512 (`-cpu Haswell`), and its CPUID is what onnxruntime
# sees, so the shipped bundles' probes run here on the AVX2 kernels even on a VNNI host. (QEMU passes the
# host's /proc/cpuinfo through, so edge.runtime.cpu.kernel_class() names the host's kind in the output.)
# On an AVX2-only host the x86 suite has already run on that kind; this repeats the probes under emulation.
set -euo pipefail
cd "$(dirname "$0")/.."
HOST_PY=${HOST_PY:-$PWD/.venv/bin/python}
if ! command -v qemu-x86_64 >/dev/null; then
    echo "[x86-avx2] installing qemu-user"
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q qemu-user >/dev/null
fi
if grep -q -w -E 'avx512_vnni|avx_vnni' /proc/cpuinfo; then
    echo "[x86-avx2] this host has VNNI: the probes below run on emulated AVX2 kernels (qemu-x86_64 -cpu Haswell)"
else
    echo "[x86-avx2] this host has no VNNI: the x86 suite already ran on AVX2 kernels; repeating the probes emulated"
fi
qemu-x86_64 -cpu Haswell "$HOST_PY" -m pytest -q -p no:cacheprovider tests/runtime/test_shipped_bundles.py
