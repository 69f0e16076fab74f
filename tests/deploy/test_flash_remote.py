"""`edge flash` to a robot over OpenSSH, against a real sshd on 127.0.0.1 (started by `.ci/sshd.sh`).

Skipped, with the reason, when EDGE_TEST_SSH_TARGET/PORT/KEY/KNOWN_HOSTS (or EDGE_TEST_SSH_ENV, the file
.ci/sshd.sh writes) are not set. The "robot" is this machine, so the tests can look at the target
directory directly after each step; the installer runs there with the system python3 (which need not
have edge installed: the install code travels with the command)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import edge.runtime as rt
from edge.cli import main
from edge.deploy.flash import flash, open_target
from edge.deploy.target import PAUSE_ENV, PAUSE_FILE_ENV, Target, TargetConfig
from edge.errors import IntegrityError, OperationError, SignatureError
from tests.deploy.conftest import tree, which_version

ROOT = Path(__file__).resolve().parents[2]
VARS = ("EDGE_TEST_SSH_TARGET", "EDGE_TEST_SSH_PORT", "EDGE_TEST_SSH_KEY", "EDGE_TEST_SSH_KNOWN_HOSTS")


def _ssh_settings() -> dict[str, str] | None:
    found = {k: os.environ[k] for k in VARS if os.environ.get(k)}
    env_file = os.environ.get("EDGE_TEST_SSH_ENV")
    if len(found) < len(VARS) and env_file and os.path.exists(env_file):
        for line in Path(env_file).read_text().splitlines():
            key, _, value = line.partition("=")
            found.setdefault(key.strip(), value.strip())
    return found if all(found.get(k) for k in VARS) else None


SETTINGS = _ssh_settings()
pytestmark = pytest.mark.skipif(SETTINGS is None, reason="no test sshd: run `source .ci/sshd.sh` first "
                                "(sets EDGE_TEST_SSH_TARGET, _PORT, _KEY, _KNOWN_HOSTS)")
# Only to keep the tests quick on a loaded CI machine: the default post-quantum key exchange costs ~0.2 s per connection.
FAST_KEX = "KexAlgorithms=curve25519-sha256,curve25519-sha256@libssh.org,sntrup761x25519-sha512@openssh.com"
REMOTE_PYTHON = "/usr/bin/python3" if os.path.exists("/usr/bin/python3") else "python3"


@pytest.fixture
def remote(tmp_path):
    """(target string, options for open_target/flash, CLI options, the directory as seen locally)."""
    directory = tmp_path / "robot-models"
    spec = f"{SETTINGS['EDGE_TEST_SSH_TARGET']}:{directory}"
    options = dict(port=int(SETTINGS["EDGE_TEST_SSH_PORT"]), identity=SETTINGS["EDGE_TEST_SSH_KEY"],
                   ssh_options=[f"UserKnownHostsFile={SETTINGS['EDGE_TEST_SSH_KNOWN_HOSTS']}", "StrictHostKeyChecking=yes", FAST_KEX],
                   remote_python=REMOTE_PYTHON)
    cli = ["-p", SETTINGS["EDGE_TEST_SSH_PORT"], "-i", SETTINGS["EDGE_TEST_SSH_KEY"],
           "-o", f"UserKnownHostsFile={SETTINGS['EDGE_TEST_SSH_KNOWN_HOSTS']}", "-o", "StrictHostKeyChecking=yes",
           "-o", FAST_KEX, "--remote-python", REMOTE_PYTHON]
    return spec, options, cli, directory


def _running(directory: Path, mlps) -> str:
    v = Target(directory).current()
    v.check_bundle()
    with rt.load(v.bundle_path, backend="onnx") as model:
        return which_version(model, mlps)


def test_flash_list_and_rollback_over_ssh(remote, bundles, mlps):
    spec, options, _, directory = remote
    first = flash(bundles["v1"], spec, **options)
    second = flash(bundles["v2"], spec, **options)
    assert second.previous["id"] == first.installed["id"] and second.target.startswith(SETTINGS["EDGE_TEST_SSH_TARGET"])
    assert _running(directory, mlps) == "v2"
    assert second.installed["source"].endswith(str(bundles["v2"]))
    endpoint = open_target(spec, **options)
    listing = endpoint.listing()
    assert listing["current"] == second.installed["id"] and len(listing["versions"]) == 2
    assert endpoint.rollback()["installed"]["id"] == first.installed["id"]
    assert _running(directory, mlps) == "v1"


@pytest.mark.parametrize("transport", ["rsync", "scp"])
def test_flash_by_copying_first(transport, remote, bundles, mlps):
    spec, options, _, directory = remote
    if shutil.which(transport) is None:
        pytest.skip(f"no {transport} here")
    report = flash(bundles["v2"], spec, transport=transport, **options)
    assert report.installed["id"].startswith("0001-") and _running(directory, mlps) == "v2"
    assert not os.listdir(directory / ".uploads")  # the copy was consumed by the install


def test_remote_target_requiring_signatures(remote, bundles, signed_bundles, keys, mlps):
    spec, options, _, directory = remote
    endpoint = open_target(spec, **options)
    endpoint.write_config(TargetConfig(require_signature=True, trusted_keys=[keys["trusted_hex"]]))
    before = tree(directory)
    with pytest.raises(SignatureError, match="requires bundles signed"):
        flash(bundles["v1"], spec, **options)
    with pytest.raises(SignatureError, match="does not verify"):
        flash(signed_bundles["stranger"], spec, **options)
    assert tree(directory) == before
    assert flash(signed_bundles["trusted"], spec, **options).installed["signed_by"]
    assert _running(directory, mlps) == "v2"


def test_bytes_damaged_in_transfer_are_refused_on_the_robot(remote, bundles, mlps):
    spec, options, _, directory = remote
    flash(bundles["v1"], spec, **options)
    endpoint = open_target(spec, **options)
    data = bundles["v2"].read_bytes()
    import hashlib

    half = len(data) // 2
    damaged = data[:half] + bytes(b ^ 0xFF for b in data[half:half + 10]) + data[half + 10:]
    with pytest.raises(IntegrityError, match="damaged in transfer.*unchanged"):
        endpoint.install_bytes(damaged, hashlib.sha256(data).hexdigest(), {"name": "x", "version": "1"})
    assert _running(directory, mlps) == "v1" and not os.listdir(directory / ".staging")


def test_a_flash_killed_during_the_transfer_leaves_the_previous_model(remote, bundles, mlps, tmp_path):
    spec, options, cli, directory = remote
    flash(bundles["v1"], spec, **options)
    marker = tmp_path / "paused"
    env = dict(os.environ, **{PAUSE_ENV: "transfer", PAUSE_FILE_ENV: str(marker)})
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "edge", "flash", str(bundles["v2"]), "--target", spec, *cli],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert marker.exists(), proc.communicate()
    proc.send_signal(signal.SIGKILL)  # the ssh child sees its stdin close: the robot gets half a bundle
    proc.wait()
    end = time.monotonic() + 30
    while Target(directory).status()["current"]["id"].startswith("0001") and time.monotonic() < end:
        lock = directory / ".lock"
        try:  # wait until the robot-side installer has given up (it releases the lock when it exits)
            import fcntl

            with open(lock) as fh:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except OSError:
            time.sleep(0.05)
    assert _running(directory, mlps) == "v1"
    assert flash(bundles["v2"], spec, **options).installed["seq"] == 2
    assert _running(directory, mlps) == "v2" and not os.listdir(directory / ".staging")


def test_the_edge_flash_command_over_ssh(remote, bundles, capsys):
    spec, _, cli, directory = remote
    assert main(["flash", str(bundles["v1"]), "--target", spec, *cli]) == 0
    out = capsys.readouterr().out
    assert "installed test_mlp 1.0.0" in out and "first version on this target" in out
    assert main(["flash", "--list", "--target", spec, *cli]) == 0
    assert "* 0001-test_mlp-1.0.0-" in capsys.readouterr().out
    assert main(["flash", "--rollback", "--target", spec, *cli]) == 1
    assert "no earlier one" in capsys.readouterr().err


def test_unreachable_robot_and_missing_python_are_explained(remote, bundles):
    spec, options, _, directory = remote
    wrong_port = dict(options, port=1)
    with pytest.raises(OperationError, match="could not reach .* over ssh.*ssh-copy-id"):
        flash(bundles["v1"], spec, **wrong_port)
    from edge.errors import UnavailableError

    with pytest.raises(UnavailableError, match="was not found on the robot"):
        flash(bundles["v1"], spec, **dict(options, remote_python="python3-that-does-not-exist"))
    assert not directory.exists()
