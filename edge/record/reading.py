"""Reading recordings back: a :class:`Recording` directory of edge's own, or a user's bus log.

:func:`open_log` takes either:

- a recording directory written by :class:`~edge.record.recorder.Recorder` (its finished chunks in
  order; an unfinished ``.part`` chunk is skipped): :attr:`Recording.cycles` holds each control
  cycle's record with the CAN frames that cycle's poll received (``frames_rx`` of them, in order), so
  a replay hands the app exactly what its live poll got, whatever the log format's time resolution;
- a CAN log file in any format ``can.LogReader`` reads (candump ``.log``, ``.asc``, ``.blf``,
  ``.trc``, ``.csv``...): frames only, their own timestamps; a replay makes the cycles at the app's
  rate (:func:`cycles_at_rate`).

Example::

    rec = open_log("rec")                 # or open_log("drive.asc")
    for cycle in rec.cycles: cycle.t_s, len(cycle.frames), cycle.record["out"]
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Iterator

from edge.errors import EdgeValueError, import_optional
from edge.record.recorder import CYCLE_TOPIC, MCAP_NAME, PART_SUFFIX, finished_chunks


@dataclass
class Cycle:
    """One control cycle: ``t_s`` (the app's clock when it ran), the ``frames`` its poll received
    (``can.Message``, timestamps on the same clock), and its ``record`` as written (None for a log
    without cycles)."""

    t_s: float
    frames: list[Any]
    record: dict[str, Any] | None = None


@dataclass
class Recording:
    """What :func:`open_log` read: ``cycles`` (empty for a plain CAN log), ``frames`` (every received
    frame, in order), ``messages`` (topic → list of (t_s, payload)), ``metadata`` and ``attachments``
    (the mapping and the DBC, when recorded), ``path``, ``unfinished`` (``.part`` chunks skipped)."""

    path: str
    frames: list[Any]
    cycles: list[Cycle] = field(default_factory=list)
    messages: dict[str, list[tuple[float, Any]]] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    unfinished: int = 0

    @property
    def has_cycles(self) -> bool:
        return bool(self.cycles)


def read_can_log(path: str) -> list[Any]:
    """Every data and error frame of a CAN log that ``can.LogReader`` reads, received frames only
    when the format says the direction (a tx frame is what the recorded app sent)."""
    import can

    try:
        with can.LogReader(path) as reader:
            return [m for m in reader if getattr(m, "is_rx", True)]
    except (ValueError, OSError) as exc:
        raise EdgeValueError(f"cannot read CAN log {path!r} ({type(exc).__name__}: {exc}); expected a log python-can "
                             "reads (candump .log, .asc, .blf, .trc, .csv) or an edge recording directory") from exc


def _read_mcap(path: str) -> Iterator[tuple[str, float, Any]]:
    reader_mod = import_optional("mcap.reader", "mcap", "record")
    with open(path, "rb") as fh:
        reader = reader_mod.make_reader(fh)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            yield channel.topic, message.log_time / 1e9, json.loads(message.data)


def _read_extras(path: str, rec: Recording) -> None:
    reader_mod = import_optional("mcap.reader", "mcap", "record")
    with open(path, "rb") as fh:
        reader = reader_mod.make_reader(fh)
        for meta in reader.iter_metadata():
            if meta.name == "edge":
                rec.metadata.update(meta.metadata)
        for attachment in reader.iter_attachments():
            rec.attachments.setdefault(attachment.name, bytes(attachment.data))


def read_recording(directory: str) -> Recording:
    """A recording directory's finished chunks, in order (see the module docstring)."""
    chunks = finished_chunks(directory)
    unfinished = sum(n.endswith(PART_SUFFIX) for n in os.listdir(directory))
    if not chunks:
        raise EdgeValueError(f"{directory} holds no finished chunk (chunk-NNNNN/ with {MCAP_NAME}); "
                             f"{unfinished} unfinished. Give a recording made by `edge record` or `--record`")
    rec = Recording(path=directory, frames=[], unfinished=unfinished)
    for chunk in chunks:
        if not rec.metadata:
            _read_extras(os.path.join(chunk, MCAP_NAME), rec)
        can_files = [n for n in os.listdir(chunk) if n.startswith("can.")]
        frames = read_can_log(os.path.join(chunk, can_files[0])) if can_files else []
        at = 0
        for topic, t_s, payload in _read_mcap(os.path.join(chunk, MCAP_NAME)):
            if topic == CYCLE_TOPIC:
                n = int(payload.get("frames_rx", 0))
                t = payload.get("t_s", t_s)
                rec.cycles.append(Cycle(float(t), frames[at:at + n], payload))
                at += n
            else:
                rec.messages.setdefault(topic, []).append((t_s, payload))
        rec.frames += frames
    return rec


def open_log(path: str | os.PathLike) -> Recording:
    """A recording directory or a CAN log file (see the module docstring)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return read_recording(path)
    if not os.path.exists(path):
        raise EdgeValueError(f"no recording or CAN log at {path!r}; give a directory from `edge record` / `--record` "
                             "or a CAN log file")
    return Recording(path=path, frames=read_can_log(path))


def cycles_at_rate(frames: list[Any], rate_hz: float) -> list[Cycle]:
    """Cycles at ``rate_hz`` from the first frame's timestamp: cycle k at ``t0 + k / rate_hz`` gets
    the frames stamped after cycle k-1 and up to it (what a poll at that instant would have drained)."""
    if not frames:
        return []
    period_s = 1.0 / rate_hz
    t0 = frames[0].timestamp
    cycles: list[Cycle] = []
    k, i = 0, 0
    while i < len(frames):
        t_k = t0 + k * period_s
        batch = []
        while i < len(frames) and frames[i].timestamp <= t_k + 1e-9:
            batch.append(frames[i])
            i += 1
        cycles.append(Cycle(t_k, batch))
        k += 1
    return cycles


def nan_from_json(value: Any) -> float:
    """A recorded number back (``None`` was NaN or ±inf)."""
    return math.nan if value is None else float(value)
