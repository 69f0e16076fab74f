"""The install's promises, each held by a test that fails when the code that keeps it is removed
(issue 13, item 21): ``current`` is switched by one rename (never absent), every step is made durable by
an fsync of the file and of its directory, a rollback re-checks the version it goes back to, and a
stream whose bytes do not hash to what was announced is refused on the local path too."""

from __future__ import annotations

import errno
import hashlib
import io
import os
import stat

import pytest

from edge.cli import main
from edge.deploy.flash import LocalEndpoint, flash
from edge.deploy.target import Target
from edge.errors import IntegrityError, OperationError


def _resolves(t: Target) -> bool:
    """``current`` names a complete version: its install.json and bundle are there."""
    return os.path.isfile(os.path.join(t.current_link, "install.json")) and os.path.isfile(
        os.path.join(t.current_link, "bundle.edgebundle"))


def test_current_is_never_absent_while_it_is_switched(tmp_path, bundles, monkeypatch):
    """Every link/rename/unlink during an install and a rollback is followed by a look at ``current``."""
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    gaps = []
    for name in ("symlink", "replace", "rename", "unlink", "remove"):
        real = getattr(os, name)

        def watched(*args, _real=real, _name=name, **kwargs):
            result = _real(*args, **kwargs)
            if not _resolves(t):
                gaps.append((_name, args))
            return result

        monkeypatch.setattr(os, name, watched)
    flash(bundles["v2"], t.directory)
    t.rollback()
    assert gaps == []
    assert t.current().version == "1.0.0"


def test_a_crash_while_current_is_being_linked_leaves_the_old_link(tmp_path, bundles, monkeypatch):
    """A kill between "old link gone" and "new link made" simulated: os.symlink fails when it would
    create ``current`` itself (one rename of a finished link never gets there)."""
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    real = os.symlink

    def symlink(src, dst, *args, **kwargs):
        if os.path.abspath(dst) == t.current_link:
            raise OSError(errno.EIO, "killed while linking current")
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "symlink", symlink)
    try:
        flash(bundles["v2"], t.directory)
    except OperationError:
        pass
    assert _resolves(t) and t.current().version in ("1.0.0", "2.0.0")


def _fsyncs(monkeypatch) -> list[tuple[str, str]]:
    """Spy on os.fsync: (kind "dir"/"file", path) of every descriptor synced, in order."""
    log: list[tuple[str, str]] = []
    real = os.fsync

    def fsync(fd):
        kind = "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"
        log.append((kind, os.readlink(f"/proc/self/fd/{fd}")))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return log


def _after(log, synced, event) -> bool:
    """Whether ``synced`` was fsynced after ``event`` happened (both in the one ordered ``log``)."""
    return event in log and synced in log[log.index(event):]


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names descriptors through /proc")
def test_every_step_is_fsynced_file_and_directory(tmp_path, bundles, monkeypatch):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    log = _fsyncs(monkeypatch)
    real_replace, real_rename = os.replace, os.rename

    def replace(src, dst, *a, **k):
        real_replace(src, dst, *a, **k)
        log.append(("replace", os.path.abspath(dst)))

    def rename(src, dst, *a, **k):
        real_rename(src, dst, *a, **k)
        log.append(("rename", os.path.abspath(dst)))

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "rename", rename)
    report = flash(bundles["v2"], t.directory)
    vid = report.installed["id"]
    final = os.path.join(t.directory, "versions", vid)
    staged = os.path.join(t.directory, ".staging", vid)
    assert ("file", os.path.join(staged, "bundle.edgebundle")) in log
    assert ("file", os.path.join(staged, "install.json")) in log
    assert ("dir", staged) in log  # the two files' names, before the directory moves
    # After the move into versions/ both directories it touched, and after the switch the target's.
    assert _after(log, ("dir", os.path.join(t.directory, "versions")), ("rename", final))
    assert _after(log, ("dir", t.directory), ("replace", t.current_link))
    del log[:]
    t.rollback()
    assert _after(log, ("dir", t.directory), ("replace", t.current_link))


def _corrupt(path: str) -> None:
    with open(path, "r+b") as fh:
        fh.seek(100)
        byte = fh.read(1)
        fh.seek(100)
        fh.write(bytes([byte[0] ^ 0xFF]))


def test_rollback_refuses_a_damaged_previous_version(tmp_path, bundles, capsys):
    t = Target(tmp_path / "dev")
    first = flash(bundles["v1"], tmp_path / "dev").installed
    second = flash(bundles["v2"], t.directory).installed
    _corrupt(os.path.join(first["path"], "bundle.edgebundle"))
    with pytest.raises(IntegrityError, match="stored bundle is damaged"):
        t.rollback()
    assert t.current_id() == second["id"]
    assert main(["flash", "--rollback", "--target", t.directory]) == 1
    assert "stored bundle is damaged" in capsys.readouterr().err and t.current_id() == second["id"]


def test_a_stream_that_does_not_hash_to_the_announced_sha256_is_refused(tmp_path, bundles):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    data = bundles["v2"].read_bytes()
    announced = hashlib.sha256(data).hexdigest()
    damaged = data[:500] + bytes([data[500] ^ 0xFF]) + data[501:]
    with pytest.raises(IntegrityError, match="damaged in transfer"):
        t.install(io.BytesIO(damaged), len(damaged), announced, {"name": "x", "version": "2"})
    # The same through the flasher's local endpoint, which must pass on the verified hash, not recompute it.
    with pytest.raises(IntegrityError, match="damaged in transfer"):
        LocalEndpoint(t.directory).install_bytes(damaged, announced, {"name": "x", "version": "2"})
    assert t.current().version == "1.0.0" and len(t.versions()) == 1
    assert os.listdir(os.path.join(t.directory, ".staging")) == []
