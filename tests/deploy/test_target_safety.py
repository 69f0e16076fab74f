"""What a `--target` string may be, and what `edge flash` writes where (issue 13, item 12).

A target is an existing directory here or a valid ``user@host[:dir]`` (``ssh://`` too): nothing else is
guessed into a new local directory tree, nothing reaches ssh as an option, the listing cannot be spoofed
by a model name, and the modes of what the install creates do not depend on the umask. The property at
the end: any string either parses or raises the project's EdgeValueError, and creates nothing."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.cli import main
from edge.deploy.flash import LocalEndpoint, flash, printable
from edge.deploy.remote import SshSpec, SshTarget, parse_target
from edge.deploy.target import Target, TargetConfig
from edge.errors import EdgeError, EdgeValueError

EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))


# ---- which strings are targets ---------------------------------------------------------------------

@pytest.mark.parametrize("text, user, host, directory", [
    ("pi@robot.local", "pi", "robot.local", "edge-models"),
    ("pi@robot.local.", "pi", "robot.local.", "edge-models"),
    ("robot-1.lab:models", None, "robot-1.lab", "models"),
    ("pi@192.168.1.20:/opt/m", "pi", "192.168.1.20", "/opt/m"),
    ("pi@[fe80::1%eth0]:m", "pi", "fe80::1%eth0", "m"),
    ("[::1]:m", None, "::1", "m"),
    ("_svc.edge@robot", "_svc.edge", "robot", "edge-models"),
    ("ssh://pi@robot:2222/opt/models", "pi", "robot", "/opt/models"),
    ("ssh://[2001:db8::7]/~/m", None, "2001:db8::7", "~/m"),
])
def test_valid_remote_targets_parse(text, user, host, directory):
    spec = parse_target(text)
    assert isinstance(spec, SshSpec) and (spec.user, spec.host, spec.directory) == (user, host, directory)


@pytest.mark.parametrize("text", [
    "-oProxyCommand=touch pwned",          # an ssh option, not a host
    "-oProxyCommand=sh -c x/y",            # ... with a '/': used to become a local directory tree
    "pi@host;touch x",                      # shell metacharacters in the host
    "pi@-oProxyCommand=x",                  # a host that ssh would read as an option
    "-pi@robot",
    "p;i@robot", "pi user@robot", "pi@ro bot", "pi@robot_1", "pi@a..b", "pi@-robot", "pi@robot-",
    "pi@" + "a" * 64 + ".lab",              # a label over 63 characters
    "pi@" + ".".join(["abcdefgh"] * 29),    # a name over 253 characters
    "pi@999.1.1.1", "pi@1.2.3",             # all-numeric: must be a real IPv4 address
    "pi@[not-ipv6]:m", "pi@[fe80::1:m", "pi@", "@robot",
    "ssh://-oProxyCommand=x/m", "ssh://pi@ro$t/m", "ssh://pi@robot:22x/m", "ssh://",
    "robots/pi",                            # neither an existing directory nor user@host
    "robot",                                # a bare word is a directory name here, and there is none
    "pi@host:-rf",                          # a remote directory the agent would read as an option
])
def test_targets_that_are_neither_a_directory_nor_user_at_host_are_refused(text, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(EdgeValueError) as err:
        parse_target(text)
    assert "an existing directory" in str(err.value) and "[user@]host[:dir]" in str(err.value)  # both forms
    assert os.listdir(tmp_path) == []


def test_the_refusal_spells_out_both_forms_and_creates_nothing(tmp_path, monkeypatch, bundles, capsys):
    monkeypatch.chdir(tmp_path)
    for target in ("robots/pi", "pi@host;touch x"):
        assert main(["flash", str(bundles["v1"]), "--target", target]) == 1
        err = capsys.readouterr().err
        assert "an existing directory" in err and "[user@]host[:dir]" in err
    assert main(["flash", str(bundles["v1"]), "--target=-oProxyCommand=touch pwned/x"]) == 1
    assert "must not start with '-'" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []
    assert "edge flash --init" in _refusal("robots/pi")


def _refusal(text: str) -> str:
    with pytest.raises(EdgeValueError) as err:
        parse_target(text)
    return str(err.value)


def test_an_existing_directory_is_local_whatever_its_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "a:b").mkdir()
    assert parse_target("models") == Path("models")
    assert parse_target("./models/a:b") == Path("./models/a:b")
    assert parse_target(str(tmp_path / "models")) == tmp_path / "models"


def test_init_makes_a_new_local_directory_and_only_that(tmp_path, monkeypatch, bundles):
    monkeypatch.chdir(tmp_path)
    assert main(["flash", "--init", "--target", "dev", "--keep", "2"]) == 0
    assert Target(tmp_path / "dev").config() == TargetConfig(keep_versions=2)
    assert main(["flash", str(bundles["v1"]), "--target", "dev"]) == 0
    assert Target(tmp_path / "dev").current().version == "1.0.0"
    # ...but not a tree of missing parents: that is a typo more often than a wish.
    assert main(["flash", "--init", "--target", "no/such/parent"]) == 1
    assert not (tmp_path / "no").exists()
    # A library caller's Path is unambiguous: it is a directory, made on first install.
    assert flash(bundles["v1"], tmp_path / "lib-dev").installed["seq"] == 1


def test_ssh_sees_the_host_after_a_double_dash(monkeypatch):
    remote = SshTarget(parse_target("pi@robot.local:m"), ssh="true", ssh_options=["UserKnownHostsFile=/k"])
    argv = remote.ssh_argv("echo hi")
    assert argv[-3:] == ["--", "pi@robot.local", "echo hi"] and argv.index("--") == len(argv) - 3
    agent = remote._agent_argv(*remote._agent_args("status"))
    assert agent[-3] == "--" and agent[-1].endswith(" status -- m")  # the agent too reads the directory after `--`
    seen = []

    def run(argv, **kwargs):
        seen.append(argv)
        import subprocess

        return subprocess.CompletedProcess(argv, 0, b"", b"")

    import edge.deploy.remote as remote_module

    monkeypatch.setattr(remote_module.subprocess, "run", run)
    monkeypatch.setattr(remote_module.shutil, "which", lambda tool: "/usr/bin/" + tool)
    for tool in ("scp", "rsync"):
        remote.transport = tool
        remote._copy(b"bytes", None, "/home/pi/m/.uploads/x.edgebundle")
        assert seen[-1][-3] == "--" and seen[-1][-1] == "pi@robot.local:/home/pi/m/.uploads/x.edgebundle"


def test_a_remote_directory_starting_with_a_dash_reaches_the_agent_as_a_directory(tmp_path, monkeypatch):
    import subprocess
    import sys

    from edge.deploy.remote import agent_program

    monkeypatch.chdir(tmp_path)
    remote = SshTarget(SshSpec("robot", "pi", None, "-models"), ssh="true")
    args = remote._agent_args("status")
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", agent_program(), *args], cwd=tmp_path,
                          capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert '"directory": "%s"' % (tmp_path / "-models") in proc.stdout.decode()


# ---- what the listing prints ----------------------------------------------------------------------

def test_printable_escapes_control_characters_like_repr():
    assert printable("roll\n * 0009-x") == "roll\\n * 0009-x"
    assert printable("\x1b[2Jv1\r\x00\u202e") == "\\x1b[2Jv1\\r\\x00\\u202e"
    assert printable("a\\nb") == "a\\\\nb"  # a backslash typed in the name cannot pose as an escape
    assert printable("Rollwinkel-Schätzer 1.0") == "Rollwinkel-Schätzer 1.0"
    assert printable(None) == "None"


def test_flash_list_cannot_be_spoofed_by_a_model_name(tmp_path, capsys):
    import hashlib
    import io

    t = Target(tmp_path / "dev")
    data = b"not really a bundle" * 10
    evil = {"name": "roll 1.0\n * 0009-fake-9.9.9  signed 0123", "version": "\x1b[2J\x1b[31m2.0", "signed_by": "k\n"}
    t.install(io.BytesIO(data), len(data), hashlib.sha256(data).hexdigest(), evil)
    assert main(["flash", "--list", "--target", t.directory]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and len(out.splitlines()) == 3  # heading, one version, the legend
    assert "roll 1.0\\n * 0009-fake" in out and "\\x1b[2J" in out
    listing = LocalEndpoint(t.directory).listing()
    assert listing["versions"][0]["name"] == evil["name"]  # --json keeps the raw value (JSON escapes it)


def test_the_flash_report_escapes_the_model_name(tmp_path, mlps):
    from tests.deploy.conftest import make_bundle

    bundle = make_bundle(tmp_path / "evil.edgebundle", mlps["v1"], "1.0\x1b[2J", name="roll\ninstalled fake")
    text = str(flash(bundle, tmp_path / "dev"))
    assert "\x1b" not in text and "roll\\ninstalled fake 1.0\\x1b[2J" in text


# ---- modes ------------------------------------------------------------------------------------------

@pytest.fixture(params=[0o000, 0o077])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def test_what_the_install_creates_has_its_own_modes_whatever_the_umask(umask, tmp_path, bundles):
    d = tmp_path / "dev"
    assert main(["flash", "--init", "--target", str(d)]) == 0
    report = flash(bundles["v1"], d)
    version = d / "versions" / report.installed["id"]
    expected = {d: 0o755, d / "versions": 0o755, version: 0o755, d / ".staging": 0o700, d / ".uploads": 0o700,
                version / "bundle.edgebundle": 0o644, version / "install.json": 0o644,
                d / "edge-target.json": 0o644, d / ".lock": 0o644}
    assert {str(p): oct(_mode(p)) for p in expected} == {str(p): oct(m) for p, m in expected.items()}


def test_an_existing_target_directory_keeps_the_mode_its_owner_gave_it(tmp_path, bundles):
    d = tmp_path / "dev"
    d.mkdir(mode=0o750)
    d.chmod(0o750)
    flash(bundles["v1"], str(d))
    assert _mode(d) == 0o750


# ---- the property -----------------------------------------------------------------------------------

TARGET_ALPHABET = st.sampled_from(list("pi@robot.local:/-_[]%;$ ~\n\x1b0123456789abcdef") + ["ssh://", "::", ".."])


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.one_of(st.text(max_size=40), st.lists(TARGET_ALPHABET, max_size=16).map("".join)))
def test_any_target_string_parses_or_is_refused_and_creates_nothing(text):
    before = set(os.listdir("."))
    try:
        spec = parse_target(text)
    except EdgeError as exc:
        assert isinstance(exc, EdgeValueError) and str(exc)
        return
    finally:
        assert set(os.listdir(".")) == before
    if isinstance(spec, SshSpec):
        assert not spec.host.startswith("-") and not (spec.user or "").startswith("-")
        assert not spec.directory.startswith("-")
        assert not set(spec.host) & set(" ;$\n\x1b/@")
    else:
        assert os.path.isdir(spec)
