"""python-can's own back-to-back suite (``test/back2back_test.py`` of the installed python-can) run
against the HIL's ``edge_sim`` interface, so the virtual bus behaves as python-can's peers expect.

The suite is python-can's code, not this project's: ``make setup`` / ``make test`` fetch it from
python-can's source distribution into the git-ignored ``.cache/peer-tests/`` (``.ci/fetch_peer_tests.sh``;
``EDGE_PEER_TESTS_DIR`` moves it). Without it this module skips and says how to fetch it.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
import sys
import tempfile
from unittest import mock

import can
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PEER_DIR = os.environ.get("EDGE_PEER_TESTS_DIR") or os.path.join(REPO, ".cache", "peer-tests")
SUITE_DIR = os.path.join(PEER_DIR, f"python-can-{can.__version__}", "test")
_PACKAGE = "_python_can_peer_tests"  # python-can's tests are the package "test", which the stdlib also has


def _load_suite():
    """python-can's ``test.back2back_test`` imported under a private package name (it imports its
    sibling ``.config``), or None when it was not fetched."""
    if not os.path.isfile(os.path.join(SUITE_DIR, "back2back_test.py")):
        return None
    if _PACKAGE not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            _PACKAGE, os.path.join(SUITE_DIR, "__init__.py"), submodule_search_locations=[SUITE_DIR]
        )
        package = importlib.util.module_from_spec(spec)
        sys.modules[_PACKAGE] = package
        spec.loader.exec_module(package)
    return importlib.import_module(f"{_PACKAGE}.back2back_test")


back2back = _load_suite()
if back2back is None:
    pytest.skip(
        f"python-can {can.__version__}'s back-to-back suite is not fetched (expected it in {SUITE_DIR}); "
        "fetch it with `make setup` or `.ci/fetch_peer_tests.sh .venv/bin/python` (needs the package index)",
        allow_module_level=True,
    )


class TestEdgeSimBackToBack(back2back.Back2BackTestCase):
    """Every test of python-can's suite, with both buses on ``edge_sim`` in a private directory (so
    parallel runs on one machine never hear each other)."""

    INTERFACE_1 = INTERFACE_2 = "edge_sim"
    CHANNEL_1 = CHANNEL_2 = "peer"

    @classmethod
    def setUpClass(cls):
        super().setUpClass()
        cls._root = tempfile.mkdtemp(prefix="es", dir="/tmp")  # short: a socket path must fit in 107 bytes
        cls._env = mock.patch.dict(os.environ, {"EDGE_SIM_CAN_DIR": cls._root})
        cls._env.start()

    @classmethod
    def tearDownClass(cls):
        cls._env.stop()
        shutil.rmtree(cls._root, ignore_errors=True)
        super().tearDownClass()
