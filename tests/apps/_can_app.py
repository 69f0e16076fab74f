"""Scaffolds the CAN app tests share: a vehicle ECU and an app bus on one channel, a silent bus, a
mapping lacking one signal, and the checks that an app refuses such a mapping and that an app opened
on a bus with nothing on it yet waits for the first frame.

The ``edge run APP --sim`` command check is the ``sim_command`` fixture (``conftest.py``)."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import pytest

from edge.errors import EdgeValueError


@dataclass
class VirtualEcu:
    """What :func:`virtual_ecu` yields: the DBC, the shipped mapping, the ECU node and the app's bus."""

    db: Any
    mapping: Any
    node: Any
    app_bus: Any


@contextlib.contextmanager
def virtual_ecu(mapping_name: str, sensors: Callable[[float], dict[str, float]], clock: Any,
                messages: Sequence[str], *, channel: str, node_name: str | None = None,
                can_root: str | None = None) -> Iterator[VirtualEcu]:
    """A :class:`~hil_sim.devices.can_node.VirtualCanNode` (the vehicle's ECU, sending ``messages``
    from ``sensors(t_s)`` with the shipped mapping ``mapping_name``) on one bus object and a second
    bus object for the app, on ``channel`` of python-can's ``virtual`` interface (``edge_sim`` under
    ``can_root`` when given). Afterwards the node is closed, then both buses shut down."""
    import can

    from hil_sim.devices.can_node import VirtualCanNode, load_vehicle_db, vehicle_mapping

    db, mapping = load_vehicle_db(), vehicle_mapping(mapping_name)
    medium = {"interface": "virtual"} if can_root is None else {"interface": "edge_sim", "root": can_root}
    node_bus = can.Bus(channel=channel, **medium)
    app_bus = can.Bus(channel=channel, **medium)
    named = {} if node_name is None else {"name": node_name}
    node = None
    try:
        node = VirtualCanNode(node_bus, db, sensors, clock, messages=tuple(messages), signal_map=mapping, **named)
        yield VirtualEcu(db, mapping, node, app_bus)
    finally:
        if node is not None:
            node.close()
        node_bus.shutdown()
        app_bus.shutdown()


@contextlib.contextmanager
def silent_bus(channel: str) -> Iterator[Any]:
    """A python-can ``virtual`` bus nothing sends on, shut down afterwards."""
    import can

    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield bus
    finally:
        bus.shutdown()


def mapping_without(mapping: Any, *, feature: str | None = None, output: str | None = None) -> Any:
    """``mapping`` (a SignalMapping) lacking its ``feature`` input or its ``output``."""
    from edge.drivers.can_source import SignalMapping

    return SignalMapping(features={k: v for k, v in mapping.features.items() if k != feature},
                         outputs={k: v for k, v in mapping.outputs.items() if k != output})


def assert_refuses_mappings_lacking(app_class: Any, model: Any, bus: Any, mapping: Any, *, feature: str | None = None,
                                     output: str | None = None) -> None:
    """``app_class(model, CanSource(bus, DBC, m))`` raises an EdgeValueError naming what ``m`` lacks, for
    ``m`` the ``mapping`` without its ``feature`` input and ``m`` the ``mapping`` without its ``output``."""
    from edge.drivers.can_source import CanSource
    from hil_sim.devices.can_node import load_vehicle_db

    for lacking, name in (("feature", feature), ("output", output)):
        if name is not None:
            with pytest.raises(EdgeValueError, match=name):
                app_class(model, CanSource(bus, load_vehicle_db(), mapping_without(mapping, **{lacking: name})))


def step_with_nan(app: Any, source: Any, clock: Any, dt_s: float, cycles: int, nan_cycles: range) -> list[Any]:
    """Step ``app`` ``cycles`` times, ``dt_s`` apart on ``clock`` (a SimClock), its ``source`` (a
    NaN-injecting CanSource, ``conftest.NaNInjectingSource``) injecting over ``nan_cycles``; returns the
    outputs."""
    results = []
    for k in range(cycles):
        source.inject = k in nan_cycles
        clock.advance_to(k * dt_s)
        results.append(app.step())
    return results


def assert_waits_for_the_first_frame(app: Any, slot_fields: Sequence[str], rate_hz: float, estimate: str) -> Any:
    """An app just opened on a bus nothing sends on: its slot has ``slot_fields``, it runs at
    ``rate_hz``, and its first step is invalid ("no frame yet") with the output's ``estimate``
    attribute NaN. Returns that output."""
    assert app.writer.fields == slot_fields and app.rate_hz == rate_hz
    out = app.step()  # nothing on the bus yet
    assert not out.valid and math.isnan(getattr(out, estimate)) and out.reason.startswith("no frame yet")
    return out
