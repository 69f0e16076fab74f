"""``edge_sim``: a python-can interface that works across processes without a kernel vcan.

Registered by entry point (``[project.entry-points."can.interface"] edge_sim``), so a driver opens it
unchanged with ``can.Bus(interface="edge_sim", channel="vehicle0")``. Every bus object listens on a
Unix stream socket in ``<root>/<channel>/``; ``send`` writes a copy of the frame (a fixed-size record)
to every other socket in that directory over a connection it keeps per peer (a broadcast medium,
like CAN), so peers in any process on the machine see each other with no broker. ``root`` is
``$EDGE_SIM_CAN_DIR`` or ``<tmp>/edge_sim_can-<uid>``. Stream rather than datagram sockets because
Linux caps a Unix datagram queue at ``net.unix.max_dgram_qlen`` (10 by default) frames; a stream
buffers by bytes (a few hundred frames per sender, about what a SocketCAN socket's receive buffer
holds).

Frames carry id, flags (extended, remote, error, FD, BRS, ESI), DLC and data (a remote frame: its DLC,
no data). Error frames are the wire's way of saying bus-off (error class CAN_ERR_BUSOFF) and restart
(CAN_ERR_RESTARTED), as SocketCAN delivers them: a bus object that receives them also moves its
:attr:`state` to ``BusState.ERROR`` / ``ACTIVE``, and its ``send`` raises ``CanOperationError`` while
in bus-off. python-can's own back-to-back suite passes on it (tests/peer/).

Not modelled: arbitration, bit timing and bus load (frames are delivered in send order, instantly),
acknowledgement, error counters and error-passive. Frames from one sender arrive in order; frames
from different senders are interleaved per read, not by send instant. A receiver whose buffer is full
loses the frame (counted in the sender's ``dropped``), as a CAN socket overruns; the sender does not
block.

Example::

    a = can.Bus(interface="edge_sim", channel="car")
    b = can.Bus(interface="edge_sim", channel="car")   # possibly in another process
    a.send(can.Message(arbitration_id=0x120, data=bytes(8))); b.recv(1.0)
"""

from __future__ import annotations

import collections
import contextlib
import errno
import itertools
import os
import select
import socket
import struct
import tempfile
import time
from typing import Any

import can
from can import BusABC, BusState, CanOperationError, Message

CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100

# timestamp, arbitration id, flags, DLC, data length, padding. DLC and length apart: a remote frame asks
# for DLC bytes and carries none (python-can's dlc is the byte count, up to 64 for CAN FD).
_HEADER = struct.Struct("<dIBBBx")
RECORD_SIZE = _HEADER.size + 64  # fixed-size records keep the stream aligned without a length prefix
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = 1, 2, 4, 8, 16, 32
_counter = itertools.count()


def default_root() -> str:
    return os.environ.get("EDGE_SIM_CAN_DIR") or os.path.join(tempfile.gettempdir(), f"edge_sim_can-{os.getuid()}")


def encode_frame(msg: Message) -> bytes:
    flags = (
        (_F_EXT if msg.is_extended_id else 0)
        | (_F_RTR if msg.is_remote_frame else 0)
        | (_F_ERR if msg.is_error_frame else 0)
        | (_F_FD if msg.is_fd else 0)
        | (_F_BRS if msg.bitrate_switch else 0)
        | (_F_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data or b"")[:64]
    dlc = len(data) if msg.dlc is None else min(int(msg.dlc), 64)
    return _HEADER.pack(msg.timestamp or time.time(), msg.arbitration_id, flags, dlc, len(data)) + data.ljust(64, b"\0")


def decode_frame(raw: bytes, channel: str) -> Message:
    _, arb_id, flags, dlc, length = _HEADER.unpack_from(raw)
    return Message(
        timestamp=time.time(),  # receive time, as SocketCAN stamps frames
        arbitration_id=arb_id,
        is_extended_id=bool(flags & _F_EXT),
        is_remote_frame=bool(flags & _F_RTR),
        is_error_frame=bool(flags & _F_ERR),
        is_fd=bool(flags & _F_FD),
        bitrate_switch=bool(flags & _F_BRS),
        error_state_indicator=bool(flags & _F_ESI),
        dlc=dlc,
        data=raw[_HEADER.size : _HEADER.size + length],
        channel=channel,
        is_rx=True,
    )


class EdgeSimBus(BusABC):
    """A python-can bus over Unix stream sockets in a shared directory (see the module docstring).

    ``channel`` names the medium (default ``"vcan0"``); ``root`` overrides the directory;
    ``receive_own_messages`` also delivers a bus object's frames to itself.
    """

    def __init__(
        self,
        channel: Any = "vcan0",
        *,
        root: str | None = None,
        receive_own_messages: bool = False,
        can_filters: Any = None,
        **kwargs: Any,
    ):
        self._listener: socket.socket | None = None
        self._inbound: dict[socket.socket, bytearray] = {}
        self._outbound: dict[str, socket.socket] = {}
        self._rx: collections.deque[bytes] = collections.deque()
        self.channel = str(channel or "vcan0")
        self.channel_info = f"edge_sim channel {self.channel}"
        if os.sep in self.channel or self.channel.startswith("."):
            raise can.CanInitializationError(f"edge_sim channel must be a plain name, got {self.channel!r}")
        self.directory = os.path.join(root or default_root(), self.channel)
        self.receive_own_messages = bool(receive_own_messages)
        self.dropped = 0
        self._state = BusState.ACTIVE
        try:
            os.makedirs(self.directory, mode=0o700, exist_ok=True)
            self.path = os.path.join(self.directory, f"{os.getpid()}-{next(_counter)}.sock")
            if len(self.path.encode()) > 107:  # sockaddr_un.sun_path is 108 bytes with the NUL
                raise OSError(errno.ENAMETOOLONG, f"socket path {self.path!r} is longer than 107 bytes; set EDGE_SIM_CAN_DIR or root= to a shorter directory")
            if os.path.exists(self.path):  # left by a dead process that had our pid: stale
                os.unlink(self.path)
            listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            listener.bind(self.path)
            listener.listen(128)
            listener.setblocking(False)
        except OSError as exc:
            raise can.CanInitializationError(f"edge_sim cannot bind a socket in {self.directory}: {exc}") from exc
        self._listener = listener
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ---- the medium: one stream connection per (sender, receiver), fixed-size records ----------
    def _connection(self, path: str) -> socket.socket | None:
        conn = self._outbound.get(path)
        if conn is not None:
            return conn
        conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            conn.connect(path)
        except (ConnectionRefusedError, FileNotFoundError):
            conn.close()
            # A peer that died without unlinking its socket: tidy up so nobody sends there again.
            with contextlib.suppress(OSError):
                os.unlink(path)
            return None
        except OSError:
            conn.close()
            return None
        conn.setblocking(False)
        self._outbound[path] = conn
        return conn

    def _broadcast(self, record: bytes) -> None:
        # The peer list is read on every send (a few µs): caching on the directory's mtime would miss
        # a peer that joins within the file system's timestamp granularity.
        for name in os.listdir(self.directory):
            if not name.endswith(".sock"):
                continue
            path = os.path.join(self.directory, name)
            if path == self.path:
                if self.receive_own_messages:
                    self._rx.append(record)
                continue
            conn = self._connection(path)
            if conn is None:
                continue
            try:
                sent = conn.send(record, socket.MSG_NOSIGNAL)
            except BlockingIOError:
                self.dropped += 1  # the receiver's buffer is full: it overruns, we do not block
                continue
            except OSError:  # the peer went away
                conn.close()
                del self._outbound[path]
                continue
            if sent < len(record):
                # Rare: a partial write into a nearly full buffer. Finish the record (records are
                # fixed-size, the stream must stay aligned) or give up on this peer.
                try:
                    conn.settimeout(0.1)
                    conn.sendall(record[sent:], socket.MSG_NOSIGNAL)
                    conn.setblocking(False)
                except OSError:
                    conn.close()
                    del self._outbound[path]

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if self._listener is None:
            raise CanOperationError("edge_sim bus is shut down")
        if self._state == BusState.ERROR and not msg.is_error_frame:
            raise CanOperationError(f"edge_sim channel {self.channel}: controller is bus-off (ENOBUFS)", errno.ENOBUFS)
        self._broadcast(encode_frame(msg))

    def signal_error(self, error_class: int) -> None:
        """Put an error frame on the wire (e.g. ``CAN_ERR_BUSOFF``), as a failing controller would."""
        self.send(Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8)))

    def _pump(self) -> None:
        """Accept new senders and move every complete record waiting in the kernel into ``_rx``."""
        assert self._listener is not None
        while True:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                break
            conn.setblocking(False)
            self._inbound[conn] = bytearray()
        for conn, buf in list(self._inbound.items()):
            while True:
                try:
                    chunk = conn.recv(65536)
                except BlockingIOError:
                    break
                except OSError:
                    chunk = b""
                if not chunk:  # the sender closed: drop any partial record with it
                    conn.close()
                    del self._inbound[conn]
                    break
                buf += chunk
            n = len(buf) - len(buf) % RECORD_SIZE
            for i in range(0, n, RECORD_SIZE):
                self._rx.append(bytes(buf[i : i + RECORD_SIZE]))
            del buf[:n]

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._listener is None:
            raise CanOperationError("edge_sim bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if not self._rx:
                self._pump()
            if self._rx:
                break
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None, False
            select.select([self._listener, *self._inbound], [], [], remaining)
        msg = decode_frame(self._rx.popleft(), self.channel)
        if msg.is_error_frame:
            if msg.arbitration_id & CAN_ERR_RESTARTED:
                self._state = BusState.ACTIVE
            elif msg.arbitration_id & CAN_ERR_BUSOFF:
                self._state = BusState.ERROR
        return msg, False

    @property
    def state(self) -> BusState:
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        self._state = new_state

    def shutdown(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            for conn in [*self._inbound, *self._outbound.values()]:
                conn.close()
            self._inbound.clear()
            self._outbound.clear()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        root = default_root()
        try:
            channels = sorted(os.listdir(root))
        except OSError:
            channels = []
        return [{"interface": "edge_sim", "channel": c} for c in channels]
