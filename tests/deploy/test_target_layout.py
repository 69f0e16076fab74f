"""The target directory's details, each read back from the disk: version ids, the sweep of debris, the
durable writes under short writes, free space, the listing of versions, the config file, the lock's
holder, and the errors a broken layout gives. The install does not parse bundles, so plain bytes stand
in for one here (the flasher verified the bundle before; tests/deploy/test_flash_local.py runs real ones)."""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import socket
import sys
import time

import pytest

from edge.deploy.target import (
    PAUSE_ENV,
    PAUSE_FILE_ENV,
    UPLOAD_MAX_AGE_S,
    InstalledVersion,
    Target,
    TargetConfig,
    checkpoint,
)
from edge.deploy.target import base as target_base
from edge.deploy.target import install as target_install
from edge.errors import EdgeValueError, IntegrityError, OperationError


def _install(t: Target, data: bytes, **meta) -> dict:
    return t.install(io.BytesIO(data), len(data), hashlib.sha256(data).hexdigest(), meta)


def _payload(tag: str, size: int = 5000) -> bytes:
    return (tag.encode() * size)[:size]


# ---- version ids and what install.json records ----------------------------------------------------------

def test_a_version_id_is_seq_name_version_and_hash_with_unsafe_characters_replaced(tmp_path):
    t = Target(tmp_path / "dev")
    data = _payload("a")
    sha = hashlib.sha256(data).hexdigest()
    out = _install(t, data, name="../My Model/ü", version="1.0 beta;rm", signed_by="k1", source="lab", installed_by="ci")
    assert out["installed"]["id"] == f"0001-My_Model-1.0_beta_rm-{sha[:12]}"  # then stripped of ._-
    text = (tmp_path / "dev" / "versions" / out["installed"]["id"] / "install.json").read_text()
    info = json.loads(text)
    assert text == json.dumps(info, indent=2) + "\n"  # read by people on the robot: indented, a final newline
    assert (info["seq"], info["name"], info["version"], info["sha256"], info["size_bytes"]) == (
        1, "../My Model/ü", "1.0 beta;rm", sha, len(data))
    assert (info["previous"], info["signed_by"], info["source"], info["installed_by"]) == (None, "k1", "lab", "ci")
    assert time.strptime(info["installed_at"][:19], "%Y-%m-%dT%H:%M:%S")


def test_names_are_cut_to_40_and_versions_to_24_characters_and_empty_ones_become_model(tmp_path):
    t = Target(tmp_path / "dev")
    out = _install(t, _payload("b"), name="n" * 60, version="v" * 30)
    assert out["installed"]["id"].split("-")[1:3] == ["n" * 40, "v" * 24]
    out = _install(t, _payload("c"), name="._-", version="")
    assert out["installed"]["id"].split("-")[1:3] == ["model", "model"]
    out = _install(t, _payload("d"))  # no meta at all
    assert out["installed"]["id"].split("-")[:3] == ["0003", "model", "0"]
    assert "uid" in out["installed"]["installed_by"] and out["installed"]["previous"] == out["previous"]["id"]


def test_sequence_numbers_follow_the_highest_version_on_disk(tmp_path):
    t = Target(tmp_path / "dev")
    _install(t, _payload("a"))
    os.mkdir(tmp_path / "dev" / "versions" / "0041-by-hand")
    os.mkdir(tmp_path / "dev" / "versions" / "notes")  # not a version id: ignored
    out = _install(t, _payload("b"))
    assert out["installed"]["seq"] == 42 and out["installed"]["id"].startswith("0042-")


def test_the_install_result_reports_previous_pruned_and_warnings(tmp_path):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=1))
    first = _install(t, _payload("a"))
    second = _install(t, _payload("b"))
    assert second["previous"]["id"] == first["installed"]["id"] and second["pruned"] == [first["installed"]["id"]]
    assert second["already_current"] is False and second["warnings"] == [] and second["directory"] == t.directory
    assert [v.id for v in t.versions()] == [second["installed"]["id"]]


def test_keep_versions_one_keeps_only_the_current_version(tmp_path):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=1))
    ids = [_install(t, _payload(tag))["installed"]["id"] for tag in "abc"]
    assert [v.id for v in t.versions()] == ids[-1:]


def test_a_failed_prune_is_a_warning_and_the_install_stands(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=1))
    _install(t, _payload("a"))

    def refuse(self):
        raise PermissionError(errno.EACCES, "pruning refused")

    monkeypatch.setattr(Target, "_prune", refuse)
    out = _install(t, _payload("b"))
    assert out["pruned"] == [] and len(out["warnings"]) == 1
    assert out["warnings"][0].startswith("could not remove old versions: ") and "pruning refused" in out["warnings"][0]
    assert t.current_id() == out["installed"]["id"] and len(t.versions()) == 2


def test_an_old_version_that_cannot_be_removed_is_not_reported_pruned_but_warned_and_kept(tmp_path, monkeypatch):
    """Before: rmtree(ignore_errors=True) reported a version pruned although its files stayed on the disk."""
    import shutil

    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=1))
    first = _install(t, _payload("a"))["installed"]
    real_rmtree = shutil.rmtree

    def rmtree(path, *args, **kwargs):
        if os.path.basename(str(path)) == first["id"]:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(shutil, "rmtree", rmtree)
    out = _install(t, _payload("b"))
    assert out["pruned"] == [] and len(out["warnings"]) == 1
    assert out["warnings"][0].startswith(f"could not remove old version {first['id']} (")
    assert [v.id for v in t.versions()] == [first["id"], out["installed"]["id"]]
    assert t.current_id() == out["installed"]["id"]
    monkeypatch.undo()
    third = _install(t, _payload("c"))  # the next install removes both older versions
    assert sorted(third["pruned"]) == sorted([first["id"], out["installed"]["id"]]) and third["warnings"] == []


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names descriptors through /proc")
def test_a_full_disk_while_writing_install_json_says_so_and_keeps_the_version(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    first = _install(t, _payload("a"))["installed"]
    real_write = os.write

    def write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("install.json"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", write)
    with pytest.raises(OperationError, match=f"while writing install.json .*version {first['id']} is unchanged"):
        _install(t, _payload("b"))
    monkeypatch.undo()
    assert t.current_id() == first["id"] and [v.id for v in t.versions()] == [first["id"]]
    assert os.listdir(os.path.join(t.directory, ".staging")) == []


@pytest.mark.parametrize("call, step", [("rename", "moving the staged version into versions failed"),
                                        ("replace", "switching the current link failed")],
                         ids=["move_into_versions", "switch_current"])
def test_a_failed_install_step_says_which_and_keeps_the_version_without_debris(tmp_path, monkeypatch, call, step):
    t = Target(tmp_path / "dev")
    first = _install(t, _payload("a"))["installed"]

    def fail(src, dst):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(os, call, fail)
    with pytest.raises(OperationError, match=step):
        _install(t, _payload("b"))
    monkeypatch.undo()
    assert t.current_id() == first["id"] and [v.id for v in t.versions()] == [first["id"]]
    assert os.listdir(os.path.join(t.directory, ".staging")) == []
    assert not [n for n in os.listdir(t.directory) if n.endswith(".tmp")]


def test_the_same_bundle_again_is_drained_and_reported_as_already_current(tmp_path):
    t = Target(tmp_path / "dev")
    data = _payload("a", 3 * 1024 * 1024)  # over one chunk: the whole stream must be read
    first = _install(t, data)
    stream = io.BytesIO(data)
    again = t.install(stream, len(data), hashlib.sha256(data).hexdigest(), {})
    assert again["already_current"] is True and again["installed"]["id"] == first["installed"]["id"]
    assert again["previous"] is None and again["pruned"] == [] and stream.read() == b""
    assert again["swept"] == [] and again["warnings"] == [] and again["directory"] == t.directory


@pytest.mark.parametrize("sha, size", [("A" * 64, 10), ("0" * 63, 10), ("0" * 64, 0), ("0" * 64, True),
                                       ("0" * 64, 10.0), ("0" * 64, -1)])
def test_a_bad_announced_hash_or_size_is_refused_before_anything_is_made(tmp_path, sha, size):
    t = Target(tmp_path / "dev")
    with pytest.raises(EdgeValueError):
        t.install(io.BytesIO(b"x" * 10), size, sha, {})
    assert not os.path.exists(t.directory)


def test_a_big_bundle_arrives_whole_across_chunks(tmp_path):
    t = Target(tmp_path / "dev")
    data = os.urandom(2 * 1024 * 1024 + 12345)  # two full chunks, a split halfway and a tail
    out = _install(t, data)
    with open(os.path.join(out["installed"]["path"], "bundle.edgebundle"), "rb") as fh:
        assert fh.read() == data
    t.current().check_bundle()


def test_short_writes_are_continued_until_every_byte_is_on_disk(tmp_path, monkeypatch):
    """os.write may write less than it was given (a signal, a pipe, a full quota): the rest must follow."""
    t = Target(tmp_path / "dev")
    real_write = os.write

    def short_write(fd, data):
        return real_write(fd, bytes(data)[:777])

    monkeypatch.setattr(os, "write", short_write)
    data = os.urandom(20000)
    out = _install(t, data, name="short")
    t.write_config(TargetConfig(keep_versions=2))
    monkeypatch.setattr(os, "write", real_write)
    with open(os.path.join(out["installed"]["path"], "bundle.edgebundle"), "rb") as fh:
        assert fh.read() == data
    assert t.current().name == "short" and t.config().keep_versions == 2


# ---- the sweep of debris -----------------------------------------------------------------------------------

def test_the_next_install_sweeps_staging_links_and_stale_uploads_only(tmp_path):
    t = Target(tmp_path / "dev")
    _install(t, _payload("a"))
    d = tmp_path / "dev"
    (d / ".staging" / "0002-half").mkdir()
    (d / ".staging" / "0002-half" / "bundle.edgebundle").write_bytes(b"half")
    (d / ".current-0002-half.tmp").symlink_to("versions/0002-half")
    (d / ".current-keep").write_text("not debris: no .tmp")
    (d / "keep.tmp").write_text("not debris: no .current- prefix")
    old, fresh = d / ".uploads" / "old.edgebundle", d / ".uploads" / "fresh.edgebundle"
    old.write_bytes(b"x")
    fresh.write_bytes(b"y")
    stale_s = time.time() - UPLOAD_MAX_AGE_S - 60
    os.utime(old, (stale_s, stale_s))
    nearly_s = time.time() - UPLOAD_MAX_AGE_S + 600
    os.utime(fresh, (nearly_s, nearly_s))
    out = _install(t, _payload("b"))
    assert sorted(out["swept"]) == [".current-0002-half.tmp", os.path.join(".staging", "0002-half"),
                                    os.path.join(".uploads", "old.edgebundle")]
    assert os.listdir(d / ".staging") == [] and os.listdir(d / ".uploads") == ["fresh.edgebundle"]
    assert (d / ".current-keep").exists() and (d / "keep.tmp").exists()
    assert not os.path.lexists(d / ".current-0002-half.tmp")


def test_a_stale_temporary_link_of_the_same_version_is_replaced(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    first = _install(t, _payload("a"))
    second = _install(t, _payload("b"))
    tmp = tmp_path / "dev" / f".current-{first['installed']['id']}.tmp"
    monkeypatch.setattr(Target, "_sweep", lambda self: [])  # as if a kill left it after this run's sweep
    tmp.symlink_to("versions/elsewhere")
    assert t.rollback()["installed"]["id"] == first["installed"]["id"]
    assert os.readlink(t.current_link) == os.path.join("versions", first["installed"]["id"])
    assert not os.path.lexists(tmp) and second["installed"]["id"] != t.current_id()


# ---- uploads ---------------------------------------------------------------------------------------

def test_an_upload_is_installed_under_its_hash_and_then_removed(tmp_path):
    t = Target(tmp_path / "dev")
    t._ensure_dirs()
    data = _payload("u")
    sha = hashlib.sha256(data).hexdigest()
    upload = tmp_path / "dev" / ".uploads" / f"{sha}.edgebundle"
    upload.write_bytes(data)
    out = t.install_upload(upload.name, {"name": "up"})  # the hash is the upload's name
    assert out["installed"]["sha256"] == sha and out["installed"]["name"] == "up" and not upload.exists()
    upload.write_bytes(data + b"!")
    with pytest.raises(IntegrityError):  # an explicit hash wins over the name
        t.install_upload(upload.name, {}, sha256=hashlib.sha256(b"announced").hexdigest())
    assert upload.exists()  # refused: kept for a look, swept after a day


@pytest.mark.parametrize("name", ["../x", "a/b", ".hidden", "."])
def test_an_upload_name_must_be_a_plain_file_name(tmp_path, name):
    with pytest.raises(EdgeValueError):
        Target(tmp_path / "dev").install_upload(name, {})


def test_a_missing_upload_is_an_operation_error(tmp_path):
    t = Target(tmp_path / "dev")
    t._ensure_dirs()
    with pytest.raises(OperationError, match="did not complete"):
        t.install_upload("0" * 64 + ".edgebundle", {})


# ---- reading the directory -----------------------------------------------------------------------------

def test_versions_lists_complete_versions_by_sequence_number(tmp_path):
    t = Target(tmp_path / "dev")
    ids = [_install(t, _payload(tag))["installed"]["id"] for tag in "abc"]
    assert [v.id for v in t.versions()] == ids
    versions = tmp_path / "dev" / "versions"
    info_path = versions / ids[0] / "install.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "seq": 99}))  # install.json's seq orders them, not the name
    (versions / "0005-incomplete").mkdir()  # no install.json
    (versions / "0006-garbled").mkdir()
    (versions / "0006-garbled" / "install.json").write_text("{not json")
    assert [v.id for v in t.versions()] == [ids[1], ids[2], ids[0]]
    assert t.version("0005-incomplete") is None and t.version("0006-garbled") is None
    assert t.version(ids[1]).seq == 2


def test_the_chain_follows_previous_and_stops_at_a_cycle(tmp_path):
    t = Target(tmp_path / "dev")
    ids = [_install(t, _payload(tag))["installed"]["id"] for tag in "ab"]
    assert [v.id for v in t.chain()] == ids[::-1]
    first = tmp_path / "dev" / "versions" / ids[0] / "install.json"
    info = json.loads(first.read_text())
    info["previous"] = ids[1]  # edited by hand into a loop
    first.write_text(json.dumps(info))
    assert [v.id for v in t.chain()] == ids[::-1]
    assert [v.id for v in t.chain(t.version(ids[0]))] == ids


def test_the_current_link_read_back(tmp_path):
    t = Target(tmp_path / "dev")
    assert t.current_id() is None and t.current() is None and t.current_bundle_path() is None
    out = _install(t, _payload("a"))
    vid = out["installed"]["id"]
    assert t.current_id() == vid and t.current().id == vid
    assert t.current_bundle_path() == os.path.join(t.directory, "versions", vid, "bundle.edgebundle")
    os.unlink(t.current_link)
    os.symlink(f"versions/{vid}/", t.current_link)  # a trailing slash, as `ln -s` by hand may leave
    assert t.current_id() == vid


def test_a_current_that_is_a_file_or_a_directory_is_refused_with_what_to_do(tmp_path):
    t = Target(tmp_path / "dev")
    _install(t, _payload("a"))
    os.unlink(t.current_link)
    with open(t.current_link, "w") as fh:
        fh.write("by hand")
    with pytest.raises(OperationError, match="not a symlink"):
        t.current_id()
    os.unlink(t.current_link)
    os.mkdir(t.current_link)
    with pytest.raises(OperationError, match="real directory"):
        _install(t, _payload("b"))
    assert os.path.isdir(t.current_link) and not os.path.islink(t.current_link)
    assert not [n for n in os.listdir(t.directory) if n.endswith(".tmp")]
    assert len(t.versions()) == 1  # the version that could not be switched to is removed again


def test_status_says_what_a_flasher_needs(tmp_path):
    t = Target(tmp_path / "dev")
    status = t.status()
    assert status["exists"] is False and status["current"] is None and status["current_problem"] is None
    assert status["free_bytes"] == _free(tmp_path)  # of the parent, the directory does not exist yet
    assert status["python"] == sys.version.split()[0] and status["host"] == socket.gethostname()
    assert "uid %d" % os.geteuid() in status["user"]
    out = _install(t, _payload("a"))
    status = t.status()
    assert status["exists"] is True and status["current"]["id"] == out["installed"]["id"]
    assert status["free_bytes"] == _free(tmp_path / "dev") and status["has_config"] is False
    import shutil

    shutil.rmtree(out["installed"]["path"])
    status = t.status()
    assert status["current"] is None and "missing" in status["current_problem"]


def test_status_asks_for_the_free_space_where_the_bundle_would_go(tmp_path, monkeypatch):
    """The target's own file system once it exists (it may be a mount), its parent's before."""
    from edge.deploy.target import directory as directory_module

    asked = []
    monkeypatch.setattr(directory_module, "_free_bytes", lambda path: asked.append(path) or 77)
    t = Target(tmp_path / "dev")
    assert t.status()["free_bytes"] == 77 and t.status()["directory"] == str(tmp_path / "dev")
    t._ensure_dirs()
    t.status()
    assert asked == [str(tmp_path), str(tmp_path), str(tmp_path / "dev")]


def _free(path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def test_free_space_is_unknown_when_the_file_system_cannot_say(tmp_path, monkeypatch):
    def statvfs(path):
        raise OSError(errno.ENOSYS, "no statvfs here")

    monkeypatch.setattr(os, "statvfs", statvfs)
    assert Target(tmp_path / "dev").status()["free_bytes"] is None
    _install(Target(tmp_path / "dev"), _payload("a"))  # unknown space does not block an install


def test_the_space_check_wants_the_bundle_plus_64_kib(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    data = _payload("a", 1000)
    monkeypatch.setattr(target_install, "_free_bytes", lambda path: 1000 + 64 * 1024 - 1)
    with pytest.raises(OperationError, match=r"\(66536 bytes needed, 66535 free\)"):
        _install(t, data)
    monkeypatch.setattr(target_install, "_free_bytes", lambda path: 1000 + 64 * 1024)
    first = _install(t, data)["installed"]
    assert first["size_bytes"] == 1000
    monkeypatch.setattr(target_install, "_free_bytes", lambda path: 0)
    with pytest.raises(OperationError, match=f"the installed version {first['id']} is unchanged"):
        _install(t, _payload("b", 1000))


def test_a_target_whose_parent_is_missing_is_not_created(tmp_path):
    t = Target(tmp_path / "no" / "dev")
    with pytest.raises(OperationError, match="parent directory does not exist"):
        _install(t, _payload("a"))
    assert not (tmp_path / "no").exists()


# ---- the lock --------------------------------------------------------------------------------------------

def test_the_lock_file_names_its_holder_and_is_reused(tmp_path):
    t = Target(tmp_path / "dev")
    t._lock()
    try:
        holder = (tmp_path / "dev" / ".lock").read_text()
        assert holder.startswith("pid %d on %s since " % (os.getpid(), socket.gethostname()))
        with pytest.raises(OperationError, match="pid %d on" % os.getpid()):
            Target(tmp_path / "dev")._lock()
    finally:
        t._unlock()
    t._unlock()  # a second unlock is harmless
    (tmp_path / "dev" / ".lock").write_text("pid 1 on a-host-with-a-much-longer-name-than-this-one since 1970\n" * 3)
    other = Target(tmp_path / "dev")
    other._lock()  # the existing lock file is opened again, its old holder lines replaced
    other._unlock()
    holder = (tmp_path / "dev" / ".lock").read_text()
    assert holder.count("pid ") == 1 and holder.startswith("pid %d on " % os.getpid())


# ---- the configuration --------------------------------------------------------------------------------

KEY = "ab" * 32


def test_the_config_file_round_trips_and_allows_a_comment(tmp_path):
    t = Target(tmp_path / "dev")
    assert t.config() == TargetConfig() and not t.has_config()
    t.write_config(TargetConfig(True, [" " + KEY.upper() + "\n"], 4))
    written = {"require_signature": True, "trusted_keys": [KEY], "keep_versions": 4}
    # Edited by hand on the robot: one key per line, sorted, a final newline.
    assert (tmp_path / "dev" / "edge-target.json").read_text() == json.dumps(written, indent=2, sort_keys=True) + "\n"
    assert t.has_config()
    assert t.config() == TargetConfig(True, [KEY], 4) and t.config() != TargetConfig(True, [KEY], 3)
    assert TargetConfig.from_dict({"comment": "lab robots", "keep_versions": 2}).keep_versions == 2
    assert TargetConfig() != {"require_signature": False, "trusted_keys": [], "keep_versions": 3}
    assert repr(TargetConfig()) == "TargetConfig(%r)" % ({"require_signature": False, "trusted_keys": [],
                                                          "keep_versions": 3},)
    assert not [n for n in os.listdir(tmp_path / "dev") if ".tmp" in n]


@pytest.mark.parametrize("data, field", [
    ([], "JSON object"),
    ({"keep": 3}, "unknown keys ['keep']"),
    ({"require_signature": 1}, "require_signature"),
    ({"trusted_keys": KEY}, "trusted_keys"),
    ({"trusted_keys": [KEY[:-1]]}, "trusted_keys"),
    ({"trusted_keys": [7]}, "trusted_keys"),
    ({"keep_versions": True}, "keep_versions"),
    ({"keep_versions": 2.0}, "keep_versions"),
    ({"keep_versions": 0}, "keep_versions"),
    ({"require_signature": True}, "nothing could ever be installed"),
])
def test_a_bad_config_names_the_field(data, field):
    with pytest.raises(EdgeValueError) as info:
        TargetConfig.from_dict(data, "cfg")
    assert field in str(info.value)


def test_good_configs_are_accepted():
    config = TargetConfig.from_dict({"require_signature": True, "trusted_keys": [" " + KEY.upper()], "keep_versions": 1})
    assert config.require_signature is True and config.trusted_keys == (KEY,) and config.keep_versions == 1
    assert TargetConfig.from_dict({}) == TargetConfig(False, (), 3)
    assert TargetConfig.from_dict({"require_signature": False, "trusted_keys": []}).require_signature is False


def test_a_config_file_that_is_not_json_is_refused(tmp_path):
    t = Target(tmp_path / "dev")
    t._ensure_dirs()
    (tmp_path / "dev" / "edge-target.json").write_text("{keep_versions: 3")
    with pytest.raises(EdgeValueError, match="not valid JSON"):
        t.config()
    os.unlink(tmp_path / "dev" / "edge-target.json")
    os.mkdir(tmp_path / "dev" / "edge-target.json")
    with pytest.raises(OperationError, match="reading"):
        t.config()


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="names descriptors through /proc")
def test_a_config_write_is_renamed_into_place_and_its_directory_fsynced(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    t._ensure_dirs()
    log = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        log.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        log.append(("replace", os.fspath(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    t.write_config(TargetConfig(keep_versions=2))
    path = os.path.join(t.directory, "edge-target.json")
    tmp = "%s.tmp-%d" % (path, os.getpid())
    assert log == [("fsync", tmp), ("replace", path), ("fsync", t.directory)]


def test_a_config_write_that_fails_leaves_no_temporary_file(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    t.write_config(TargetConfig(keep_versions=2))

    def replace(src, dst):
        raise OSError(errno.EIO, "replace failed")

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OperationError, match="writing edge-target.json"):
        t.write_config(TargetConfig(keep_versions=5))
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path / "dev")) == [".staging", ".uploads", "edge-target.json", "versions"]
    assert t.config().keep_versions == 2
    leftover = tmp_path / "dev" / ("edge-target.json.tmp-%d" % os.getpid())
    leftover.write_text("a killed write of this same process id")
    t.write_config(TargetConfig(keep_versions=6))
    assert t.config().keep_versions == 6 and not leftover.exists()


# ---- the stored versions --------------------------------------------------------------------------------

def test_check_bundle_refuses_a_shorter_or_longer_or_missing_bundle(tmp_path):
    t = Target(tmp_path / "dev")
    _install(t, _payload("a"))
    v = t.current()
    v.check_bundle()
    assert v.to_dict()["path"] == v.path and v.to_dict()["id"] == v.id and repr(v) == f"<InstalledVersion {v.id}>"
    with open(v.bundle_path, "ab") as fh:
        fh.write(b"")  # unchanged
    v.check_bundle()
    # The same bytes but install.json claims another size: the size alone must be checked too.
    claimed = InstalledVersion(v.path, {**v.info, "size_bytes": v.size_bytes + 1})
    with pytest.raises(IntegrityError, match="damaged"):
        claimed.check_bundle()
    os.unlink(v.bundle_path)
    with pytest.raises(IntegrityError, match="cannot read"):
        v.check_bundle()


def test_check_bundle_reads_the_stored_bundle_a_chunk_at_a_time(tmp_path, monkeypatch):
    """A rollback re-hashes a bundle of up to hundreds of MB on a small robot: in bounded pieces."""
    from edge.deploy.target import CHUNK_BYTES
    from edge.deploy.target import versions as versions_module

    t = Target(tmp_path / "dev")
    _install(t, os.urandom(2 * CHUNK_BYTES + 99))
    asked = []

    class Recording(io.FileIO):
        def read(self, size=-1):
            asked.append(size)
            return super().read(size)

    monkeypatch.setattr(versions_module, "open", lambda path, mode: Recording(path, "r"), raising=False)
    t.current().check_bundle()
    assert len(asked) == 4 and all(n == CHUNK_BYTES for n in asked)


# ---- rollback's refusals -------------------------------------------------------------------------------

def test_rollback_refuses_without_a_directory_or_an_install(tmp_path):
    with pytest.raises(OperationError, match="no such target directory"):
        Target(tmp_path / "none").rollback()
    assert not (tmp_path / "none").exists()
    t = Target(tmp_path / "dev")
    t._ensure_dirs()
    with pytest.raises(OperationError, match="nothing is installed"):
        t.rollback()
    t._lock()  # each refusal released the lock
    t._unlock()


def test_a_rollback_whose_switch_fails_says_so_and_keeps_the_current_version(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    _install(t, _payload("a"))
    second = _install(t, _payload("b"))

    def replace(src, dst):
        raise OSError(errno.EROFS, "read-only")

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OperationError, match=r"read-only \(switching the current link\)\. The installed version "
                                             + second["installed"]["id"]):
        t.rollback()
    monkeypatch.undo()
    assert t.current_id() == second["installed"]["id"]


# ---- OSErrors in words ------------------------------------------------------------------------------------

@pytest.mark.parametrize("code, words", [
    (errno.ENOSPC, "no space left on the device while copying"),
    (errno.EDQUOT, "no space left on the device while copying"),
    (errno.EACCES, "permission denied while copying"),
    (errno.EPERM, "permission denied while copying"),
    (errno.EROFS, "read-only (copying)"),
    (errno.EIO, "copying failed"),
])
def test_os_errors_are_explained_by_their_errno(tmp_path, code, words):
    t = Target(tmp_path / "dev")
    error = t._os_error(OSError(code, os.strerror(code)), "copying")
    assert isinstance(error, OperationError) and words in str(error) and "unchanged" not in str(error)
    kept = InstalledVersion(str(tmp_path), {"id": "0007-x"})
    assert "The installed version 0007-x is unchanged." in str(t._os_error(OSError(code, "x"), "copying", kept))


def test_each_os_error_message_says_what_to_do(tmp_path):
    t = Target(tmp_path / "dev")
    d = t.directory

    def message(code: int) -> str:
        return str(t._os_error(OSError(code, os.strerror(code)), "copying"))

    assert message(errno.ENOSPC).startswith(f"{d}: no space left on the device while copying (")
    assert message(errno.ENOSPC).endswith(" bytes free). Free space, or lower keep_versions in edge-target.json.")
    assert message(errno.EACCES).startswith(f"{d}: permission denied while copying (")
    assert message(errno.EACCES).endswith(f". Make the directory writable for this user (sudo chown -R <user> {d}) "
                                          "or choose a target directory the user owns.")
    assert message(errno.EROFS) == (f"{d}: the file system is read-only (copying). Remount it read-write or choose "
                                    "another directory.")
    assert message(errno.EIO) == f"{d}: copying failed: [Errno {errno.EIO}] {os.strerror(errno.EIO)}."


def test_the_no_space_message_gives_the_free_bytes(tmp_path, monkeypatch):
    t = Target(tmp_path / "dev")
    monkeypatch.setattr("edge.deploy.target.directory._free_bytes", lambda path: 1234)
    assert "(1234 bytes free)" in str(t._os_error(OSError(errno.ENOSPC, "full"), "copying"))
    monkeypatch.setattr("edge.deploy.target.directory._free_bytes", lambda path: None)
    assert "(? bytes free)" in str(t._os_error(OSError(errno.ENOSPC, "full"), "copying"))


def test_a_permission_error_names_the_file_and_the_user(tmp_path):
    t = Target(tmp_path / "dev")
    message = str(t._os_error(PermissionError(errno.EACCES, "denied", "/x/file"), "copying"))
    assert "(/x/file) as " in message and "uid %d" % os.geteuid() in message and "chown -R <user>" in message


def test_a_stream_is_drained_a_chunk_at_a_time(tmp_path):
    """Flashing the current bundle again reads the sender's stream to its end, in bounded pieces."""
    from edge.deploy.target import CHUNK_BYTES, stream_drain

    class Recording(io.BytesIO):
        asked: list = []

        def read(self, size=-1):
            self.asked.append(size)
            return super().read(size)

    stream = Recording(b"x" * (2 * CHUNK_BYTES + 5))
    stream_drain(stream)
    assert stream.read() == b"" and all(0 < n <= CHUNK_BYTES for n in stream.asked[:-1])


# ---- the test hook -------------------------------------------------------------------------------------

def test_the_checkpoint_does_nothing_unless_named(monkeypatch, tmp_path):
    monkeypatch.setenv(PAUSE_ENV, "staged")
    monkeypatch.setenv(PAUSE_FILE_ENV, str(tmp_path / "marker"))
    checkpoint("copying")  # another stage: returns at once
    assert not (tmp_path / "marker").exists()


def test_the_checkpoint_writes_its_marker_then_waits(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv(PAUSE_ENV, "staged")
    monkeypatch.setenv(PAUSE_FILE_ENV, str(tmp_path / "marker"))

    class Woken(Exception):
        pass

    def sleep(seconds):
        raise Woken(seconds)

    monkeypatch.setattr(target_base.time, "sleep", sleep)
    with pytest.raises(Woken):
        checkpoint("staged")
    assert (tmp_path / "marker").read_text() == "staged" and not (tmp_path / "marker.tmp").exists()
    assert "paused at stage 'staged'" in capsys.readouterr().err


class _CountingStream(io.BytesIO):
    """A stream that records the size of every read it is asked for."""

    def __init__(self, data: bytes):
        super().__init__(data)
        self.asked: list = []

    def read(self, size=-1):
        self.asked.append(size)
        return super().read(size)


@pytest.mark.parametrize("size", [5000, 2 * target_install.CHUNK_BYTES + 7])
def test_the_copying_checkpoint_fires_once_exactly_halfway_and_reads_stay_bounded(tmp_path, monkeypatch, size):
    """The "copying" hook (the kill tests pause there) is hit once, with exactly half the stream read; no read
    asks for more than a chunk, none for nothing, and the check for extra data reads one byte."""
    t, data = Target(tmp_path / "dev"), _payload("h", size)
    stream, seen = _CountingStream(data), []
    monkeypatch.setattr(target_install, "checkpoint", lambda stage: seen.append((stage, stream.tell())))
    t.install(stream, size, hashlib.sha256(data).hexdigest(), {})
    assert [pos for stage, pos in seen if stage == "copying"] == [size // 2]
    assert all(0 < n <= target_install.CHUNK_BYTES for n in stream.asked[:-1]) and stream.asked[-1] == 1
    assert sum(stream.asked[:-1]) == size


def test_extra_data_after_the_announced_size_is_refused_reading_one_byte_past_it(tmp_path):
    t, data = Target(tmp_path / "dev"), _payload("x")
    stream = _CountingStream(data + b"tail" * 100)
    with pytest.raises(IntegrityError) as refused:
        t.install(stream, len(data), hashlib.sha256(data).hexdigest(), {})
    assert f"received more than {len(data)} bytes" in str(refused.value)
    assert stream.tell() == len(data) + 1 and t.current_id() is None


def test_a_one_byte_stream_is_received_whole(tmp_path):
    """halfway is 0 for a 1-byte stream: the halfway stop must not become a read of nothing (a cut-short refusal)."""
    t = Target(tmp_path / "dev")
    out = _install(t, b"z")
    assert t.current_id() == out["installed"]["id"] and out["installed"]["size_bytes"] == 1
