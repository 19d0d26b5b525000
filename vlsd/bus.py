"""python-can buses the way vlsd opens them, and frames sent at their recorded pace.

`open_bus` takes its settings from its arguments only: `ignore_config=True`, so python-can does
not merge `/etc/can.conf`, `~/.canrc` or `CAN_*` variables into them. `paced` is the one pacing
loop (the simulator's `--send`, `vlsd replay --send` and `vlsd demo` all send through it).
"""

from __future__ import annotations

import copy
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


def send_paced(
    bus: can.BusABC,
    messages: Iterable[can.Message],
    rate: float = 1.0,
    keep_timestamps: bool = False,
) -> int:
    """`paced` to the end; returns the count of messages sent or passed."""
    return sum(1 for _ in paced(bus, messages, rate, keep_timestamps))


__all__ = ["open_bus", "paced", "send_paced"]
