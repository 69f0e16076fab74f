"""``edge info``'s parity section (issue 13 item 14): a table per artifact × output (rmse / max_abs per
column for regression, agreement / F1 for classification) with the kernel class it was measured on,
instead of a flat dump of over 100 keys; ``--json`` stays the raw manifest."""

from __future__ import annotations

import json
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.bundle import read_bundle
from edge.cli import main
from edge.runtime.info_cmd import format_manifest

MODELS = os.path.join(os.path.dirname(__file__), "..", "..", "models")
EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))


def _parity_section(text: str) -> list[str]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("  parity"))
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("  ") and not lines[i].startswith("   ")),
               len(lines))
    return lines[start:end]


def test_regression_parity_is_a_table_of_artifact_output_and_column():
    manifest = read_bundle(os.path.join(MODELS, "roll_sideslip.edgebundle")).manifest
    section = _parity_section(format_manifest(manifest))
    assert len(section) < 30                                              # was over 100 flat keys
    header = next(line for line in section if "artifact" in line and "rmse" in line)
    assert "max_abs" in header and "column" in header and "output" in header
    expected = manifest.raw["parity"]["artifacts"]["model_int8.tflite"]["state"]["columns"]["roll_rad"]
    row = next(line.split() for line in section if "model_int8.tflite" in line and "roll_rad" in line)
    assert row[:3] == ["model_int8.tflite", "state", "roll_rad"]
    assert float(row[3]) == pytest.approx(expected["rmse"], rel=1e-3)
    assert float(row[4]) == pytest.approx(expected["max_abs"], rel=1e-3) and row[5] == "rad"
    assert not any(line.strip().startswith("artifacts.") for line in section)


def test_classification_parity_shows_agreement_and_f1_per_artifact():
    manifest = read_bundle(os.path.join(MODELS, "traction_gru.edgebundle")).manifest
    section = _parity_section(format_manifest(manifest))
    header = next(line for line in section if "artifact" in line and "agreement" in line)
    assert "F1" in header
    expected = manifest.raw["parity"]["artifacts"]["model_int8.tflite"]["logits"]
    row = next(line.split() for line in section if line.split()[:1] == ["model_int8.tflite"])
    assert row[1] == "logits"
    assert float(row[2].rstrip("%")) == pytest.approx(100 * expected["argmax_agreement"], abs=0.05)
    assert float(row[3]) == pytest.approx(expected["f1"], abs=5e-4)


def test_the_kernel_class_the_parity_was_measured_on_is_shown():
    manifest = read_bundle(os.path.join(MODELS, "camera_angle_64.edgebundle")).manifest
    kernel_class = manifest.raw["parity"]["measured_on"]["kernel_class"]
    section = _parity_section(format_manifest(manifest))
    assert any("measured on" in line and kernel_class in line for line in section[:2])


def test_edge_info_json_keeps_the_raw_parity(capsys):
    path = os.path.join(MODELS, "roll_sideslip.edgebundle")
    assert main(["info", path, "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["parity"] == read_bundle(path).manifest.raw["parity"]


_JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
                     lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                     max_leaves=12)


@settings(max_examples=EXAMPLES, deadline=None)
@given(parity=st.dictionaries(st.sampled_from(["artifacts", "measured_on", "evaluation", "gates", "reference", "x"]),
                              _JSON, max_size=5),
       entry=_JSON)
def test_any_parity_shape_gives_lines_never_an_exception(parity, entry):
    """Stays fixed: a foreign manifest's parity of any JSON shape is shown (as a table where it has
    the shape, flat where not), never a crash."""
    from edge.runtime.parity_table import parity_lines

    parity.setdefault("artifacts", {"model.onnx": {"out": entry}})
    lines = parity_lines(parity)
    assert lines and all(isinstance(line, str) for line in lines)
