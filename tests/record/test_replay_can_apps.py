"""Record a short lockstep HIL run of each CAN app and replay it: the replayed outputs are bit-identical."""

from __future__ import annotations

import functools
import importlib
import os

import pytest

pytest.importorskip("mcap")
pytest.importorskip("can")

from edge.record import open_log, replay_can_app  # noqa: E402
from edge.record.reading import Cycle  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: app → (its module in edge.apps, its opener, the rig's run function, the rig's keywords for a short run)
APPS = {
    "ev-brake": ("edge.apps.brake_estimator", "open_brake_estimator", "hil_sim.rigs.ev_brake:run_ev_brake_sim",
                 {"duration_s": 3.0}),
    "tyre-load": ("edge.apps.tyre_load_estimator", "open_tyre_load_estimator",
                  "hil_sim.rigs.tyre_load:run_tyre_load_sim", {"duration_s": 2.0}),
    "hybrid": ("edge.apps.hybrid_estimator", "open_hybrid_estimator", "hil_sim.rigs.hybrid:run_hybrid_sim",
               {"duration_s": 3.0}),
    "traction": ("edge.apps.traction_detector", "open_traction_detector", "hil_sim.rigs.traction:run_traction_sim",
                 {"duration_s": 3.0}),
}


def _record(app: str, directory: str):
    module, _opener, runner, options = APPS[app]
    rig_module, run_name = runner.split(":")
    bundle = os.path.join(ROOT, importlib.import_module(module).DEFAULT_BUNDLE)
    live = getattr(importlib.import_module(rig_module), run_name)(bundle, record=directory, **options)
    return bundle, live


@pytest.mark.parametrize("app", sorted(APPS))
def test_each_can_app_replays_bit_identically(app, tmp_path):
    module, opener_name, _runner, _options = APPS[app]
    directory = str(tmp_path / app)
    bundle, _live = _record(app, directory)
    opener = getattr(importlib.import_module(module), opener_name)
    if app == "traction":
        opener = functools.partial(opener, stage2=None, threshold=None)
    rec = open_log(directory)
    assert rec.unfinished == 0 and len(rec.cycles) > 50
    result = replay_can_app(opener, bundle, rec)
    assert result.identical == len(rec.cycles)
    assert result.valid.sum() > 10, f"{app}: too few valid cycles to judge"
    recorded = [c.record["out"] for c in rec.cycles]
    assert result.estimates == recorded
    # one cycle's frames handed to the next cycle's poll: the replay must tell
    shifted = list(rec.cycles)
    at = next(k for k in range(len(shifted) // 2, len(shifted) - 1) if shifted[k].frames)
    shifted[at], shifted[at + 1] = (Cycle(shifted[at].t_s, [], shifted[at].record),
                                    Cycle(shifted[at + 1].t_s, shifted[at].frames + shifted[at + 1].frames,
                                          shifted[at + 1].record))
    rec.cycles = shifted
    assert replay_can_app(opener, bundle, rec).identical < len(rec.cycles)
