"""``edge_sim``: a python-can interface that works across processes without a kernel vcan.

Registered by entry point (``[project.entry-points."can.interface"] edge_sim``), so a driver opens it
unchanged with ``can.Bus(interface="edge_sim", channel="vehicle0")``. Every bus object binds a Unix
datagram socket in ``<root>/<channel>/``; ``send`` delivers a copy of the frame to every other socket
in that directory (a broadcast medium, like CAN), so peers in any process on the machine see each
other with no broker. ``root`` is ``$EDGE_SIM_CAN_DIR`` or ``<tmp>/edge_sim_can-<uid>``.

Frames carry id, flags (extended, remote, error, FD, BRS, ESI), DLC and data. Error frames are the
wire's way of saying bus-off (error class CAN_ERR_BUSOFF) and restart (CAN_ERR_RESTARTED), as
SocketCAN delivers them: a bus object that receives them also moves its :attr:`state` to
``BusState.ERROR`` / ``ACTIVE``, and its ``send`` raises ``CanOperationError`` while in bus-off.

Not modelled: arbitration, bit timing and bus load (frames are delivered in send order, instantly),
acknowledgement, error counters and error-passive. A receiver whose socket queue is full loses the
frame (counted in the sender's ``dropped``), as a CAN controller overruns; the sender never blocks.

Example::

    a = can.Bus(interface="edge_sim", channel="car")
    b = can.Bus(interface="edge_sim", channel="car")   # possibly in another process
    a.send(can.Message(arbitration_id=0x120, data=bytes(8))); b.recv(1.0)
"""

from __future__ import annotations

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

_HEADER = struct.Struct("<dIBB")  # timestamp, arbitration id, flags, dlc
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
    data = bytes(msg.data or b"")
    return _HEADER.pack(msg.timestamp or time.time(), msg.arbitration_id, flags, msg.dlc) + data


def decode_frame(raw: bytes, channel: str) -> Message:
    ts, arb_id, flags, dlc = _HEADER.unpack_from(raw)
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
        data=raw[_HEADER.size :],
        channel=channel,
        is_rx=True,
    )


class EdgeSimBus(BusABC):
    """A python-can bus over Unix datagram sockets in a shared directory (see the module docstring).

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
        self._sock: socket.socket | None = None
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
            self.path = os.path.join(self.directory, f"{os.getpid()}-{next(_counter)}-{id(self):x}.sock")
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sock.bind(self.path)
            sock.setblocking(False)
        except OSError as exc:
            raise can.CanInitializationError(f"edge_sim cannot bind a socket in {self.directory}: {exc}") from exc
        self._sock = sock
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ---- the medium --------------------------------------------------------------------------
    def _broadcast(self, raw: bytes) -> None:
        assert self._sock is not None
        # The peer list is read on every send (a few µs): caching on the directory's mtime would miss
        # a peer that joins within the file system's timestamp granularity.
        for name in os.listdir(self.directory):
            if not name.endswith(".sock"):
                continue
            path = os.path.join(self.directory, name)
            if path == self.path and not self.receive_own_messages:
                continue
            try:
                self._sock.sendto(raw, path)
            except BlockingIOError:
                self.dropped += 1  # the receiver's queue is full: it overruns, we do not block
            except (ConnectionRefusedError, FileNotFoundError):
                # A peer that died without unlinking its socket: tidy up so nobody sends there again.
                try:
                    os.unlink(path)
                except OSError:
                    pass
            except OSError as exc:
                if exc.errno not in (errno.ENOBUFS, errno.EAGAIN):
                    raise CanOperationError(f"edge_sim send to {path} failed: {exc}") from exc
                self.dropped += 1

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if self._sock is None:
            raise CanOperationError("edge_sim bus is shut down")
        if self._state == BusState.ERROR and not msg.is_error_frame:
            raise CanOperationError(f"edge_sim channel {self.channel}: controller is bus-off (ENOBUFS)", errno.ENOBUFS)
        self._broadcast(encode_frame(msg))

    def signal_error(self, error_class: int) -> None:
        """Put an error frame on the wire (e.g. ``CAN_ERR_BUSOFF``), as a failing controller would."""
        self.send(Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8)))

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._sock is None:
            raise CanOperationError("edge_sim bus is shut down")
        try:
            raw = self._sock.recv(_HEADER.size + 64)
        except BlockingIOError:
            if timeout == 0:
                return None, False
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return None, False
            raw = self._sock.recv(_HEADER.size + 64)
        msg = decode_frame(raw, self.channel)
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

    def fileno(self) -> int:
        if self._sock is None:
            return -1
        return self._sock.fileno()

    def shutdown(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
            try:
                os.unlink(self.path)
            except OSError:
                pass
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        root = default_root()
        try:
            channels = sorted(os.listdir(root))
        except OSError:
            channels = []
        return [{"interface": "edge_sim", "channel": c} for c in channels]
