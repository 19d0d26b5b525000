"""python-can buses the way vlsd opens them, and frames sent at their recorded pace.

`open_bus` takes its settings from its arguments only: `ignore_config=True`, so python-can does
not merge `/etc/can.conf`, `~/.canrc` or `CAN_*` variables into them. `paced` is the one pacing
loop (the simulator's `--send`, `vlsd replay --send` and `vlsd demo` all send through it).

SocketCAN's receive queue: `set_receive_buffer` asks for a buffer (SO_RCVBUFFORCE where the
process may, else SO_RCVBUF, which the kernel caps at net.core.rmem_max; the kernel doubles the
value asked for, for its bookkeeping, socket(7)). `kernel_drops` reads the socket's drop count,
the frames the kernel threw away because the queue was full: the counter SO_RXQ_OVFL would
attach to each frame, read here with getsockopt(SO_MEMINFO) (SK_MEMINFO_DROPS, Linux
linux/sock_diag.h), because python-can's socketcan receive asks for one ancillary item (the
timestamp) and asserts it gets exactly one. `BusHealth` turns error frames
(linux/can/error.h) into the controller's state, so that a change is logged once.
"""

from __future__ import annotations

import contextlib
import copy
import socket
import struct
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import can

from vlsd.errors import DataError, UsageError, VlsdError


def open_bus(
    interface: str,
    channel: str | None,
    bitrate: int | None = None,
    can_filters: Sequence[dict[str, Any]] | None = None,
    **options: Any,
) -> can.BusABC:
    """A python-can bus from these options only, with receive filters (`can_filters`, applied
    by the kernel on SocketCAN); other keyword options go to the interface as they are."""
    kwargs: dict[str, Any] = {"interface": interface, "ignore_config": True, **options}
    if channel is not None:
        kwargs["channel"] = channel
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    if can_filters is not None:
        kwargs["can_filters"] = list(can_filters)
    try:
        return can.Bus(**kwargs)
    except (can.CanInterfaceNotImplementedError, NotImplementedError, ImportError) as exc:
        raise UsageError(
            f"cannot open bus: expected a python-can interface such as socketcan or virtual, "
            f"but got {interface!r} ({exc})"
        ) from None
    except (can.CanError, OSError, ValueError) as exc:
        raise VlsdError(f"cannot open {interface} bus {channel!r}: {exc}") from None


SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = 55  # linux/asm-generic/socket.h
SK_MEMINFO_VARS = 9  # linux/sock_diag.h: SK_MEMINFO_DROPS is the last
# What one queued CAN frame costs the receive buffer (its skb's truesize): measured on Linux 6.1
# as the stock 212,992-byte buffer holding 277-278 frames.
FRAME_COST_BYTES = 768


def _socket(bus: can.BusABC) -> socket.socket | None:
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) else None


def set_receive_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Ask for an `nbytes` receive buffer; returns what the kernel granted (None: no socket)."""
    sock = _socket(bus)
    if sock is None:
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except OSError:  # not privileged (CAP_NET_ADMIN): capped at net.core.rmem_max
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def kernel_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped for a full receive queue since the socket opened (None where
    the bus has no socket or the kernel cannot say)."""
    sock = _socket(bus)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * SK_MEMINFO_VARS)
    except OSError:
        return None
    if len(raw) < 4 * SK_MEMINFO_VARS:
        return None
    return int(struct.unpack_from(f"{SK_MEMINFO_VARS}I", raw)[SK_MEMINFO_VARS - 1])


# linux/can/error.h: error classes in the id, controller state in data[1]
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_WARNING = 0x04 | 0x08  # RX or TX error counter reached the warning level
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20  # RX or TX error passive
CAN_ERR_CRTL_ACTIVE = 0x40  # back to error active
ERROR_ACTIVE = "error-active"
ERROR_WARNING = "error-warning"
ERROR_PASSIVE = "error-passive"
BUS_OFF = "bus-off"


class BusHealth:
    """The CAN controller's state from its error frames."""

    def __init__(self) -> None:
        self.state = ERROR_ACTIVE

    def feed(self, msg: can.Message) -> str | None:
        """Take one error frame; the new state when this frame changes it, else None."""
        cls = msg.arbitration_id
        data = bytes(msg.data)
        new = self.state
        if cls & CAN_ERR_BUSOFF:
            new = BUS_OFF
        elif cls & CAN_ERR_RESTARTED:
            new = ERROR_ACTIVE
        elif cls & CAN_ERR_CRTL and len(data) > 1:
            if data[1] & CAN_ERR_CRTL_PASSIVE:
                new = ERROR_PASSIVE
            elif data[1] & CAN_ERR_CRTL_WARNING:
                new = ERROR_WARNING
            elif data[1] & CAN_ERR_CRTL_ACTIVE:
                new = ERROR_ACTIVE
        if new == self.state:
            return None
        self.state = new
        return new


def paced(
    bus: can.BusABC,
    messages: Iterable[can.Message],
    rate: float = 1.0,
    keep_timestamps: bool = False,
) -> Iterator[can.Message]:
    """Send each message at its recorded pace (`rate` times real time, like canplayer) and pass
    it on. Error frames are passed on unsent. `keep_timestamps` sends the recorded times along (a
    python-can `virtual` bus opened with `preserve_timestamps=True` hands them to its receivers:
    truck time faster than wall time); otherwise the bus stamps them."""
    start_wall = time.monotonic()
    start_t: float | None = None
    for msg in messages:
        if start_t is None:
            start_t = msg.timestamp
        delay = start_wall + (msg.timestamp - start_t) / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if not msg.is_error_frame:
            out = copy.copy(msg)  # the frame as recorded, sent from here, stamped by the bus
            out.timestamp = msg.timestamp if keep_timestamps else 0.0
            out.channel, out.is_rx = None, False
            try:
                bus.send(out)
            except (can.CanError, OSError) as exc:
                raise DataError(f"cannot send to the bus: {exc}") from None
        yield msg


__all__ = [
    "BusHealth",
    "kernel_drops",
    "open_bus",
    "paced",
    "set_receive_buffer",
]
