"""The app commands' and ``edge bench``'s argument checks (issue 13 item 13): a bad ``--backend``,
``--duration``, ``--rate`` or ``--fps`` is refused by the command line, in the user's words, before
anything runs (no rig, no model, no header), for every app alike."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.cli import build_parser, main
from edge.cli.run_cmd import APPS
from edge.runtime import BACKEND_CHOICES, split_backend

MODELS = os.path.join(os.path.dirname(__file__), "..", "..", "models")
BUNDLE = os.path.join(MODELS, "roll_sideslip.edgebundle")
EXAMPLES = int(os.environ.get("EDGE_HYPOTHESIS_EXAMPLES", "50"))


def _refused(argv: list[str], capsys) -> str:
    """The command line refuses ``argv`` (argparse's exit 2); its stderr, with no traceback and nothing run."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    return captured.err


@pytest.mark.parametrize("app", sorted(APPS))
def test_an_unknown_backend_is_refused_with_the_choices_for_every_app(app, capsys):
    err = _refused(["run", app, "--sim", "--backend", "tpu"], capsys)
    assert "argument --backend" in err and "'tpu'" in err
    assert all(choice in err for choice in BACKEND_CHOICES) and "-fp32" in err


@pytest.mark.parametrize("app", sorted(APPS))
def test_every_app_takes_the_runtime_s_backend_spellings(app):
    for spelled in ("auto", "onnx", "tflite-fp32", "edgetpu", "onnx-int8"):
        args = build_parser(["run", app]).parse_args(["run", app, "--backend", spelled])
        assert args.backend == spelled


@pytest.mark.parametrize("app", sorted(APPS))
@pytest.mark.parametrize("duration", ["0", "-3", "nan", "inf", "soon"])
def test_a_duration_that_is_not_positive_and_finite_is_refused_for_every_app(app, duration, capsys):
    err = _refused(["run", app, "--sim", f"--duration={duration}"], capsys)
    assert "argument --duration" in err and "seconds > 0" in err
    assert "max_duration_s" not in err and "dt_s" not in err and "runs >=" not in err    # no internal names


@pytest.mark.parametrize("fps", ["0", "-100", "nan"])
def test_the_balancer_refuses_a_frame_rate_that_is_not_positive(fps, capsys):
    err = _refused(["run", "balancer", "--sim", f"--fps={fps}"], capsys)
    assert "argument --fps" in err and "Hz > 0" in err


@pytest.mark.parametrize("rate", ["0", "-5", "nan", "inf", "-inf"])
def test_bench_refuses_a_rate_that_is_not_positive_before_it_prints_a_budget(rate, capsys):
    err = _refused(["bench", BUNDLE, f"--rate={rate}", "--runs", "5", "--quiet"], capsys)
    assert "argument --rate" in err and "Hz > 0" in err                 # not replaced by the bundle's rate


def test_bench_refuses_an_unknown_backend_with_the_choices(capsys):
    err = _refused(["bench", BUNDLE, "--backend", "tpu", "--runs", "5", "--quiet"], capsys)
    assert "argument --backend" in err and all(choice in err for choice in BACKEND_CHOICES)


def test_split_backend_is_the_one_check_of_a_plain_name_too():
    from edge.errors import EdgeValueError

    with pytest.raises(EdgeValueError) as info:
        split_backend("tpu")
    assert all(choice in str(info.value) for choice in BACKEND_CHOICES)


def test_the_balancer_rig_says_what_its_duration_limit_is(tmp_path):
    from edge.apps.balancer import BalancerConfig
    from edge.errors import EdgeValueError
    from hil_sim.rigs.balancer import BalancerRig

    with BalancerRig(BalancerConfig(estimator="imu"), max_duration_s=2.0) as rig:
        with pytest.raises(EdgeValueError) as info:
            rig.run(0.0)
        assert "> 0" in str(info.value) and "(0," not in str(info.value)
        with pytest.raises(EdgeValueError) as info:
            rig.run(3.0)
        message = str(info.value)
        assert "2 s" in message and "recording buffers" in message and "max_duration_s" in message


_APP_NAMES = sorted(APPS)
_OPTION_TEXT = st.one_of(st.text(max_size=12), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                         st.sampled_from(["0", "-0", "1e400", "-1e-300", "0x10", " 5 ", "tflite-", "-int8"]))


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(app=st.sampled_from(_APP_NAMES), option=st.sampled_from(["--backend", "--duration"]), text=_OPTION_TEXT)
def test_any_option_text_is_accepted_or_refused_by_the_command_line_never_a_traceback(app, option, text):
    """Stays fixed: whatever text a user types as ``--backend`` / ``--duration``, parsing accepts it
    as valid (a known backend, a positive finite duration) or exits 2 with a message."""
    argv = ["run", app, f"{option}={text}"]
    try:
        args = build_parser(argv).parse_args(argv)
    except SystemExit as exc:
        assert exc.code == 2
        return
    if option == "--backend":
        assert split_backend(args.backend)[0] in BACKEND_CHOICES
    else:
        assert math.isfinite(args.duration) and args.duration > 0
