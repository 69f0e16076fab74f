"""The target agent's commands run in this process (``agent_main``), each answer read back as the JSON a
flasher parses: tests/deploy/test_target_agent.py runs the same program as a bare robot does (``python -I
-S``), which also proves it needs nothing but the standard library; here every command and error role is
checked where a mutation tool can see it."""

from __future__ import annotations

import hashlib
import io
import json
import os

import pytest

from edge.deploy.target import Target, agent_main


def _run(capsys, *argv: str) -> tuple[int, dict]:
    code = agent_main(list(argv))
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    assert len(lines) == 1, out  # one JSON object, one line: the flasher reads exactly that
    return code, json.loads(lines[0])


def _stdin(monkeypatch, data: bytes) -> None:
    monkeypatch.setattr("sys.stdin", io.TextIOWrapper(io.BytesIO(data)))


DATA = b"bundle bytes " * 300
SHA = hashlib.sha256(DATA).hexdigest()


def test_status_init_install_list_and_rollback(tmp_path, capsys, monkeypatch):
    robot = str(tmp_path / "robot")
    code, status = _run(capsys, "status", robot)
    assert code == 0 and status["exists"] is False and status["has_config"] is False
    assert not os.path.exists(robot)  # status only looks
    code, status = _run(capsys, "status", robot, "--prepare-upload")
    assert code == 0 and os.path.isdir(os.path.join(robot, ".uploads"))
    code, status = _run(capsys, "init", robot, "--config", json.dumps({"keep_versions": 5}))
    assert code == 0 and status["config"] == {"require_signature": False, "trusted_keys": [], "keep_versions": 5}
    assert status["has_config"] is True and Target(robot).config().keep_versions == 5
    ids = []
    for version in ("1.0", "2.0"):
        data = DATA + version.encode()
        sha = hashlib.sha256(data).hexdigest()
        _stdin(monkeypatch, data)
        code, out = _run(capsys, "install", robot, "--size", str(len(data)), "--sha256", sha,
                         "--meta", json.dumps({"name": "roll", "version": version}))
        assert code == 0 and out["installed"]["id"] == f"{len(ids) + 1:04d}-roll-{version}-{sha[:12]}"
        assert out["already_current"] is False
        ids.append(out["installed"]["id"])
    code, listing = _run(capsys, "list", robot)
    assert code == 0 and listing["current"] == ids[1] and [v["id"] for v in listing["versions"]] == ids
    assert listing["directory"] == os.path.abspath(robot)
    code, back = _run(capsys, "rollback", robot)
    assert code == 0 and back["installed"]["id"] == ids[0] and back["previous"]["id"] == ids[1]
    assert back["directory"] == os.path.abspath(robot)
    assert Target(robot).current_id() == ids[0]


def test_init_without_a_config_writes_the_defaults(tmp_path, capsys):
    robot = str(tmp_path / "robot")
    code, status = _run(capsys, "init", robot)
    assert code == 0 and status["has_config"] is True and status["config"]["keep_versions"] == 3


def test_help_names_the_program_every_command_and_option(capsys):
    with pytest.raises(SystemExit) as info:
        agent_main(["--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps to the terminal's width
    assert text.startswith("usage: edge-target-agent ")
    assert "{status,list,install,rollback,init}" in text
    for option, words in (("--meta META", "JSON: name, version, signed_by, source"),
                          ("--upload UPLOAD", "install DIR/.uploads/<name> instead of stdin"),
                          ("--config CONFIG", "JSON config for init"),
                          ("--prepare-upload", "status: also create the uploads directory")):
        assert f"{option} {words}" in text


def test_an_unknown_command_is_refused_by_the_parser(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        agent_main(["erase", str(tmp_path / "robot")])
    assert info.value.code == 2 and "invalid choice: 'erase'" in capsys.readouterr().err
    assert not (tmp_path / "robot").exists()


def test_install_of_an_upload_hashes_it_and_removes_it(tmp_path, capsys):
    robot = tmp_path / "robot"
    Target(robot)._ensure_dirs()
    upload = robot / ".uploads" / f"{SHA}.edgebundle"
    upload.write_bytes(DATA)
    code, out = _run(capsys, "install", str(robot), "--upload", upload.name, "--meta", json.dumps({"name": "m"}))
    assert code == 0 and out["installed"]["sha256"] == SHA and out["installed"]["size_bytes"] == len(DATA)
    assert not upload.exists()  # installed: the upload is gone
    assert Target(robot).current().sha256 == SHA and Target(robot).current().name == "m"
    # An upload under another name, its hash given on the command line.
    data = DATA + b"2"
    sha = hashlib.sha256(data).hexdigest()
    (robot / ".uploads" / "bundle.edgebundle").write_bytes(data)
    code, out = _run(capsys, "install", str(robot), "--upload", "bundle.edgebundle", "--sha256", sha)
    assert code == 0 and out["installed"]["sha256"] == sha and out["previous"]["sha256"] == SHA


@pytest.mark.parametrize("argv, kind, words", [
    (["--size", str(len(DATA)), "--sha256", "0" * 64], "IntegrityError", "damaged in transfer"),
    (["--size", "0", "--sha256", SHA], "EdgeValueError", "positive integer"),
    (["--upload", "absent.edgebundle", "--sha256", SHA], "OperationError", "the copy did not complete"),
])
def test_an_install_refused_names_the_role_of_its_error(tmp_path, capsys, monkeypatch, argv, kind, words):
    robot = str(tmp_path / "robot")
    _stdin(monkeypatch, DATA)
    code, out = _run(capsys, "install", robot, *argv)
    assert code == 1 and out["error"]["type"] == kind and words in out["error"]["message"]
    assert Target(robot).current_id() is None


def test_an_os_error_outside_edges_classes_still_reports_an_operation_error(tmp_path, capsys):
    """A layout broken by hand (``versions`` a file): listing it fails with a plain NotADirectoryError."""
    robot = tmp_path / "robot"
    robot.mkdir()
    (robot / "versions").write_text("not a directory")
    code, out = _run(capsys, "list", str(robot))
    assert code == 1 and out["error"]["type"] == "OperationError" and "Not a directory" in out["error"]["message"]


def test_a_bad_config_for_init_is_a_value_error(tmp_path, capsys):
    code, out = _run(capsys, "init", str(tmp_path / "robot"), "--config", json.dumps({"keep_versions": 0}))
    assert code == 1 and out["error"]["type"] == "EdgeValueError" and "keep_versions" in out["error"]["message"]
    assert out["error"]["message"].startswith("--config: ")  # names where the bad value came from
