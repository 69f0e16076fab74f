"""The recorder: CAN frames, the app's cycles and the rest onto disk, off the control loop's thread.

Layout of a recording directory (one clock: every stamp is the app's clock, seconds)::

    DIR/chunk-00000/data.mcap    cycles, estimates, loop figures, IMU, camera frames (JSON messages)
    DIR/chunk-00000/can.blf      raw CAN frames, rx and tx, written with ``can.Logger``
    DIR/chunk-00001/...
    DIR/chunk-00002.part/        the chunk being written (renamed when finished)

**Why MCAP and not Parquet.** Parquet is columnar: a row group is only readable once its footer is
written, so a power cut loses the whole open file, and it wants one schema per file while a recording
mixes cycles, IMU samples and images at different rates. MCAP is a row-oriented log of timestamped
messages on named channels (what rosbag2 writes), each channel with its own schema; ROS 2 and
Foxglove open it and plot the JSON fields as they are. Messages are JSON (``jsonschema`` encoding),
because JSON needs no schema compiler on the device and Python's float repr round-trips float64 exactly
(bit-identical replay rests on that); NaN is written as ``null``.

**Kill and power cut.** A chunk is written into ``chunk-N.part/`` and, once both files are closed and
fsync'ed, renamed to ``chunk-N/`` (a directory rename is atomic): every chunk without ``.part`` is
complete. Chunks rotate at a cycle boundary after ``chunk_bytes`` or ``chunk_s``; a ``budget_bytes``
deletes the oldest finished chunks.

**The loop's cost.** The loop thread only appends a tuple to a bounded deque (no lock, no wake-up:
``queue.Queue.put`` takes a lock and notifies the writer, whose wake-up for every item then competes
with the loop for the GIL); JSON, compression and disk happen on the writer thread, which wakes every
``flush_s`` and drains what piled up in one batch, releasing the GIL every ``_YIELD_EVERY`` items
so a loop thread waking up meanwhile waits for a few items' encoding, not for the interpreter's 5 ms
switch interval. A full deque drops the item and counts it (:attr:`Recorder.drops`, by topic)
instead of blocking the loop. Measured (``benchmarks/recorder_cost.py``: the van app stepped on a
100 Hz wall-clock grid over a 10 s HIL recording, 3 frames a cycle, 10 ABBA blocks of 500 cycles per
mode, x86 VM shared by 7 jobs): +24 µs p50, +25 µs mean (0.25 % of the 10 ms period), +66 µs p99,
missed deadlines 0.2 % recording vs 0.5 % bare (the machine's own noise); with the previous
``queue.Queue`` writer in the same benchmark, +451 µs mean and +11.3 ms p99.

Example::

    with Recorder("rec", metadata={"app": "van"}) as recorder:
        app = open_van_estimator(bundle, RecordingBus(bus, recorder), mapping, clock=clock)
        app.run(duration_s=60, step=recorder.recording_step(app))
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import json
import logging
import math
import os
import shutil
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np

from edge.deploy.target.base import fsync_dir
from edge.errors import EdgeValueError, OperationError, import_optional
from edge.lifecycle import Closing

log = logging.getLogger("edge.record")

#: Topics of the MCAP files.
CYCLE_TOPIC, SUMMARY_TOPIC, IMU_TOPIC, CAMERA_TOPIC = "/cycle", "/summary", "/imu", "/camera"
CHUNK_PREFIX, PART_SUFFIX = "chunk-", ".part"
MCAP_NAME = "data.mcap"
CAN_FORMATS = ("blf", "asc", "log", "trc")
#: The writer releases the GIL (``time.sleep(0)``) after this many items of a batch.
_YIELD_EVERY = 16
#: The writer looks at the open chunk's size (to rotate) every this many cycles.
_SIZE_EVERY = 8

_JSON_SCHEMA = json.dumps({"type": "object"}).encode()
_IMAGE_SCHEMA = json.dumps({"type": "object", "title": "foxglove.RawImage", "properties": {
    "timestamp": {"type": "object"}, "frame_id": {"type": "string"}, "width": {"type": "integer"},
    "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
    "data": {"type": "string", "contentEncoding": "base64"}}}).encode()


def to_json(obj: Any) -> Any:
    """``obj`` as JSON values: dataclasses and mappings as objects, arrays and tuples as lists, numpy
    scalars as numbers, enums by name, NaN and ±inf as ``None`` (strict JSON). The leaves come first:
    they are most of the calls (the writer thread's main cost per item)."""
    kind = type(obj)
    if kind is float:
        return obj if math.isfinite(obj) else None
    if kind is int or kind is str or kind is bool or obj is None:
        return obj
    if kind is list or kind is tuple:
        return [to_json(v) for v in obj]
    if kind is dict:
        return {str(k): to_json(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_json(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return [to_json(v) for v in obj.tolist()]
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def _ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


class _Chunk:
    """One chunk being written: an MCAP writer and a ``can.Logger`` in ``chunk-N.part/``."""

    def __init__(self, directory: str, index: int, can_format: str, metadata: Mapping[str, str],
                 attachments: Mapping[str, bytes]):
        mcap_writer = import_optional("mcap.writer", "mcap", "record")
        import can

        self.final = os.path.join(directory, f"{CHUNK_PREFIX}{index:05d}")
        self.part = self.final + PART_SUFFIX
        os.makedirs(self.part)
        self.started = time.monotonic()
        self._file = open(os.path.join(self.part, MCAP_NAME), "wb")
        compression = mcap_writer.CompressionType.NONE   # zstd/lz4 only if their packages are installed
        for kind, module in ((mcap_writer.CompressionType.ZSTD, "zstandard"), (mcap_writer.CompressionType.LZ4, "lz4")):
            try:
                __import__(module)
            except ImportError:
                continue
            compression = kind
            break
        self.mcap = mcap_writer.Writer(self._file, compression=compression, chunk_size=256 * 1024)
        self.mcap.start(profile="", library="edge.record")
        self.mcap.add_metadata("edge", {str(k): str(v) for k, v in metadata.items()})
        for name, data in attachments.items():
            self.mcap.add_attachment(create_time=0, log_time=0, name=name, media_type="application/octet-stream",
                                     data=data)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.can_log = can.Logger(os.path.join(self.part, f"can.{can_format}"))
        self.cycles = 0

    def channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            image = topic == CAMERA_TOPIC
            name = "foxglove.RawImage" if image else f"edge{topic.replace('/', '.')}"
            schema = self._schemas.setdefault(name, self.mcap.register_schema(
                name=name, encoding="jsonschema", data=_IMAGE_SCHEMA if image else _JSON_SCHEMA))
            channel = self._channels[topic] = self.mcap.register_channel(topic=topic, message_encoding="json",
                                                                        schema_id=schema)
        return channel

    def write(self, topic: str, t_s: float, payload: Any) -> None:
        data = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
        self.mcap.add_message(self.channel(topic), log_time=_ns(t_s), publish_time=_ns(t_s), data=data)

    def size(self) -> int:
        return self._file.tell()

    def finish(self) -> str:
        """Close both files, fsync them and rename the directory to its final name; returns it."""
        self.mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self.can_log.stop()
        can_path = next(os.path.join(self.part, n) for n in os.listdir(self.part) if n.startswith("can."))
        with open(can_path, "rb") as fh:
            os.fsync(fh.fileno())
        os.rename(self.part, self.final)
        fsync_dir(os.path.dirname(self.final))
        return self.final


def finished_chunks(directory: str) -> list[str]:
    """The finished chunk directories of a recording, oldest first."""
    names = sorted(n for n in os.listdir(directory) if n.startswith(CHUNK_PREFIX) and not n.endswith(PART_SUFFIX))
    return [os.path.join(directory, n) for n in names]


class Recorder(Closing):
    """Writes a recording directory (see the module docstring) from a thread of its own.

    ``directory``: created if missing; it must not hold chunks already. ``chunk_bytes`` /
    ``chunk_s``: rotate after this MCAP size or wall-clock age (at a cycle boundary); ``budget_bytes``:
    the finished chunks' total size kept on disk (oldest deleted first; None: no limit).
    ``can_format``: the CAN log's suffix (``blf`` by default; ``asc``, ``log`` = candump, ``trc``).
    ``metadata``: strings stored in every chunk (the app, bundle, rate...); ``attachments``: files
    stored in every chunk (the mapping and the DBC, so a recording replays on its own).
    ``queue_size``: items the loop may be ahead of the writer before drops; ``flush_s``: how often
    the writer wakes to write what is queued (what a kill loses beyond the open chunk).
    """

    def __init__(self, directory: str | os.PathLike, *, chunk_bytes: int = 64 << 20, chunk_s: float | None = None,
                 budget_bytes: int | None = None, can_format: str = "blf", metadata: Mapping[str, Any] | None = None,
                 attachments: Mapping[str, bytes] | None = None, queue_size: int = 8192, flush_s: float = 0.02):
        self._thread = None
        import_optional("mcap.writer", "mcap", "record")
        if can_format not in CAN_FORMATS:
            raise EdgeValueError(f"can_format must be one of {', '.join(CAN_FORMATS)}, got {can_format!r}")
        if not flush_s > 0 or queue_size < 1:
            raise EdgeValueError(f"flush_s must be > 0 s and queue_size >= 1, got {flush_s!r} and {queue_size!r}")
        if chunk_bytes <= 0 or (chunk_s is not None and not chunk_s > 0):
            raise EdgeValueError(f"chunk_bytes and chunk_s must be > 0, got {chunk_bytes!r} and {chunk_s!r}")
        if budget_bytes is not None and budget_bytes < chunk_bytes:
            raise EdgeValueError(f"budget_bytes ({budget_bytes}) must hold at least one chunk ({chunk_bytes} bytes); "
                                 "raise the budget or lower chunk_bytes")
        self.directory = os.fspath(directory)
        os.makedirs(self.directory, exist_ok=True)
        if any(n.startswith(CHUNK_PREFIX) for n in os.listdir(self.directory)):
            raise EdgeValueError(f"{self.directory} already holds a recording; give a new directory (nothing is "
                                 "overwritten)")
        self.chunk_bytes, self.chunk_s, self.budget_bytes = int(chunk_bytes), chunk_s, budget_bytes
        self.can_format = can_format
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.attachments = dict(attachments or {})
        self.drops: dict[str, int] = {}
        self._dropped = 0
        self.written = 0
        self.chunks_finished = 0
        self.chunks_deleted = 0
        self.error: BaseException | None = None
        self._items: collections.deque = collections.deque()   # append/popleft are atomic: no lock
        self._queue_size, self._flush_s = int(queue_size), float(flush_s)
        self._stop = threading.Event()
        self._next_index = 0
        self._thread = threading.Thread(target=self._run, name="edge-recorder", daemon=True)
        self._thread.start()

    # ---- the loop thread's side: one append each --------------------------------------------
    def _put(self, item: tuple) -> None:
        if len(self._items) < self._queue_size:
            self._items.append(item)
        else:
            topic = item[0]
            self.drops[topic] = self.drops.get(topic, 0) + 1
            self._dropped += 1

    def can_frame(self, msg: Any, t_s: float, rx: bool = True) -> None:
        """A CAN frame received (``rx``) or sent at ``t_s`` on the app's clock."""
        self._put(("can", t_s, msg, rx))

    def cycle(self, t_s: float, record: Any) -> None:
        """One control cycle's record (a dataclass or mapping: the tick, the estimate, the figures)."""
        self._put((CYCLE_TOPIC, t_s, record))

    def message(self, topic: str, t_s: float, payload: Any) -> None:
        """Any JSON-able payload (or dataclass) on ``topic`` (e.g. :data:`IMU_TOPIC`, :data:`SUMMARY_TOPIC`)."""
        self._put((topic, t_s, payload))

    def image(self, t_s: float, frame: np.ndarray, frame_id: str = "camera", seq: int | None = None,
              scale: int = 1) -> None:
        """A camera frame ((H, W) mono8 or (H, W, 3) rgb8 uint8) as a foxglove.RawImage, with the
        camera's ``seq`` and the ``scale`` it was downscaled by (1: full size) as extra fields. The
        pixels are copied: a camera may fill the same buffer with its next frame before the writer
        encodes this one."""
        self._put((CAMERA_TOPIC, t_s, ("image", frame_id, np.array(frame, copy=True, order="C"), seq, scale)))

    def recording_step(self, app: Any, step: Callable[[Any], Any] | None = None) -> Callable[[Any], Any]:
        """``app.step`` (or ``step``) wrapped to record each cycle: the tick, the step's wall-clock
        execution time, the app's output and, every cycle, the drops so far. The cycle's stamp is
        the app's clock as the step starts (what the app's own ``clock.now()`` reads first in it; on
        a simulated clock the whole step)."""
        inner = step or app.step
        now = app.clock.now
        perf = time.perf_counter

        def recorded(tick: Any) -> Any:
            t_s = now()
            started = perf()
            out = inner(tick)
            exec_s = perf() - started
            self._put((CYCLE_TOPIC, t_s, (tick, exec_s, out, self._dropped)))
            return out

        return recorded

    # ---- the writer thread ------------------------------------------------------------------
    def _open(self) -> _Chunk:
        chunk = _Chunk(self.directory, self._next_index, self.can_format, self.metadata, self.attachments)
        self._next_index += 1
        return chunk

    def _run(self) -> None:
        import can

        chunk = None
        frames = 0
        items, sleep = self._items, time.sleep
        try:
            chunk = self._open()
            while True:
                stopping = self._stop.is_set()   # read before draining: what was put before close() is written
                n = 0
                while items:
                    topic, t_s, *body = items.popleft()
                    n += 1
                    if n % _YIELD_EVERY == 0:
                        sleep(0)   # let a loop thread that woke up take the GIL now
                    if topic == "can":
                        msg, rx = body
                        chunk.can_log.on_message_received(can.Message(
                            timestamp=t_s, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                            is_error_frame=msg.is_error_frame, is_fd=msg.is_fd, dlc=msg.dlc, data=msg.data, is_rx=rx,
                            channel=msg.channel))
                        frames += rx
                        self.written += 1
                        continue
                    chunk.write(topic, t_s, self._payload(topic, t_s, body[0], frames))
                    self.written += 1
                    if topic == CYCLE_TOPIC:
                        frames = 0
                        chunk = self._rotate(chunk)
                if stopping:
                    break
                self._stop.wait(self._flush_s)
        except BaseException as exc:  # kept for close() to raise: the loop must not die of a full disk
            self.error = exc
            log.error("recorder stopped: %s", exc)
            # the loop keeps appending until the deque is full, then counts drops: its puts never block
        finally:
            if chunk is not None:
                try:
                    self._finish(chunk)
                except Exception as exc:
                    self.error = self.error or exc

    def _rotate(self, chunk: _Chunk) -> _Chunk:
        """After a cycle: ``chunk``, or a new one once it is over its size or age (looked at every
        ``_SIZE_EVERY`` cycles: the file's position is an lseek)."""
        chunk.cycles += 1
        if chunk.cycles % _SIZE_EVERY:
            return chunk
        if chunk.size() >= self.chunk_bytes or (
                self.chunk_s is not None and time.monotonic() - chunk.started >= self.chunk_s):
            self._finish(chunk)
            return self._open()
        return chunk

    @staticmethod
    def _payload(topic: str, t_s: float, body: Any, frames: int) -> Any:
        if topic == CYCLE_TOPIC and isinstance(body, tuple):
            tick, exec_s, out, drops = body
            return {"t_s": t_s, "frames_rx": frames, "tick": to_json(tick._asdict() if hasattr(tick, "_asdict") else tick),
                    "exec_s": exec_s, "drops": drops, "out": to_json(out)}
        if topic == CAMERA_TOPIC and isinstance(body, tuple) and body[:1] == ("image",):
            import base64

            _, frame_id, frame, seq, scale = body
            sec, nsec = divmod(_ns(t_s), 1_000_000_000)
            color = frame.ndim == 3
            return {"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id, "width": int(frame.shape[1]),
                    "height": int(frame.shape[0]), "encoding": "rgb8" if color else "mono8",
                    "step": int(frame.shape[1] * (3 if color else 1)), "seq": seq, "scale": scale,
                    "data": base64.b64encode(frame.tobytes()).decode()}
        payload = to_json(body)
        if isinstance(payload, dict):
            payload.setdefault("t_s", t_s)
            if topic == CYCLE_TOPIC:
                payload["frames_rx"] = frames   # what a replay hands this cycle's poll
        elif topic == CYCLE_TOPIC:
            payload = {"t_s": t_s, "frames_rx": frames, "out": payload}
        return payload

    def _finish(self, chunk: _Chunk) -> None:
        chunk.finish()
        self.chunks_finished += 1
        if self.budget_bytes is None:
            return
        chunks = finished_chunks(self.directory)
        sizes = [_dir_bytes(c) for c in chunks]
        while len(chunks) > 1 and sum(sizes) > self.budget_bytes:
            shutil.rmtree(chunks.pop(0))
            sizes.pop(0)
            self.chunks_deleted += 1

    # ---- lifecycle ---------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Items written, drops by topic, chunks finished and deleted."""
        return {"written": self.written, "drops": dict(self.drops), "chunks_finished": self.chunks_finished,
                "chunks_deleted": self.chunks_deleted}

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, finish the open chunk and stop the thread (within ``timeout_s``); raises
        the writer's error, if it had one. Safe to call twice."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout_s)
        if thread.is_alive():
            raise OperationError(f"the recorder did not finish writing within {timeout_s} s; the open chunk stays "
                                 f"{PART_SUFFIX} (the finished ones are complete)")
        if self.error is not None:
            raise OperationError(f"the recorder failed: {self.error}; the chunks finished before it are complete")


def _dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(path, n)) for n in os.listdir(path))


class RecordingBus:
    """A ``can.BusABC`` passed through, with every frame received or sent given to a :class:`Recorder`
    stamped on ``clock`` (the app's clock: the time the app's :class:`~edge.drivers.can_source.CanSource`
    stamps the frame's values with). Hand it to the app in place of the bus; the caller still owns
    (and shuts down) the bus itself."""

    def __init__(self, bus: Any, recorder: Recorder, clock: Any):
        self._bus, self._recorder, self._clock = bus, recorder, clock

    def recv(self, timeout: float | None = None) -> Any:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._recorder.can_frame(msg, self._clock.now())
        return msg

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout=timeout)
        self._recorder.can_frame(msg, self._clock.now(), rx=False)

    def __getattr__(self, name: str) -> Any:   # state, channel_info, shutdown...: the bus's own
        return getattr(self._bus, name)


def recording_attachments(mapping_path: str | None, dbc_path: str | None) -> dict[str, bytes]:
    """The mapping and DBC files' bytes by name (``mapping.json``, ``database.dbc``) for a recording."""
    out: dict[str, bytes] = {}
    for name, path in (("mapping.json", mapping_path), ("database.dbc", dbc_path)):
        if path:
            with open(path, "rb") as fh:
                out[name] = fh.read()
    return out
