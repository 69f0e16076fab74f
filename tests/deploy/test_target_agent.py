"""The program `edge flash` runs on a robot (edge.deploy.remote.agent_program), run here the way a bare
robot runs it: a Python with no site-packages (`-S`, so neither edge nor numpy is importable) and the
program text on `-c`. What ssh adds on top is only the transport (tests/deploy/test_flash_remote.py)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

from edge.deploy.remote import agent_program
from edge.deploy.target import Target


def _agent(tmp_path, *args: str, stdin: bytes = b"") -> tuple[int, dict]:
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", agent_program(), *args], input=stdin, cwd=tmp_path,
                          capture_output=True, timeout=60)
    assert proc.stderr == b"", proc.stderr.decode()
    return proc.returncode, json.loads(proc.stdout)


def test_the_agent_installs_lists_and_refuses_without_edge_installed(tmp_path):
    robot = str(tmp_path / "robot")
    code, status = _agent(tmp_path, "status", robot)
    assert code == 0 and status["exists"] is False and status["config"]["keep_versions"] == 3
    code, status = _agent(tmp_path, "init", robot, "--config", json.dumps({"keep_versions": 2}))
    assert code == 0 and status["config"]["keep_versions"] == 2
    data = b"bundle bytes" * 100
    sha = hashlib.sha256(data).hexdigest()
    code, out = _agent(tmp_path, "install", robot, "--size", str(len(data)), "--sha256", sha,
                       "--meta", json.dumps({"name": "roll", "version": "1.0"}), stdin=data)
    assert code == 0 and out["installed"]["id"] == f"0001-roll-1.0-{sha[:12]}" and not out["already_current"]
    assert Target(robot).current().sha256 == sha  # the same layout as an in-process install
    code, listing = _agent(tmp_path, "list", robot)
    assert code == 0 and listing["current"] == out["installed"]["id"] and len(listing["versions"]) == 1
    # The stand-in error classes of a robot without edge still name the error's role.
    code, out = _agent(tmp_path, "install", robot, "--size", str(len(data)), "--sha256", "0" * 64, stdin=data)
    assert code == 1 and out["error"]["type"] == "IntegrityError" and "damaged in transfer" in out["error"]["message"]
    code, out = _agent(tmp_path, "rollback", robot)
    assert code == 1 and out["error"]["type"] == "OperationError" and "first version" in out["error"]["message"]
