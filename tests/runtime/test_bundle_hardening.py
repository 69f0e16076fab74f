"""Hostile bundles, manifests and key inputs (issue 13, items 1 and 2): each is refused with the project's
error classes, from the tar headers and the manifest before any member's data is read; never a traceback,
never a hang. Messages are matched on their own words, never on text a tmp path could contain."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
import threading
from pathlib import Path

import pytest

from edge.bundle import Manifest, public_key_hex, read_bundle
from edge.cli import main
from edge.errors import BundleError, IntegrityError, SignatureError
from tests.runtime.hostile import (
    REAL_BUNDLE,
    real_manifest,
    real_members,
    rebuilt,
    regular_member,
    sparse_bomb,
    sparse_member,
    tar_bytes,
    with_manifest,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def extracted(monkeypatch) -> list[str]:
    """The names of the members whose data the bundle reader opened (every read of member data goes
    through ``TarFile.extractfile``; the tests' own calls, building bundles, are not counted)."""
    names: list[str] = []
    original = tarfile.TarFile.extractfile

    def spy(self, member):
        if sys._getframe(1).f_globals.get("__name__", "").startswith("edge."):
            names.append(member.name if isinstance(member, tarfile.TarInfo) else member)
        return original(self, member)

    monkeypatch.setattr(tarfile.TarFile, "extractfile", spy)
    return names


# --- item 1: the memory bomb --------------------------------------------------------------------------------


def test_sparse_members_are_refused_from_their_headers(tmp_path, signing_key, extracted):
    bomb = sparse_bomb(tmp_path / "bomb.edgebundle")
    assert bomb.stat().st_size < 200_000
    with pytest.raises(BundleError, match="is a sparse file") as info:
        read_bundle(bomb, trusted_keys=[public_key_hex(signing_key)])
    assert "part00.bin" in str(info.value)
    assert extracted == []  # not even the manifest: the headers alone condemn it


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads the peak RSS from /proc (Linux)")
def test_edge_info_on_the_sparse_bomb_refuses_it_in_bounded_memory(tmp_path, signing_key):
    """The adversarial review's figure: 3.4 GB peak RSS before refusing this bundle. Now it is refused from
    its headers; the subprocess's peak RSS (interpreter, edge, cryptography) stays far below one member."""
    bomb = sparse_bomb(tmp_path / "bomb.edgebundle")
    # VmHWM, this process's own peak: ru_maxrss would include the forking pytest process's RSS on Linux
    script = (
        "import json, re, sys\n"
        "from edge.cli import main\n"
        "rc = main(['info', '--trusted-key', sys.argv[1], sys.argv[2]])\n"
        "peak = int(re.search(r'VmHWM:\\s+(\\d+) kB', open('/proc/self/status').read()).group(1))\n"
        "print(json.dumps({'rc': rc, 'maxrss_kib': peak}))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", script, public_key_hex(signing_key), str(bomb)],
                          capture_output=True, text=True, env=env, timeout=120)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["rc"] == 1, done.stderr
    assert "is a sparse file" in done.stderr and "Traceback" not in done.stderr
    assert result["maxrss_kib"] < 200 * 1024, result  # one member alone would be 244 MiB


def test_unlisted_member_is_refused_before_its_data_is_read(tmp_path, extracted):
    members = real_members() + [("extra.bin", b"\x00" * 300_000)]
    path = rebuilt(tmp_path / "m.edgebundle", members)
    with pytest.raises(BundleError, match="not listed in the manifest"):
        read_bundle(path)
    assert "extra.bin" not in extracted
    assert extracted == ["manifest.json"]


def test_a_member_whose_header_size_differs_from_the_manifest_is_refused_before_reading(tmp_path, extracted):
    members = [(n, d + b"!" if n == "model.onnx" else d) for n, d in real_members()]
    path = rebuilt(tmp_path / "m.edgebundle", members)
    with pytest.raises(IntegrityError, match="the manifest records"):
        read_bundle(path)
    assert extracted == ["manifest.json"]


def test_the_whole_bundle_is_capped(tmp_path):
    size = REAL_BUNDLE.stat().st_size
    with pytest.raises(BundleError, match="over the total limit"):
        read_bundle(REAL_BUNDLE, total_limit_bytes=size - 1)
    assert read_bundle(REAL_BUNDLE, total_limit_bytes=size).manifest.name


def test_too_many_members_are_refused_from_the_headers(tmp_path, extracted):
    from edge.bundle import MEMBER_COUNT_LIMIT

    parts = [regular_member(f"f{i}.bin", b"") for i in range(MEMBER_COUNT_LIMIT + 1)]
    path = tmp_path / "many.edgebundle"
    path.write_bytes(tar_bytes(*parts))
    with pytest.raises(BundleError, match="more than .* members"):
        read_bundle(path)
    assert extracted == []


def test_an_oversized_signature_member_is_refused(tmp_path, extracted):
    members = real_members()
    path = rebuilt(tmp_path / "m.edgebundle", members[:1] + [("manifest.sig", b" " * 100_000)] + members[1:])
    with pytest.raises(BundleError, match="over the .*-byte limit"):
        read_bundle(path)
    assert extracted == []


# --- item 2: errors outside the project's classes -----------------------------------------------------------


def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


def _real_manifest_text(edit) -> str:
    m = real_manifest()
    edit(m)
    return json.dumps(m)


HOSTILE_MANIFESTS = {
    "deeply nested JSON": '{"parity": ' + _deep(100_000) + "}",
    "nested below the JSON parser's limit": _real_manifest_text(lambda m: m.update(training={"x": json.loads(
        _deep(900))})),
    "400-digit rate_hz": _real_manifest_text(lambda m: m.update(rate_hz=10 ** 400)),
    "infinite rate_hz": _real_manifest_text(lambda m: m.update(rate_hz=float("inf"))),
    "400-digit normalisation min": _real_manifest_text(
        lambda m: m["inputs"][0]["normalisation"].__setitem__("min", [10 ** 400] * 18)),
    "400-digit normalisation std": _real_manifest_text(
        lambda m: m["outputs"][0].__setitem__("normalisation", {"kind": "standard", "mean": [0], "std": [10 ** 400]})),
    "probe.file a list": _real_manifest_text(lambda m: m["probe"].__setitem__("file", ["probe.npz"])),
    "probe.file a dict": _real_manifest_text(lambda m: m["probe"].__setitem__("file", {"a": 1})),
    "perm with mixed types": _real_manifest_text(
        lambda m: m["artifacts"][0]["tensor_map"]["inputs"][0].__setitem__("perm", [0, "1"])),
    "perm of floats": _real_manifest_text(
        lambda m: m["artifacts"][0]["tensor_map"]["inputs"][0].__setitem__("perm", [0.0, 1.0])),
    "perm of lists": _real_manifest_text(
        lambda m: m["artifacts"][0]["tensor_map"]["inputs"][0].__setitem__("perm", [[0], [1]])),
    "a 400-digit dimension": _real_manifest_text(lambda m: m["outputs"][0].__setitem__("shape", [10 ** 400, 1])),
    "not UTF-8": b"\xff\xfe{}",
}


@pytest.mark.parametrize("case", sorted(HOSTILE_MANIFESTS))
def test_hostile_manifests_are_bundle_errors(tmp_path, case):
    path = with_manifest(tmp_path / "m.edgebundle", HOSTILE_MANIFESTS[case])
    with pytest.raises(BundleError) as info:
        read_bundle(path)
    assert type(info.value).__module__ == "edge.errors"
    assert "expected" in str(info.value)


def test_deep_json_is_refused_even_under_an_unlimited_recursion_limit(tmp_path, signing_key):
    """onnx2tf (imported with the exporter) sets the recursion limit to 2**31 - 1: json.loads then
    recurses until the C stack overflows and the process dies (SIGSEGV). Run in a subprocess so a crash is
    a failure, not the end of the test run."""
    deep_manifest = with_manifest(tmp_path / "m.edgebundle", '{"parity": ' + _deep(1_000_000) + "}")
    members = [(n, d) for n, d in real_members()]
    deep_sig = rebuilt(tmp_path / "s.edgebundle", members[:1] + [("manifest.sig", _deep(30_000).encode())]
                       + members[1:])
    script = (
        "import sys\n"
        "sys.setrecursionlimit(2**31 - 1)\n"
        "from edge.bundle import read_bundle\n"
        "from edge.errors import BundleError\n"
        "for path, keys in ((sys.argv[2], None), (sys.argv[3], [sys.argv[1]])):\n"
        "    try:\n"
        "        read_bundle(path, trusted_keys=keys)\n"
        "    except BundleError as exc:\n"
        "        print(type(exc).__name__, 'nested' in str(exc))\n"
    )
    done = subprocess.run([sys.executable, "-c", script, public_key_hex(signing_key), str(deep_manifest),
                           str(deep_sig)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[:2] == ["BundleError True", "SignatureError True"], done.stdout


def test_the_validator_refuses_nesting_itself():
    """Manifest.from_dict is public: a deep Python object gets the same refusal as a deep manifest.json."""
    m = real_manifest()
    m["training"] = json.loads(_deep(500))
    with pytest.raises(BundleError, match="nested deeper than"):
        Manifest.from_dict(m)


def test_edge_info_shows_non_numeric_ops(tmp_path, capsys):
    path = with_manifest(tmp_path / "m.edgebundle", _real_manifest_text(
        lambda m: m["artifacts"][0].__setitem__("ops", {"ADD": "many", "MUL": [1]})))
    assert main(["info", str(path)]) == 0
    assert "model.onnx" in capsys.readouterr().out


def _run_with_timeout(fn, timeout_s: float = 10.0):
    """``fn()``'s exception (or None) from a thread; fails the test if it is still running after ``timeout_s``."""
    box: dict[str, BaseException | None] = {"exc": None}

    def target():
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["exc"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout_s)
    return thread.is_alive(), box["exc"]


def _unblock(fifo: Path) -> None:
    """Open the FIFO's write end so a reader stuck in open() returns (cleanup after a hang)."""
    try:
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    except OSError:
        pass


def test_a_fifo_is_refused_without_hanging_or_being_opened(tmp_path, monkeypatch):
    fifo = tmp_path / "pipe.edgebundle"
    os.mkfifo(fifo)
    opened: list[str] = []
    real_open = os.open
    monkeypatch.setattr(os, "open", lambda path, *a, **k: opened.append(os.fspath(path)) or real_open(path, *a, **k))
    hung, exc = _run_with_timeout(lambda: read_bundle(fifo))
    if hung:
        _unblock(fifo)
        pytest.fail("read_bundle hung on a FIFO")
    assert isinstance(exc, BundleError) and "is a FIFO, not a regular file" in str(exc), exc
    assert str(fifo) not in opened  # refused by os.stat alone


def test_a_fifo_swapped_in_after_the_stat_is_refused_without_hanging(tmp_path, monkeypatch):
    """Between os.stat and open the path may change: the open is non-blocking and fstat checks again."""
    fifo = tmp_path / "pipe.edgebundle"
    os.mkfifo(fifo)
    real_stat = os.stat
    monkeypatch.setattr(os, "stat", lambda path, *a, **k: real_stat(REAL_BUNDLE if os.fspath(path) == str(fifo)
                                                                     else path, *a, **k))
    hung, exc = _run_with_timeout(lambda: read_bundle(fifo))
    if hung:
        _unblock(fifo)
        pytest.fail("read_bundle hung on a FIFO")
    assert isinstance(exc, BundleError) and "is a FIFO, not a regular file" in str(exc), exc


def test_a_header_tarfile_cannot_parse_is_a_bundle_error(tmp_path):
    """tarfile raises a bare ValueError for a PAX sparse map that is not numbers."""
    info = tarfile.TarInfo("model.onnx")
    info.size = 0
    info.pax_headers = {"GNU.sparse.map": "x,y", "GNU.sparse.size": "10"}
    path = tmp_path / "pax.edgebundle"
    path.write_bytes(regular_member("manifest.json", b"{}") + info.tobuf(tarfile.PAX_FORMAT) + b"\0" * 1024)
    with pytest.raises(BundleError, match="archive is corrupt or truncated"):
        read_bundle(path)


@pytest.mark.parametrize("kind", ["missing", "directory"])
def test_a_bundle_path_that_is_no_file_is_a_bundle_error(tmp_path, kind):
    path = tmp_path / "x.edgebundle"
    if kind == "directory":
        path.mkdir()
    with pytest.raises(BundleError, match="no such bundle file" if kind == "missing" else "is a directory, not"):
        read_bundle(path)


@pytest.mark.parametrize("kind", ["missing file", "directory", "non-UTF-8 bytes", "FIFO", "not a key"])
def test_edge_info_with_a_bad_trusted_key_says_what_is_wrong(tmp_path, capsys, kind):
    key = tmp_path / "k.pub"
    if kind == "directory":
        key.mkdir()
    elif kind == "non-UTF-8 bytes":
        key.write_bytes(b"\xff\xfe\x00\x81" * 8)
    elif kind == "FIFO":
        os.mkfifo(key)
    elif kind == "not a key":
        key.write_text("hello\n")
    codes: list[int] = []
    hung, exc = _run_with_timeout(lambda: codes.append(main(["info", "--trusted-key", str(key), str(REAL_BUNDLE)])))
    if hung:
        _unblock(key)
        pytest.fail("edge info hung on the trusted key")
    assert exc is None and codes == [1], exc  # main() turns every EdgeError into a message and exit code 1
    err = capsys.readouterr().err
    assert err.startswith("edge info: error: trusted key") and "Traceback" not in err
    assert "64 hex digits" in err and "PEM" in err and "OpenSSH" in err


def test_load_trusted_keys_raises_signature_errors(tmp_path):
    from edge.bundle import load_trusted_keys

    with pytest.raises(SignatureError, match="no such trusted key file"):
        load_trusted_keys([tmp_path / "absent.pub"])
    with pytest.raises(SignatureError, match="expected"):
        load_trusted_keys([12345])


def test_sparse_member_helper_really_expands(tmp_path):
    """The bomb is only a test of anything if tarfile would expand it: check the helper's headers."""
    path = tmp_path / "one.tar"
    path.write_bytes(tar_bytes(sparse_member("s.bin", b"\x01" * 100, 5_000_000)))
    with tarfile.open(path) as tar:
        member = tar.next()
        assert member.issparse() and member.size == 5_000_000
        assert len(tar.extractfile(member).read()) == 5_000_000
