"""`edge flash` to a directory on this machine: verification before copying, atomic install, keep-N,
rollback, and the errors a user meets (tampered or unsigned bundles, full disk, permissions, a second flash)."""

from __future__ import annotations

import errno
import io
import json
import os
import tarfile

import pytest

import edge.runtime as rt
from edge.cli import main
from edge.deploy.flash import flash
from edge.deploy.target import Target, TargetConfig
from edge.deploy.target import install as target_module  # the install checks free space through it
from edge.errors import BundleError, EdgeValueError, IntegrityError, OperationError, SignatureError
from tests.deploy.conftest import tree, which_version


def _running(target: Target, mlps) -> str:
    with rt.load(target.current_bundle_path(), backend="onnx") as model:
        return which_version(model, mlps)


def test_flash_installs_switches_and_rolls_back(tmp_path, bundles, mlps):
    t = Target(tmp_path / "dev")
    first = flash(bundles["v1"], tmp_path / "dev")
    assert first.previous is None and first.installed["id"].startswith("0001-test_mlp-1.0.0-")
    assert os.readlink(t.current_link) == f"versions/{first.installed['id']}"
    assert _running(t, mlps) == "v1"
    second = flash(bundles["v2"], t.directory)
    assert second.previous["id"] == first.installed["id"]
    assert _running(t, mlps) == "v2"
    assert t.current().sha256 == second.sha256 and t.current().size_bytes == bundles["v2"].stat().st_size
    assert "rollback goes back to it" in str(second)

    back = t.rollback()
    assert back["installed"]["id"] == first.installed["id"] and back["previous"]["id"] == second.installed["id"]
    assert _running(t, mlps) == "v1"
    with pytest.raises(OperationError, match="first version installed here"):
        t.rollback()
    # Flashing after a rollback records the version it replaced: the rolled-back one (v1).
    third = flash(bundles["v3"], t.directory)
    assert third.previous["id"] == first.installed["id"]
    assert t.rollback()["installed"]["id"] == first.installed["id"]


def test_keep_versions_prunes_all_but_the_chain_of_the_last_n(tmp_path, bundles, mlps):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=2))
    ids = [flash(bundles[v], tmp_path / "dev").installed["id"] for v in ("v1", "v2", "v3")]
    assert [v.id for v in t.versions()] == ids[1:]
    assert t.rollback()["installed"]["id"] == ids[1]
    with pytest.raises(OperationError, match=r"no longer kept \(keep_versions=2"):
        t.rollback()
    assert _running(t, mlps) == "v2"


def test_flashing_the_current_bundle_again_changes_nothing(tmp_path, bundles):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    before = tree(tmp_path / "dev")
    again = flash(bundles["v1"], t.directory)
    assert again.already_current and "nothing changed" in str(again)
    assert tree(tmp_path / "dev") == before
    # ...but an older bundle flashed again becomes a new version (and rollback still has a chain, no cycle).
    flash(bundles["v2"], t.directory)
    third = flash(bundles["v1"], t.directory)
    assert third.installed["seq"] == 3 and [v.id for v in t.chain()][1] == third.previous["id"]


def _tamper(src, dst, member: str, flip_at: int = 200) -> None:
    with tarfile.open(src) as tin, tarfile.open(dst, "w", format=tarfile.PAX_FORMAT) as tout:
        for m in tin:
            data = tin.extractfile(m).read()
            if m.name == member:
                data = bytearray(data)
                data[min(flip_at, len(data) - 1)] ^= 0xFF
                data = bytes(data)
            tout.addfile(m, io.BytesIO(data))


def test_tampered_bundle_is_rejected_before_anything_is_copied(tmp_path, bundles, mlps):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    before = tree(tmp_path / "dev")
    bad = tmp_path / "tampered.edgebundle"
    _tamper(bundles["v2"], bad, "model.onnx")
    with pytest.raises(IntegrityError, match="sha256"):
        flash(bad, t.directory)
    (tmp_path / "truncated.edgebundle").write_bytes(bundles["v2"].read_bytes()[:3000])
    with pytest.raises(BundleError):
        flash(tmp_path / "truncated.edgebundle", t.directory)
    assert tree(tmp_path / "dev") == before
    assert _running(t, mlps) == "v1"


def test_signature_required_by_the_target(tmp_path, bundles, signed_bundles, keys, mlps):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(require_signature=True, trusted_keys=[keys["trusted_hex"]]))
    before = tree(tmp_path / "dev")
    with pytest.raises(SignatureError, match="requires bundles signed.*unsigned"):
        flash(bundles["v1"], tmp_path / "dev")
    with pytest.raises(SignatureError, match="does not verify"):
        flash(signed_bundles["stranger"], t.directory)
    tampered = tmp_path / "tampered-signed.edgebundle"
    _tamper(signed_bundles["trusted"], tampered, "manifest.json", flip_at=40)
    with pytest.raises(BundleError):  # the signature covers the manifest, which covers every file
        flash(tampered, t.directory)
    assert tree(tmp_path / "dev") == before
    report = flash(signed_bundles["trusted"], t.directory)
    assert report.installed["signed_by"] and "signature verified" in report.signature
    assert _running(t, mlps) == "v2"


def test_a_target_without_signature_policy_still_honours_a_local_trusted_key(tmp_path, bundles, signed_bundles, keys):
    t = Target(tmp_path / "dev")
    with pytest.raises(SignatureError):
        flash(bundles["v1"], tmp_path / "dev", trusted_keys=[keys["trusted_hex"]])
    assert t.current() is None
    assert flash(signed_bundles["trusted"], tmp_path / "dev", trusted_keys=[keys["trusted_hex"]]).installed["signed_by"]


def test_full_disk_while_copying_leaves_the_previous_model(tmp_path, bundles, mlps, monkeypatch):
    """ENOSPC from the file system halfway through the bundle (a real os.write refusing, in-process)."""
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    staging = os.path.join(t.directory, ".staging")
    real_write = os.write
    budget = {"bytes": 1000}

    def write(fd, data):
        try:
            path = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            path = ""
        if path.startswith(staging):
            if budget["bytes"] <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            data = bytes(data)[: budget["bytes"]]
            budget["bytes"] -= len(data)
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", write)
    with pytest.raises(OperationError, match=r"no space left on the device while writing the bundle.*installed version 0001-\S+ is unchanged"):
        flash(bundles["v2"], t.directory)
    monkeypatch.setattr(os, "write", real_write)
    assert os.listdir(staging) == [] and [v.id for v in t.versions()] == [t.current_id()]
    assert _running(t, mlps) == "v1"
    assert flash(bundles["v2"], t.directory).installed["seq"] == 2
    assert _running(t, mlps) == "v2"


def test_a_short_or_long_stream_is_refused(tmp_path, bundles, mlps):
    import hashlib

    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    data = bundles["v2"].read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    with pytest.raises(IntegrityError, match="received 100 bytes, expected .*cut short"):
        t.install(io.BytesIO(data[:100]), len(data), sha, {})
    with pytest.raises(IntegrityError, match="received more than"):
        t.install(io.BytesIO(data + b"x"), len(data), sha, {})
    assert _running(t, mlps) == "v1" and len(t.versions()) == 1


def test_too_little_free_space_is_reported_before_writing(tmp_path, bundles, monkeypatch):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    monkeypatch.setattr(target_module, "_free_bytes", lambda path: 4096)
    with pytest.raises(OperationError, match=r"not enough space for the bundle \(\d+ bytes needed, 4096 free\).*unchanged"):
        flash(bundles["v2"], t.directory)
    assert len(t.versions()) == 1


def test_permission_denied_is_explained(tmp_path, bundles, monkeypatch):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    real_mkdir = os.mkdir

    def mkdir(path, *a, **k):  # what a directory owned by another user answers
        if str(path).startswith(os.path.join(t.directory, ".staging") + os.sep):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    with pytest.raises(OperationError, match=r"permission denied while writing .* as \S+ \(uid \d+\).*chown"):
        flash(bundles["v2"], t.directory)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_directory_for_real(tmp_path, bundles):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        with pytest.raises(OperationError, match="permission denied"):
            flash(bundles["v1"], d / "dev")
    finally:
        d.chmod(0o700)


def test_a_second_flash_waits_its_turn(tmp_path, bundles):
    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    holder = Target(t.directory)
    holder._lock()
    try:
        with pytest.raises(OperationError, match=r"another edge flash is installing here \(pid \d+"):
            flash(bundles["v2"], t.directory)
        assert t.current().version == "1.0.0" and len(t.versions()) == 1  # the refused flash changed nothing
    finally:
        holder._unlock()
    second = flash(bundles["v2"], t.directory)
    assert t.current_id() == second.installed["id"] and t.current().version == "2.0.0"
    assert second.previous["version"] == "1.0.0"


def test_a_dangling_current_link_is_repaired_by_the_next_flash(tmp_path, bundles, mlps):
    import shutil

    t = Target(tmp_path / "dev")
    flash(bundles["v1"], tmp_path / "dev")
    shutil.rmtree(t.current().path)  # someone deleted the version by hand
    with pytest.raises(OperationError, match="missing"):
        t.current()
    report = flash(bundles["v2"], t.directory)
    assert report.previous is None and _running(t, mlps) == "v2"


def test_bad_target_configuration_is_refused_with_the_field(tmp_path, bundles):
    d = tmp_path / "dev"
    d.mkdir()
    (d / "edge-target.json").write_text(json.dumps({"require_signature": "yes", "keep_versions": 0, "trusted_keys": ["abc"]}))
    with pytest.raises(EdgeValueError, match=r"require_signature: expected true or false.*trusted_keys.*keep_versions"):
        flash(bundles["v1"], d)
    (d / "edge-target.json").write_text(json.dumps({"require_signature": True, "trusted_keys": []}))
    with pytest.raises(EdgeValueError, match="nothing could ever be installed"):
        flash(bundles["v1"], d)


def test_the_edge_flash_command(tmp_path, bundles, signed_bundles, keys, capsys):
    d = tmp_path / "dev"
    key_file = tmp_path / "lab.pub"
    key_file.write_text(keys["trusted_hex"] + "\n")
    assert main(["flash", "--init", "--target", str(d), "--require-signature", "--trusted-key", str(key_file), "--keep", "4"]) == 0
    assert json.loads((d / "edge-target.json").read_text()) == {
        "require_signature": True, "trusted_keys": [keys["trusted_hex"]], "keep_versions": 4}
    assert main(["flash", str(bundles["v1"]), "--target", str(d)]) == 1
    assert "requires bundles signed" in capsys.readouterr().err
    assert main(["flash", str(signed_bundles["trusted"]), "--target", str(d), "--dry-run"]) == 0
    assert "dry run: nothing copied" in capsys.readouterr().out and not (d / "current").exists()
    assert main(["flash", str(signed_bundles["trusted"]), "--target", str(d), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["installed"]["id"].startswith("0001-") and report["installed"]["signed_by"]
    assert main(["flash", "--list", "--target", str(d)]) == 0
    assert f"* {report['installed']['id']}" in capsys.readouterr().out
    assert main(["flash", "--rollback", "--target", str(d)]) == 1
    assert "no earlier one" in capsys.readouterr().err
    assert main(["flash", "--rollback", str(bundles["v1"]), "--target", str(d)]) == 1
    assert main(["flash", "--target", str(d)]) == 1
    assert "expected a bundle" in capsys.readouterr().err


def test_target_strings():
    from pathlib import Path

    from edge.deploy.remote import parse_target

    assert parse_target("pi@robot.local").directory == "edge-models"
    spec = parse_target("ssh://pi@robot:2222/opt/models")
    assert (spec.user, spec.host, spec.port, spec.directory) == ("pi", "robot", 2222, "/opt/models")
    assert parse_target("pi@[fe80::1]:m").copy_host == "pi@[fe80::1]"
    # By scp's rule these are directories; being new, they are accepted only where one may be made (--init).
    assert isinstance(parse_target("./models:old", create=True), Path)
    assert isinstance(parse_target("/srv/m", create=True), Path)
