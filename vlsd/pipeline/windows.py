"""Resampling onto the fixed grid (10 Hz by default) and the windows built from its samples.

The grid's ticks come from frame time only: a frame at t_s makes due every tick at or before it.
Accepted samples fill a buffer; a full buffer is a `Window`, and the buffer moves on by one hop.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

# The columns of `Window.aux`: wheel speed's slope and the accelerometer (VDC2 or ACCS), m/s2;
# a pipeline with a grade input adds a third, the accelerometer averaged (vlsd.pipeline.grade).
AUX = ("wheel_accel_mps2", "sensed_accel_mps2")


@dataclass
class Window:
    """An accepted window: `x` is (window_len, len(FEATURES)) in FEATURES' units; `aux` is
    (window_len, len(AUX)): the accelerations the trip fit reads (NaN where not held)."""

    t_start_s: float
    t_end_s: float
    x: np.ndarray
    flags: frozenset[str] = frozenset()  # flag-only gate reasons met inside the window
    aux: np.ndarray | None = None
    # the accelerometer's offset the grade column was made with (m/s2; NaN: none, or not known)
    offset_mps2: float = math.nan


class Grid:
    """The sample ticks k * dt, driven by frame times."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self._next: int | None = None

    def due(self, t_s: float) -> Iterator[float]:
        """The ticks up to and including t_s not yet given (none on the first frame after a
        restart: the grid starts at the next tick)."""
        if self._next is None:
            self._next = math.floor(t_s / self.dt) + 1
            return
        while self._next * self.dt <= t_s:
            yield self._next * self.dt
            self._next += 1

    def restart(self) -> None:
        self._next = None


class WindowBuffer:
    """Consecutive accepted samples; every `hop_len` of them past `window_len` make a Window.
    A row's first `width` values are the window's `x`, the rest its `aux`."""

    def __init__(self, window_len: int, hop_len: int, dt: float, width: int | None = None) -> None:
        self.width = width
        self.window_len = window_len
        self.hop_len = hop_len
        self.dt = dt
        self._rows: list[tuple[float, ...]] = []
        self._flags: list[str] = []  # per buffered sample: flag-only reason or ""
        self._t0 = 0.0
        # the first rows of `_rows` as an array: the last window's, less the hop (None: none)
        self._held: np.ndarray | None = None

    def add(self, t: float, row: tuple[float, ...], flag: str) -> Window | None:
        if not self._rows:
            self._t0 = t
        self._rows.append(row)
        self._flags.append(flag)
        if len(self._rows) < self.window_len:
            return None
        # only the rows since the last window into an array (in one pass: half the cost of
        # np.asarray on a list of tuples), after the ones it left
        held = self._held
        new = self._rows if held is None else self._rows[len(held) :]
        values = itertools.chain.from_iterable(new)
        fresh = np.fromiter(values, np.float64, len(new) * len(row)).reshape(len(new), len(row))
        rows = fresh if held is None else np.concatenate([held, fresh])
        flags = frozenset(f for f in self._flags if f)
        w = self.width
        if w is None:
            window = Window(self._t0, t, rows, flags)
        else:
            window = Window(self._t0, t, np.ascontiguousarray(rows[:, :w]), flags, rows[:, w:])
        del self._rows[: self.hop_len]
        del self._flags[: self.hop_len]
        self._held = rows[self.hop_len :]
        self._t0 += self.hop_len * self.dt
        return window

    def end(self) -> None:
        """A refused sample or a gap: the next window starts afresh."""
        self._rows.clear()
        self._flags.clear()
        self._held = None


__all__ = ["AUX", "Grid", "Window", "WindowBuffer"]
