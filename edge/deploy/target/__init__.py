"""The install on a device: versioned bundles, an atomically switched ``current`` link, rollback, keep-N.

This is the one implementation of the install; ``edge flash`` uses it in-process for a local target
directory and runs *this same package* on a remote target over ssh (its module sources, sent as the
program of ``python3 -c`` and imported there from memory as the package ``edge_target_agent``: see
:func:`edge.deploy.remote.agent_program`), so a robot needs only Python 3.7+ and sshd to receive a model.
That is why the package uses the standard library only (and edge's error classes when edge is
importable), and why its modules import each other relatively.

Modules: :mod:`~edge.deploy.target.base` (names, error roles, the test hook, durable writes),
:mod:`~edge.deploy.target.config` (``edge-target.json``), :mod:`~edge.deploy.target.versions` (one
installed version), :mod:`~edge.deploy.target.directory` (reading the directory, the lock, the sweep, the
switch of ``current``), :mod:`~edge.deploy.target.install` (:class:`Target`: install, prune, rollback) and
:mod:`~edge.deploy.target.agent` (the command line run on the robot).

Layout of a target directory (``DIR``, e.g. ``/home/pi/edge-models``)::

    DIR/edge-target.json     trust and retention, e.g.
                             {"require_signature": true, "trusted_keys": ["<64 hex>"], "keep_versions": 3}
    DIR/versions/0007-roll_sideslip-1.2.0-3f9a0c1b2d4e/
        bundle.edgebundle    the bundle, byte for byte as edge flash verified it (sha256 checked on arrival)
        install.json         id, seq, model name/version, sha256, size, previous id, signer, when, from where
    DIR/current -> versions/0007-...   the installed version: a relative symlink replaced by rename(2)
    DIR/.staging/            installs being written (left only by an interruption; removed by the next one)
    DIR/.uploads/            bundles copied by rsync/scp, waiting for ``install --upload``
    DIR/.lock                flock(2)-ed while an install or rollback runs (released by the kernel on kill)

An install writes the bundle and its install.json into a fresh directory under ``.staging``, fsyncs
both and the directory, renames it into ``versions/`` (fsync), creates ``.current-<id>.tmp`` pointing
at it and renames that over ``current`` (fsync of DIR). Until that last rename, ``current`` still names
the previous, complete version; after it, the new one, already on disk in full. So a kill, a power cut
or a full disk at any moment leaves a working install, and debris is swept by the next run.
``install.json`` records the version it replaced: ``rollback`` follows that link back one step, and
pruning keeps the current version and its ``keep_versions - 1`` predecessors. Sequence numbers make
every install a new directory, so re-flashing an older bundle never creates a cycle.

Test hook: with ``EDGE_FLASH_TEST_PAUSE_AT=<stage>`` in the environment a run stops at that stage
(writing the stage name to ``EDGE_FLASH_TEST_PAUSE_FILE``) until it is killed; the stages are
``locked, copying, staged, versioned, linked, switched``.

Example::

    target = Target("/home/pi/edge-models")
    with open("roll.edgebundle", "rb") as fh:
        result = target.install(fh, size_bytes, sha256_hex, {"name": "roll", "version": "1.2.0"})
    target.current_bundle_path()     # DIR/current/bundle.edgebundle
    target.rollback()                # back to the version it replaced
"""

from __future__ import annotations

from .agent import agent_main
from .base import (
    BUNDLE_FILE,
    CHUNK_BYTES,
    CONFIG_NAME,
    CURRENT_LINK,
    DEFAULT_KEEP_VERSIONS,
    INSTALL_FILE,
    LOCK_NAME,
    PAUSE_ENV,
    PAUSE_FILE_ENV,
    STAGES,
    STAGING_DIR,
    UPLOAD_MAX_AGE_S,
    UPLOADS_DIR,
    VERSIONS_DIR,
    checkpoint,
    stream_drain,
)
from .config import TargetConfig
from .install import Target
from .versions import InstalledVersion

__all__ = [
    "BUNDLE_FILE", "CHUNK_BYTES", "CONFIG_NAME", "CURRENT_LINK", "DEFAULT_KEEP_VERSIONS", "INSTALL_FILE", "LOCK_NAME",
    "PAUSE_ENV", "PAUSE_FILE_ENV", "STAGES", "STAGING_DIR", "UPLOAD_MAX_AGE_S", "UPLOADS_DIR", "VERSIONS_DIR",
    "InstalledVersion", "Target", "TargetConfig", "agent_main", "checkpoint", "stream_drain",
]
