"""An emulated Qualisys Track Manager (QTM) real-time server: the emulated Crazyflies as 6D rigid bodies,
for ``fcswarm mocap`` and the bridges' external positions in a rehearsal (docs/crazyflie.md §1.11).

It speaks the part of QTM's RT protocol (TCP, little endian; packets of ``size, type`` then the payload)
that a tracking client uses, packed with the layouts of the Qualisys SDK (``qtm_rt.packet``) so that the
vendor's own client reads it:

* on connect: the command string ``QTM RT Interface connected``;
* ``version 1.x``, ``qtmversion``, ``byteorder``: their answers;
* ``getparameters 6d`` (or ``all``): an XML packet naming each body (``The_6D/Body/Name``, in the order of
  the bodies in every frame);
* ``streamframes frequency:N 6d`` / ``allframes`` / ``frequencydivisor:N``: 6D frames from the next emulator
  tick on, at most one per tick; ``streamframes stop``; ``getcurrentframe 6d``: one frame;
* anything else: an error packet naming it.

A frame carries each body's position in mm and its rotation matrix (the identity: the emulated vehicles
keep yaw 0), both NaN for a body the cameras lose. What it reports of each body is the truth through the
scenario's positioning model (:class:`simworld.positioning.Estimator`: noise, delay, dropouts, which are
frames where the body is lost), as a camera system measures it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import selectors
import socket
import struct
import threading
from typing import Any
from xml.sax.saxutils import escape

import numpy as np

from fcswarm.config.positioning import Positioning
from fcswarm.errors import FcswarmError
from simworld.positioning import Estimator

log = logging.getLogger(__name__)

QTM_VERSION = "QTM Version is 2024.2 (fcswarm cfemu)"
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
LOST = (math.nan,) * 12


def _sdk() -> Any:
    """The Qualisys SDK's packet layouts (``qtm_rt.packet``)."""
    try:
        from qtm_rt import packet
    except ImportError:
        raise FcswarmError('the emulated motion capture needs qtm-rt: pip install -e ".[hw]"') from None
    return packet


class QtmServer:
    """Bodies ``names`` (rigid body names, the order of ``ids``, the agents' MAVLink ids that seed the
    model's draws) on ``host``:``port`` (0: the OS picks; :attr:`port` says which)."""

    def __init__(
        self,
        names: list[str],
        ids: list[int],
        model: Positioning,
        dt: float,
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        self._p = _sdk()
        self.names, self.dt = names, dt
        self.estimator = Estimator(dataclasses.replace(model, dropout=0.0), ids, dt)  # a dropout: NaN
        self.dropout = model.dropout
        self._rng = np.random.default_rng([model.seed, 0x51544D])  # "QTM": apart from the model's draws
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
        except OSError as exc:
            self.listener.close()
            raise FcswarmError(
                f"hardware.mocap.port {port}: cannot listen on tcp {host}:{port}: {exc.strerror}"
            ) from None
        self.listener.listen(8)
        self.port = int(self.listener.getsockname()[1])
        self._lock = threading.Lock()
        self._sending = threading.Lock()
        """One writer at a time: the emulator's frames and the server thread's answers share sockets."""
        self._clients: dict[socket.socket, bytearray] = {}
        self._streams: dict[socket.socket, tuple[int, int]] = {}
        """Streaming clients: (every how many ticks, the next tick)."""
        self._frame: bytes | None = None
        self._k = 0
        self.frames_sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="qtm", daemon=True)
        self._thread.start()

    # -- what the emulator calls ------------------------------------------------------------------

    def capture(self, t: float, p: np.ndarray) -> None:
        """One camera frame of the true positions ``p`` (N, 3) at emulator time ``t``: sent to every
        client streaming now."""
        zero = np.zeros_like(p)
        seen, _, _ = self.estimator.estimate(p, zero, zero)
        lost = self._rng.random(len(p)) < self.dropout
        bodies = [LOST if gone else (*(1000.0 * seen[i]).tolist(), *IDENTITY) for i, gone in enumerate(lost)]
        frame = self._data(round(t * 1e6), self._k, bodies)
        with self._lock:
            self._frame = frame
            due = [c for c, (every, at) in self._streams.items() if self._k >= at]
            for c in due:
                every, _ = self._streams[c]
                self._streams[c] = (every, self._k + every)
        for c in due:
            self._send(c, frame)
        self._k += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            for c in list(self._clients):
                c.close()
            self._clients.clear()
            self._streams.clear()
        self.listener.close()

    # -- packets ------------------------------------------------------------------------------------

    def _packet(self, kind: Any, payload: bytes) -> bytes:
        header = self._p.RTheader
        packed: bytes = header.pack(header.size + len(payload), kind.value)
        return packed + payload

    def _text(self, kind: Any, text: str) -> bytes:
        return self._packet(kind, text.encode() + b"\0")

    def _data(self, timestamp: int, number: int, bodies: list[tuple[float, ...]]) -> bytes:
        p = self._p
        count = p.RT6DComponent.format
        body = struct.Struct("<12f")  # RT6DBodyPosition (3 f) then RT6DBodyRotation (9 f)
        assert body.size == p.RT6DBodyPosition.format.size + p.RT6DBodyRotation.format.size
        content = count.pack(len(bodies), 0, 0) + b"".join(body.pack(*b) for b in bodies)
        component = p.RTComponentData.pack(
            p.RTComponentData.size + len(content),
            p.QRTComponentType.Component6d.value,
        )
        head = p.RTDataQRTPacket.pack(timestamp, number, 1)
        return self._packet(p.QRTPacketType.PacketData, head + component + content)

    def parameters(self) -> str:
        bodies = "".join(f"<Body><Name>{escape(n)}</Name><Enabled>true</Enabled></Body>" for n in self.names)
        return (
            f"<QTM_Parameters_Ver_1.25><The_6D><Bodies>{len(self.names)}</Bodies>{bodies}</The_6D>"
            "</QTM_Parameters_Ver_1.25>"
        )

    # -- the server thread ----------------------------------------------------------------------------

    def _serve(self) -> None:
        selector = selectors.DefaultSelector()
        selector.register(self.listener, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                for key, _ in selector.select(0.1):
                    if key.fileobj is self.listener:
                        with contextlib.suppress(OSError):
                            c, _ = self.listener.accept()
                            c.settimeout(0.2)
                            with self._lock:
                                self._clients[c] = bytearray()
                            selector.register(c, selectors.EVENT_READ)
                            hello = self._text(
                                self._p.QRTPacketType.PacketCommand, "QTM RT Interface connected"
                            )
                            self._send(c, hello)
                    else:
                        client: Any = key.fileobj
                        if not self._read(client):
                            selector.unregister(client)
                            self._drop(client)
        finally:
            selector.close()

    def _read(self, c: socket.socket) -> bool:
        try:
            data = c.recv(4096)
        except OSError:
            return False
        if not data:
            return False
        header = self._p.RTheader
        buf = self._clients.get(c)
        if buf is None:
            return False
        buf += data
        while len(buf) >= header.size:
            size, kind = header.unpack_from(buf)
            if size < header.size or size > 65536:
                return False  # not QTM's framing: hang up
            if len(buf) < size:
                break
            payload = bytes(buf[header.size : size])
            del buf[:size]
            if kind == self._p.QRTPacketType.PacketCommand.value:
                self._command(c, payload.rstrip(b"\0").decode(errors="replace").strip())
        return True

    def _command(self, c: socket.socket, text: str) -> None:
        types = self._p.QRTPacketType
        words = text.lower().split()
        reply: bytes | None
        if not words:
            reply = self._text(types.PacketError, "Parse error")
        elif words[0] == "version" and len(words) == 2:
            reply = self._text(types.PacketCommand, f"Version set to {words[1]}")
        elif words[0] == "qtmversion":
            reply = self._text(types.PacketCommand, QTM_VERSION)
        elif words[0] == "byteorder":
            reply = self._text(types.PacketCommand, "Byte order is little endian")
        elif words[0] == "getparameters" and {"6d", "all"} & set(words[1:]):
            reply = self._text(types.PacketXML, self.parameters())
        elif words[0] == "streamframes" and words[1:] == ["stop"]:
            with self._lock:
                self._streams.pop(c, None)
            reply = None
        elif words[0] == "streamframes" and len(words) >= 3 and words[2:] == ["6d"]:
            every = self._divisor(words[1])
            if every is None:
                reply = self._text(types.PacketError, f"Parse error: {words[1]}")
            else:
                with self._lock:
                    self._streams[c] = (every, self._k)
                reply = None
        elif words[0] == "getcurrentframe" and words[1:] == ["6d"]:
            with self._lock:
                frame = self._frame
            reply = frame if frame is not None else self._packet(types.PacketNoMoreData, b"")
        else:
            reply = self._text(types.PacketError, f"Command not supported by the emulated QTM: {text}")
        if reply is not None:
            self._send(c, reply)

    def _divisor(self, rate: str) -> int | None:
        """Every how many emulator ticks a stream of ``rate`` sends a frame (one per tick at most)."""
        if rate == "allframes":
            return 1
        name, _, value = rate.partition(":")
        try:
            number = float(value)
        except ValueError:
            return None
        if name == "frequency" and number > 0:
            return max(1, round(1.0 / (number * self.dt)))
        if name == "frequencydivisor" and number >= 1:
            return round(number)
        return None

    def _send(self, c: socket.socket, data: bytes) -> None:
        try:
            with self._sending:
                c.sendall(data)
                self.frames_sent += 1
        except OSError:  # gone, or stuck mid-frame: hang up (a torn frame would misalign the client)
            with self._lock:
                self._streams.pop(c, None)
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)  # the server thread sees the end and drops it

    def _drop(self, c: socket.socket) -> None:
        with self._lock:
            self._clients.pop(c, None)
            self._streams.pop(c, None)
        c.close()
