"""The cascaded hybrid tyre-load estimator (seed 003) on the device: corner CAN in, quarter car + LSTM at 100 Hz.

:class:`TyreLoadEstimator` is handed its CAN source (a :class:`~edge.drivers.can_source.CanSource`
with ``hil_sim/data/tyre_load.mapping.json``'s features), its model (``edge.runtime.load`` of
``models/hybrid_tyre_load.edgebundle``) and its clock; :meth:`TyreLoadEstimator.run` drives it from a
:class:`~edge.control.loop.FixedRateLoop` at the bundle's rate (100 Hz). Each cycle is the cascade of
:class:`~edge.apps.hybrid_estimator.CascadedEstimator` with the quarter car as the physical model:

1. drain the bus (``CORNER_FL_SUSPENSION``: body acceleration, suspension deflection and its rate,
   the road height under the tyre from the road-preview sensor; ``CORNER_FL_WHEEL``: wheel speed);
2. **valid inputs** (all fresh and finite, the bus not off): step
   :class:`~edge.apps.hybrid_physics.QuarterCarLoadModel` on the road height (the physical load
   F_z,PM), append [F_z,PM, sensors] to the model's 20-row window; when the window is full and the
   wheel speed is inside ``speed_range_mps`` (the trained 5–11 km/h, ±1 km/h), run the LSTM and
   publish ``TYRE_LOAD_ESTIMATE`` {TyreLoad, EstimateValid = 1} and the slot (``tyre_load_n``,
   ``tyre_load_pm_n``, ``valid`` = 1);
3. **otherwise the model is not run**: the last valid load held on CAN with ``EstimateValid = 0``,
   NaN in the slot. After a stale or non-finite input the quarter car restarts at rest on the
   current road height and the window refills (0.2 s).

Why a road-height input: seed 003's quarter car is excited by the road under the tyre; on a car that
is a road-preview sensor (a stereo camera or laser scanner, as active-suspension cars carry) or, on a
test rig, the actuator's position. Its noise passes straight into the physical load (0.5 mm →
125 N at 250 kN/m); the LSTM, which also sees the body acceleration and the suspension, removes
most of it.

Wiring: as :mod:`edge.apps.van_estimator` (Pi + MCP2515 HAT on the chassis CAN); the ECU sends
``CORNER_FL_SUSPENSION`` (0x140) and ``CORNER_FL_WHEEL`` (0x141) every 10 ms, the estimator answers
with ``TYRE_LOAD_ESTIMATE`` (0x340). ``edge run tyre-load --sim`` runs this code against the HIL
(``hil_sim.rigs.tyre_load``: the quarter car over a bump track).

Example::

    bus = open_can_bus("socketcan", "can0")
    app = open_tyre_load_estimator("models/hybrid_tyre_load.edgebundle", bus, "tyre_load.mapping.json")
    app.run(duration_s=60)          # 100 Hz; app.last.tyre_load_n, app.stats
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from edge.apps.can_estimator import open_can_estimator
from edge.apps.hybrid_estimator import CascadeCycle, CascadedEstimator, manifest_physics
from edge.apps.hybrid_physics import QuarterCarConstants, QuarterCarLoadModel

#: The model's output (and the mapping's output name) this app publishes.
OUTPUT_NAMES = ("tyre_load_n",)
#: The model input computed on the device by the quarter car, not read from CAN.
PHYSICS_FEATURES = ("tyre_load_pm_n",)
#: The estimate's slot fields (SlotWriter), in order.
SLOT_FIELDS = (*OUTPUT_NAMES, *PHYSICS_FEATURES, "valid")
ROAD, SPEED = "road_height_m", "speed_mps"
DEFAULT_BUNDLE = os.path.join("models", "hybrid_tyre_load.edgebundle")
KMH = 1 / 3.6


@dataclass
class TyreLoadEstimate(CascadeCycle):
    """One cycle. ``tyre_load_n``: the LSTM's load when ``valid``, else the last valid one held (NaN
    before the first). ``tyre_load_pm_n``: the quarter car's load this cycle (NaN when it did not
    run). The rest: :class:`~edge.apps.hybrid_estimator.CascadeCycle`."""

    tyre_load_n: float
    tyre_load_pm_n: float


def quarter_car_constants(model: Any) -> QuarterCarConstants:
    """The quarter-car constants stored in the bundle's manifest (``training.physics.quarter_car``)."""
    return QuarterCarConstants.from_dict(manifest_physics(model, "quarter_car", "the quarter car's constants"))


class TyreLoadEstimator(CascadedEstimator):
    """Front-left tyre load from corner CAN signals at the model's rate; see the module docstring.

    ``model``: an ``edge.runtime`` model with one (1, window, F) input whose feature names are
    :data:`PHYSICS_FEATURES` and features of the source's mapping, and one output
    ``tyre_load_n``. ``physics``: :class:`~edge.apps.hybrid_physics.QuarterCarConstants` (default:
    the bundle's). ``speed_range_mps``: the envelope of valid estimates (default 4–12 km/h: the
    training grid spans 5–11 km/h). The other options are
    :class:`~edge.apps.can_estimator.CanEstimator`'s.
    """

    app_name = "tyre-load estimator"
    estimate_type = TyreLoadEstimate
    output_names = OUTPUT_NAMES
    extra_slot_fields = PHYSICS_FEATURES
    physics_features = PHYSICS_FEATURES
    physics_inputs = (ROAD,)
    speed_feature = SPEED
    default_speed_range_mps = (4.0 * KMH, 12.0 * KMH)

    def _constants_from_model(self, model: Any) -> QuarterCarConstants:
        return quarter_car_constants(model)

    def _physics_from_constants(self, constants: QuarterCarConstants) -> QuarterCarLoadModel:
        return QuarterCarLoadModel(constants, self.period_s)

    def _reset_physics(self, road_height_m: float) -> None:
        self.physics.reset(road_height_m)

    def _step_physics(self, road_height_m: float) -> tuple[float]:
        return (self.physics.step(road_height_m),)



def open_tyre_load_estimator(bundle: Any, bus: Any, mapping: Any, *, slot_label: str = "tyre_load_estimate",
                             **options: Any) -> TyreLoadEstimator:
    """Build the app from a bundle path, a flash target directory (hot reload) or a loaded model, a
    ``can.BusABC`` and a mapping; see :func:`~edge.apps.can_estimator.open_can_estimator` for the
    options and :class:`TyreLoadEstimator` for the app's own."""
    return open_can_estimator(TyreLoadEstimator, bundle, bus, mapping, slot_label=slot_label, **options)
