"""The README's commands name what ships (issue 13 item 14): every bundle path it gives exists, no
placeholder bundle, and the apps' table is headed for the apps it lists."""

from __future__ import annotations

import re
from pathlib import Path

from edge.cli.run_cmd import APPS

REPO = Path(__file__).resolve().parents[2]


def _readme() -> str:
    return (REPO / "README.md").read_text(encoding="utf-8")


def test_every_bundle_the_readme_names_is_shipped():
    named = set(re.findall(r"(?<![\w/.-])models/[\w.-]+\.edgebundle", _readme()))
    assert named, "the README names no shipped bundle"
    missing = sorted(path for path in named if not (REPO / path).is_file())
    assert not missing, f"README names bundles that are not in models/: {missing}"


def test_no_command_in_the_readme_uses_a_placeholder_bundle():
    commands = [line for line in _readme().splitlines() if line.startswith("edge ")]
    assert not [line for line in commands if re.search(r"(?<![\w/])\w\.edgebundle", line)]


def test_the_apps_table_heading_counts_the_apps_it_lists():
    text = _readme()
    rows = re.findall(r"^\| `([\w-]+)` \|", text, re.M)
    assert sorted(set(rows) & set(APPS)) == sorted(APPS)
    assert "six apps" in text and "## The five systems\n" not in text
