"""The apps' defaults a first-time user gets (issue 13 item 23): ``edge run traction`` runs the
single-stage GRU, the variant that misses fewer events (models/README.md's held-out figures), and its
``--help`` says so and why."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from edge.bundle import read_bundle
from edge.cli import build_parser, main

REPO = Path(__file__).resolve().parents[2]


def test_edge_run_traction_defaults_to_the_single_stage_gru():
    from edge.apps.traction_detector import DEFAULT_BUNDLE
    from edge.apps.traction_features import CLASSES

    args = build_parser(["run", "traction"]).parse_args(["run", "traction"])
    assert args.bundle == DEFAULT_BUNDLE
    labels = read_bundle(REPO / DEFAULT_BUNDLE).manifest.outputs[0].class_labels
    assert tuple(labels) == CLASSES                     # six classes: one stage, no stage 1 / stage 2 pair


def test_edge_run_traction_help_says_why_the_default_is_the_single_stage(capsys):
    with pytest.raises(SystemExit):
        main(["run", "traction", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "single-stage" in help_text and "traction_stage1.edgebundle" in help_text
    assert "73 vs 168 false negatives" in help_text   # the held-out table's figures (models/README.md)


def test_the_default_traction_run_is_single_stage(tmp_path, can_root, monkeypatch, capsys):
    monkeypatch.chdir(REPO)                            # the default bundle is models/... from the repository
    monkeypatch.setenv("EDGE_SIM_CAN_DIR", can_root)
    assert main(["run", "traction", "--sim", "--scenario", "standstill", "--duration", "2.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["two_stage"] is False and summary["cycles"] == 50
    assert summary["metrics"]["events_detected"] == 1
    assert os.path.basename(summary["artifact"]).endswith(".tflite") or summary["backend"] == "onnx"
