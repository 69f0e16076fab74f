"""The integer-kernel class read off /proc/cpuinfo (edge.runtime.cpu), which the manifest's
``parity.measured_on`` and a failed probe report."""

from edge.runtime.cpu import classify, kernel_class

_X86 = "processor\t: 0\nflags\t\t: fpu sse sse2 ssse3 sse4_1 sse4_2 avx avx2 fma{extra}\nbogomips\t: 4000\n"
_ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm crc32 cpuid{extra}\nCPU part\t: 0xd08\n"


def test_x86_classes_follow_the_quantised_gemm_dispatch():
    assert classify("x86_64", _X86.format(extra="")) == "x86-64 AVX2 (no VNNI)"
    assert classify("x86_64", _X86.format(extra=" avx512f avx512bw")) == "x86-64 AVX-512 (no VNNI)"
    assert classify("x86_64", _X86.format(extra=" avx512f avx512bw avx512_vnni")) == "x86-64 AVX-512-VNNI"
    assert classify("x86_64", _X86.format(extra=" avx_vnni")) == "x86-64 AVX-VNNI"
    assert classify("x86_64", "flags\t: fpu sse sse2 ssse3 sse4_1\n") == "x86-64 SSE4.1"


def test_arm_classes_tell_the_pi4_from_the_pi5():
    # A Pi 4 (Cortex-A72, ARMv8.0) has no dot product; a Pi 5 (Cortex-A76, ARMv8.2) has asimddp.
    assert classify("aarch64", _ARM.format(extra="")) == "aarch64 ARMv8.0 NEON (no dot product)"
    assert classify("aarch64", _ARM.format(extra=" asimdhp asimddp")) == "aarch64 dot product (ARMv8.2+)"
    assert classify("aarch64", _ARM.format(extra=" asimddp i8mm")) == "aarch64 I8MM"


def test_an_unknown_machine_is_named_as_it_is():
    assert classify("riscv64", "") == "riscv64"
    assert isinstance(kernel_class(), str) and kernel_class()
