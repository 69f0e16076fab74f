"""A flash killed (SIGKILL: no cleanup runs) at every stage leaves a working install, and the next
flash sweeps the debris. The flash runs as a real `edge flash` subprocess that pauses at the named stage
(EDGE_FLASH_TEST_PAUSE_AT) until it is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import edge.runtime as rt
from edge.deploy.flash import flash
from edge.deploy.target import PAUSE_ENV, PAUSE_FILE_ENV, STAGES, Target
from tests.deploy.conftest import which_version

ROOT = Path(__file__).resolve().parents[2]
PAUSE_WAIT_S = 60.0  # generous: only bounds a hang, the flash reaches its stage in well under a second


def _killed_at(stage: str, argv: list[str], tmp_path: Path) -> str:
    marker = tmp_path / f"paused-{stage}"
    env = dict(os.environ, **{PAUSE_ENV: stage, PAUSE_FILE_ENV: str(marker)})
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "edge", *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + PAUSE_WAIT_S
    while not marker.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"edge flash ended (exit {proc.returncode}) before pausing at {stage!r}: {out} {err}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"edge flash did not reach stage {stage!r}")
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return marker.read_text()


def _running(target: Target, mlps) -> str:
    version = target.current()
    version.check_bundle()  # the installed bytes are exactly what install.json recorded
    with rt.load(version.bundle_path, backend="onnx") as model:
        return which_version(model, mlps)


@pytest.mark.parametrize("stage", ["verified", *STAGES])
def test_a_flash_killed_at_any_stage_leaves_a_working_model(stage, tmp_path, bundles, mlps):
    target = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    assert _killed_at(stage, ["flash", str(bundles["v2"]), "--target", target.directory], tmp_path) == stage
    # Before the rename over `current` the old version runs; after it the new one, complete.
    expected = "v2" if stage == "switched" else "v1"
    assert _running(target, mlps) == expected
    # The next flash (or a repeat of the same one) completes and leaves no debris.
    report = flash(bundles["v2"], target.directory)
    assert report.already_current == (stage == "switched")
    assert _running(target, mlps) == "v2"
    assert os.listdir(os.path.join(target.directory, ".staging")) == []
    assert not [n for n in os.listdir(target.directory) if n.endswith(".tmp")]
    ids = [v.id for v in target.versions()]
    assert ids[0].startswith("0001-") and ids[-1] == target.current_id() and len(ids) == 2
    assert target.rollback()["installed"]["id"] == ids[0]
    assert _running(target, mlps) == "v1"


@pytest.mark.parametrize("stage", ["locked", "linked", "switched"])
def test_a_rollback_killed_at_any_stage_leaves_a_working_model(stage, tmp_path, bundles, mlps):
    target = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    flash(bundles["v2"], target.directory)
    _killed_at(stage, ["flash", "--rollback", "--target", target.directory], tmp_path)
    assert _running(target, mlps) == ("v1" if stage == "switched" else "v2")
    if stage != "switched":
        target.rollback()
    assert _running(target, mlps) == "v1"
