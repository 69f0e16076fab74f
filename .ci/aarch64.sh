#!/usr/bin/env bash
# The device code on the Raspberry Pi's instruction set, under QEMU user-mode emulation (issue 14).
#
# For each of cortex-a72 (Pi 4, ARMv8.0) and cortex-a76 (Pi 5, ARMv8.2 with the dot product):
#   1. `edge probe models/*.edgebundle`: every shipped bundle's every CPU artifact gives its export answers;
#   2. the device-side tests (runtime, control, drivers with virtual devices, HIL devices and apps in
#      lockstep), not the slow ones, in an arm64 Debian 12 userland with aarch64 wheels of the x86 venv's
#      exact versions. TensorFlow and torch are not installed there: the tests' TFLite files are built on
#      this host first (tests/model_factory.py reads them from $EDGE_TEST_TFLITE_CACHE), and a test that
#      needs the export toolchain skips.
# Run after the x86 suite (it uses .venv for versions and to build the test models). Any failure fails CI.
#
# What emulation shows and what it does not: the ARM kernels of onnxruntime and TFLite (NEON, and the
# dot-product path on cortex-a76) really run; the CPU is pinned with QEMU_CPU (`-cpu max` gives wrong
# INT8 TFLite answers). QEMU runs the guest on the host's memory ordering (x86 TSO), so the handoff's
# behaviour under ARM's weaker ordering is NOT exercised here; only its non-x86 code path is.
#
# Facts this script depends on (checked on Debian 12, QEMU 7.2, as root):
# - binfmt_misc is not mounted at first; child processes of the tests need it to run aarch64 binaries.
# - QEMU passes the host's /proc/cpuinfo through, on which onnxruntime segfaults at import: a Pi-like
#   cpuinfo at ROOTFS/proc/cpuinfo is what the guest reads (QEMU_LD_PREFIX looks there first).
# - An empty ROOTFS/dev/shm hides the host's /dev/shm from os.listdir while shm_open uses the host's.
# - A PYTHONPATH-only site dir is lost in child processes: a .pth file in the guest's dist-packages is not.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
HOST_PY=${HOST_PY:-$REPO/.venv/bin/python}
CACHE=${EDGE_AARCH64_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/edge-aarch64}
CPUS=${EDGE_AARCH64_CPUS:-"cortex-a72 cortex-a76"}
# The whole device-side set on the Pi 4's core (runtime, control, drivers with virtual devices, HIL devices
# and plants, the apps in lockstep HIL, hot reload): 697 passed here, about 15 min; on the Pi 5's core, whose
# INT8 kernels differ (the dot product), the runtime and control tests (277 passed, about 3 min).
# Wall-clock deadlines in tests (a hang bound, never a speed check) scale by EDGE_TEST_DEADLINE_SCALE.
TESTS_FULL="tests/runtime tests/control tests/drivers tests/hil tests/apps tests/deploy/test_reload.py"
TESTS_cortex_a72=${EDGE_AARCH64_TESTS:-$TESTS_FULL}
TESTS_cortex_a76=${EDGE_AARCH64_TESTS:-"tests/runtime tests/control"}
export EDGE_TEST_DEADLINE_SCALE=${EDGE_TEST_DEADLINE_SCALE:-5}
TESTS=$TESTS_FULL
ROOTFS=$CACHE/rootfs
mkdir -p "$CACHE"
say() { echo "[aarch64] $*"; }

# --- QEMU user mode and binfmt_misc -----------------------------------------------------------------
if ! command -v qemu-aarch64 >/dev/null || ! command -v mmdebstrap >/dev/null || ! command -v update-binfmts >/dev/null; then
    say "installing qemu-user, binfmt-support, mmdebstrap"
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q qemu-user binfmt-support mmdebstrap >/dev/null
fi
if ! grep -q binfmt_misc /proc/mounts; then
    mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
fi
update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
[ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || { say "binfmt_misc has no qemu-aarch64 entry"; exit 1; }

# --- an arm64 Debian 12 userland with Python 3.11 (extracted, no maintainer scripts: ~20 s) ---------
if [ ! -x "$ROOTFS/usr/bin/python3.11" ]; then
    say "building the arm64 rootfs in $ROOTFS"
    rm -rf "$ROOTFS"
    mmdebstrap --quiet --arch=arm64 --variant=extract \
        --include=python3,python3-venv,libpython3.11-stdlib,ca-certificates,libc6,libstdc++6,libgcc-s1,zlib1g \
        bookworm "$ROOTFS"
fi
rm -rf "$ROOTFS/dev/shm"
mkdir -p "$ROOTFS/proc"

# --- aarch64 wheels of the host venv's exact versions, keyed by them --------------------------------
FREEZE=$CACHE/host-freeze.txt
"$HOST_PY" -m pip freeze --exclude-editable 2>/dev/null \
    | grep -v -i -E '^(torch|tensorflow|tf[-_]|tf_keras|keras|onnx2tf|onnxsim|onnx_graphsurgeon|sng4onnx|ruff|mutmut|ray)' \
    | grep -v ' @ ' > "$FREEZE"
# What the device side installs, at the host's versions (the constraints); the key covers the list too.
DEVICE_PACKAGES="numpy onnxruntime ai-edge-litert onnx cryptography smbus2 python-can cantools gpiozero pint mcap opendbc
    opencv-python-headless matplotlib pytest pytest-timeout hypothesis scipy simple-pid filterpy psutil packaging"
KEY=$( (cat "$FREEZE"; echo $DEVICE_PACKAGES) | sha256sum | cut -c1-16)
SITE=$CACHE/site-$KEY
if [ ! -d "$SITE" ]; then
    say "installing aarch64 wheels into $SITE"
    PLATFORMS=(--platform manylinux2014_aarch64 --platform linux_aarch64)
    for v in $(seq 17 36); do PLATFORMS+=(--platform "manylinux_2_${v}_aarch64"); done
    rm -rf "$SITE.tmp"
    "$HOST_PY" -m pip install -q --disable-pip-version-check --target "$SITE.tmp" "${PLATFORMS[@]}" --only-binary=:all: --python-version 3.11 \
        --implementation cp -c "$FREEZE" $DEVICE_PACKAGES \
        2> >(grep -v "^WARNING: Location" >&2)
    mv "$SITE.tmp" "$SITE"
fi
# The project's own metadata (the edge_sim python-can entry point); its code is the checkout, first on the path.
DIST=$CACHE/dist-$KEY
rm -rf "$DIST" && mkdir -p "$DIST"
"$HOST_PY" -m pip wheel -q --no-deps --no-build-isolation -w "$DIST/wheel" "$REPO" >/dev/null
"$HOST_PY" -m pip install -q --no-deps --target "$DIST/site" "$DIST"/wheel/*.whl >/dev/null
rm -rf "$DIST/site/edge" "$DIST/site/hil_sim" "$DIST/site/export" "$DIST/site/bin"
printf '%s\nimport site; site.addsitedir("%s"); site.addsitedir("%s")\n' "$REPO" "$DIST/site" "$SITE" \
    > "$ROOTFS/usr/lib/python3/dist-packages/zz-edge-ci.pth"

# --- the tests' TFLite models, built here where TensorFlow is --------------------------------------
# .ci/run points the x86 suite at this cache, so it is full by now; run alone, this fills it first.
export EDGE_TEST_TFLITE_CACHE=${EDGE_TEST_TFLITE_CACHE:-$CACHE/test-tflite}
if [ -z "$(ls -A "$EDGE_TEST_TFLITE_CACHE" 2>/dev/null)" ]; then
    say "building the tests' TFLite models on the host ($EDGE_TEST_TFLITE_CACHE)"
    # shellcheck disable=SC2086
    "$HOST_PY" -m pytest -q -m "not slow" -p no:cacheprovider $TESTS > "$CACHE/host-tests.log" 2>&1 \
        || say "some host tests failed (the x86 suite reports them; log: $CACHE/host-tests.log)"
fi
say "$(ls "$EDGE_TEST_TFLITE_CACHE" | wc -l) TFLite test models cached"

# --- per CPU: a Pi-like /proc/cpuinfo, the probes, the tests ---------------------------------------
cpuinfo() {  # $1: features, $2: CPU part, $3: model
    for n in 0 1 2 3; do
        printf 'processor\t: %s\nBogoMIPS\t: 108.00\nFeatures\t: %s\nCPU implementer\t: 0x41\nCPU architecture: 8\n' "$n" "$1"
        printf 'CPU variant\t: 0x0\nCPU part\t: %s\nCPU revision\t: 1\n\n' "$2"
    done
    printf 'Model\t\t: %s\n' "$3"
}
status=0
for cpu in $CPUS; do
    case $cpu in
        cortex-a72) cpuinfo "fp asimd evtstrm crc32 cpuid" 0xd08 "Raspberry Pi 4 Model B" > "$ROOTFS/proc/cpuinfo" ;;
        cortex-a76) cpuinfo "fp asimd evtstrm crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp" 0xd0b \
                        "Raspberry Pi 5 Model B" > "$ROOTFS/proc/cpuinfo" ;;
        *) say "unknown CPU $cpu (cortex-a72 or cortex-a76)"; exit 2 ;;
    esac
    export QEMU_LD_PREFIX=$ROOTFS QEMU_CPU=$cpu
    GUEST_PY="$ROOTFS/usr/bin/python3.11"
    say "$cpu: $("$GUEST_PY" -c 'import platform; from edge.runtime.cpu import kernel_class; print(platform.machine(), "-", kernel_class())')"
    say "$cpu: edge probe models/*.edgebundle"
    "$GUEST_PY" -m edge probe models/*.edgebundle 2>/dev/null || status=1
    tests_var="TESTS_${cpu//-/_}"
    say "$cpu: pytest ${!tests_var} (not slow)"
    # shellcheck disable=SC2086
    "$GUEST_PY" -m pytest -q -m "not slow" -p no:cacheprovider ${!tests_var} || status=1
    unset QEMU_LD_PREFIX QEMU_CPU
done
exit $status
