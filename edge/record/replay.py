"""Replay: a recording (or a user's CAN log) through the same app code, in lockstep at the recorded timing.

:func:`replay_can_app` builds a CAN app with its usual opener on a :class:`ReplayBus` (the recorded
frames, handed out cycle by cycle) and a :class:`ReplayClock` (set to each recorded cycle's time), then
calls the app's ``step`` once per recorded cycle with the recorded tick: the poll of cycle k receives
exactly the frames the live poll of cycle k received, and every ``clock.now()`` inside the cycle reads
the recorded cycle time. On a lockstep HIL recording (a SimClock stands still within a cycle) the
replayed estimates are therefore bit-identical to the live ones; on a device recording the frames'
value stamps are the cycle's time instead of the instant within the poll (the difference is at most a
poll's duration, under the stale limits by orders of magnitude). A CAN log without cycles is cut into
cycles at the app's rate from its own timestamps (:func:`~edge.record.reading.cycles_at_rate`).

Truth: wherever the mapping's ``targets`` name one of the app's outputs (e.g. an optical sideslip
sensor's signal on a test vehicle), its latest value each cycle is the truth the report compares with.

Example::

    result = replay_can_app(open_van_estimator, "models/roll_sideslip.edgebundle", open_log("rec"))
    print("\\n".join(result.report_lines("van")))
"""

from __future__ import annotations

import collections
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from edge.control.loop import Tick, wall_clock_exec_us
from edge.errors import EdgeValueError
from edge.record.reading import Recording, cycles_at_rate
from edge.record.recorder import to_json


class ReplayClock:
    """A clock that reads what the replay sets (:attr:`t_s`); waiting moves it to the deadline."""

    def __init__(self, t_s: float = 0.0):
        self.t_s = float(t_s)

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, deadline_s: float) -> None:
        self.t_s = max(self.t_s, float(deadline_s))

    def sleep(self, duration_s: float) -> None:
        self.sleep_until(self.t_s + duration_s)


class ReplayBus:
    """The ``can.BusABC`` surface an app uses, fed from a recording: :meth:`recv` hands out the frames
    :meth:`load` queued (None when this cycle's are gone), :meth:`send` keeps what the app sent."""

    def __init__(self) -> None:
        import can

        self._pending: collections.deque = collections.deque()
        self.sent: list[Any] = []
        self.state = can.BusState.ACTIVE
        self.channel_info = "edge replay"

    def load(self, frames: Iterable[Any]) -> None:
        self._pending.extend(frames)

    def recv(self, timeout: float | None = None) -> Any:
        return self._pending.popleft() if self._pending else None

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def shutdown(self) -> None:
        self._pending.clear()


@dataclass
class ReplayResult:
    """A replay's per-cycle results: ``t_s``, ``valid``, ``reasons``, ``values`` (N, outputs) the
    published values (held while invalid), ``truth`` (N, outputs) from the mapping's targets (NaN
    where none), ``outputs`` their names, ``estimates`` each cycle's app output as JSON values,
    ``identical`` the cycles whose output equals the recorded one exactly (None without recorded
    cycles), ``app_stats``, ``can_stats``, ``backend``/``artifact``, ``rate_hz``, ``step_wall_s``."""

    path: str
    outputs: tuple[str, ...]
    t_s: np.ndarray
    valid: np.ndarray
    reasons: list[str]
    values: np.ndarray
    truth: np.ndarray
    estimates: list[Any]
    app_stats: dict[str, Any]
    can_stats: dict[str, Any]
    backend: str
    artifact: str
    rate_hz: float
    identical: int | None = None
    step_wall_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def metrics(self) -> dict[str, Any]:
        """RMSE and max |error| per output against the truth, over the valid cycles with a truth."""
        out: dict[str, Any] = {}
        for j, name in enumerate(self.outputs):
            ok = self.valid & np.isfinite(self.truth[:, j])
            if ok.any():
                err = self.values[ok, j] - self.truth[ok, j]
                out[name] = {"rmse": float(np.sqrt(np.mean(err ** 2))), "max_abs": float(np.abs(err).max()),
                             "samples": int(ok.sum())}
        return out

    def summary(self) -> dict[str, Any]:
        """The replay as JSON-able values (``edge replay --json``)."""
        return {"log": self.path, "backend": self.backend, "artifact": self.artifact, "cycles": int(len(self.t_s)),
                "valid_cycles": int(self.valid.sum()), "metrics_against_targets": self.metrics(),
                "identical_to_recorded": self.identical, "estimator": self.app_stats, "can": self.can_stats,
                "wall_clock_exec_us": wall_clock_exec_us(self.step_wall_s)}

    def report_lines(self, app: str) -> Iterable[str]:
        """The lines ``edge replay`` prints (as ``edge run APP --sim`` does: the head, the errors
        against the truth, the estimator's counters, the step's wall-clock time)."""
        yield (f"edge replay {app}: {self.path}, {len(self.t_s)} cycles at {self.rate_hz:g} Hz, "
               f"{int(self.valid.sum())} valid; {self.backend} {self.artifact}")
        metrics = self.metrics()
        for name, m in metrics.items():
            yield f"  {name:16s} RMSE {m['rmse']:.6g}  max {m['max_abs']:.6g} against the target over {m['samples']} cycles"
        if not metrics:
            yield "  no truth: the mapping's targets name none of the outputs " + ", ".join(self.outputs)
        if self.identical is not None:
            yield f"  replayed vs recorded: {self.identical}/{len(self.t_s)} cycles bit-identical"
        yield f"  estimator: {self.app_stats}"
        wall = wall_clock_exec_us(self.step_wall_s)
        yield (f"  wall-clock exec (the app's step on this CPU): mean {wall['mean']:.1f} us p50 {wall['p50']:.1f} us "
               f"p99 {wall['p99']:.1f} us max {wall['max']:.1f} us over {wall['steps']} steps")


def recorded_mapping(recording: Recording, mapping: Any = None, dbc: str | None = None,
                     workdir: str | None = None) -> tuple[Any, Any]:
    """(SignalMapping, cantools database) for a replay: ``mapping``/``dbc`` when given, else the ones
    the recording carries (written into ``workdir``)."""
    from edge.drivers.can_source import SignalMapping, load_database, load_mapping

    if mapping is None:
        data = recording.attachments.get("mapping.json")
        if data is None:
            raise EdgeValueError(f"{recording.path} carries no mapping (a plain CAN log); pass --mapping (the JSON that "
                                 "maps the DBC's signals to the model's features)")
        workdir = workdir or tempfile.mkdtemp(prefix="edge-replay-")
        mapping = os.path.join(workdir, "mapping.json")
        with open(mapping, "wb") as fh:
            fh.write(data)
    if not isinstance(mapping, SignalMapping):
        mapping = load_mapping(os.fspath(mapping))
    if dbc is None and "database.dbc" in recording.attachments and (not mapping.dbc or not os.path.exists(mapping.dbc)):
        workdir = workdir or tempfile.mkdtemp(prefix="edge-replay-")
        dbc = os.path.join(workdir, "database.dbc")
        with open(dbc, "wb") as fh:
            fh.write(recording.attachments["database.dbc"])
    dbc = dbc or mapping.dbc
    if not dbc:
        raise EdgeValueError("the mapping names no 'dbc' and none was given; pass --dbc")
    return mapping, load_database(dbc)


def _tick(record: dict[str, Any] | None, k: int, t_s: float, period_s: float) -> Tick:
    tick = (record or {}).get("tick")
    if isinstance(tick, dict):
        return Tick(int(tick["index"]), float(tick["deadline_s"]), float(tick["start_s"]), float(tick["dt_s"]),
                    int(tick["missed"]), float(tick["period_s"]))
    return Tick(k, t_s, t_s, period_s, 0, period_s)


def replay_can_app(opener: Callable[..., Any], bundle: Any, recording: Recording, *, mapping: Any = None,
                   dbc: str | None = None, backend: str = "auto", **options: Any) -> ReplayResult:
    """Replay ``recording`` through the app ``opener(bundle, bus, mapping, db=, clock=, backend=,
    with_slot=False, **options)`` builds (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="edge-replay-") as workdir:
        mapping, db = recorded_mapping(recording, mapping, dbc, workdir)
    first_t = recording.cycles[0].t_s if recording.cycles else (recording.frames[0].timestamp if recording.frames else 0.0)
    clock, bus = ReplayClock(first_t), ReplayBus()
    app = opener(bundle, bus, mapping, db=db, clock=clock, backend=backend, with_slot=False, **options)
    with app:
        cycles = recording.cycles or cycles_at_rate(recording.frames, app.rate_hz)
        if not cycles:
            raise EdgeValueError(f"{recording.path} holds no CAN frame and no cycle: nothing to replay")
        outputs = tuple(app.output_names)
        truth_names = [n if n in mapping.targets else None for n in outputs]
        rows: dict[str, list] = collections.defaultdict(list)
        identical = 0
        for k, cycle in enumerate(cycles):
            clock.t_s = cycle.t_s
            bus.load(cycle.frames)
            started = time.perf_counter()
            out = app.step(_tick(cycle.record, k, cycle.t_s, app.period_s))
            rows["wall"].append(time.perf_counter() - started)
            estimate = to_json(out)
            if cycle.record is not None and cycle.record.get("out") == estimate:
                identical += 1
            rows["estimate"].append(estimate)
            rows["t"].append(cycle.t_s)
            rows["valid"].append(bool(getattr(out, "valid", False)))
            rows["reason"].append(str(getattr(out, "reason", "")))
            rows["values"].append(app.published_values)
            rows["truth"].append([app.source.value(n).value if n else math.nan for n in truth_names])
        app.publish_invalid()   # the loop's safe action, as on every exit of a live run
        model = app.model
        return ReplayResult(
            path=recording.path, outputs=outputs, t_s=np.array(rows["t"]), valid=np.array(rows["valid"], dtype=bool),
            reasons=rows["reason"], values=np.array(rows["values"], dtype=np.float64).reshape(-1, len(outputs)),
            truth=np.array(rows["truth"], dtype=np.float64).reshape(-1, len(outputs)), estimates=rows["estimate"],
            app_stats=app.stats.as_dict(), can_stats=dict(app.source.stats.__dict__),
            backend=model.selection.backend, artifact=model.selection.artifact, rate_hz=app.rate_hz,
            identical=identical if recording.cycles else None, step_wall_s=np.array(rows["wall"]))
