"""`vlsd fleet`'s per-log task on the bulk path: the trip rows of `vlsd.fleet.trips.log_trips`,
from the log's arrays.

The trips' own watch (`vlsd.fleet.trips._Watch`) reads every message; here what it reads is
found from the arrays: the power cycles (the session's rule over every message), the frames at
which it looks at the session's loading-stop count (once a second of frame time), and, at each
trip's end, the trip's first and latest time, its messages and the distance driven (CCVS1 speed
of any sender, held at most MAX_STEP_S). The session runs on the bulk path and is asked for its
count at exactly those frames; the truck's name and VIN go through the watch's own reader (the
address claims and BAM frames only), and the rows are built by `watch_rows`, as for
`log_trips`.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from vlsd.bulk.frames import KIND_J1939, Frames, decode, read_frames
from vlsd.bulk.pipeline import time_breaks
from vlsd.bulk.replay import BulkSession, collector_paused
from vlsd.fleet.trips import (
    _CLAIM_KEY,
    _TP_KEYS,
    MAX_STEP_S,
    PGN_VI,
    STOP_CHECK_S,
    FleetJob,
    _Watch,
    failed_row,
    watch_rows,
)
from vlsd.j1939.codec import Codec
from vlsd.session import POWER_CYCLE_GAP_S


def _checks(t: np.ndarray, cummax: np.ndarray, jumps: list[int], cycles: list[int]) -> list[int]:
    """The rows at which the watch looks at the loading-stop count: the first frame at or past
    STOP_CHECK_S after the last look, the clock set afresh at each power cycle (not a look).
    `cummax`: the running maximum of time, restarted at each backward jump (`time_breaks`)."""
    n = len(t)
    times = t.tolist()
    ends = [*jumps, n]  # where each stretch of the running maximum ends
    out: list[int] = []
    due = -math.inf
    pos, k, e = 0, 0, 0
    while pos < n:
        while ends[e] <= pos:
            e += 1
        j = pos if due == -math.inf else pos + int(np.searchsorted(cummax[pos : ends[e]], due))
        while k < len(cycles) and cycles[k] < pos:
            k += 1
        if k < len(cycles) and cycles[k] <= j:  # a power cycle first: the clock starts afresh
            c = cycles[k]
            due, pos = times[c] + STOP_CHECK_S, c + 1
            continue
        if j >= ends[e]:  # not within this stretch: its end is a jump, a power cycle
            pos = ends[e]
            continue
        out.append(j)
        due, pos = times[j] + STOP_CHECK_S, j + 1
    return out


class _Trips:
    """Closes the watch's trips at their rows, with the counts of the messages between."""

    def __init__(self, watch: _Watch, frames: Frames, cycles: list[int]) -> None:
        self.watch = watch
        self.t = frames.t
        self.start = 0
        ccvs1 = Codec.default().group("CCVS1")
        pgn = (frames.can_id >> 8) & 0x3FFFF
        rows = np.flatnonzero((pgn == ccvs1.pgn) & (frames.kind == KIND_J1939))
        data = frames.data[rows].copy()
        data[np.arange(8)[None, :] >= frames.length[rows][:, None]] = 0  # int.from_bytes
        speed = np.nan_to_num(decode(ccvs1, data)["speed_mps"], nan=0.0)
        # distance added at each CCVS1 frame: the speed before held since the frame before,
        # none for the first frame after a power cycle
        cycle_count = np.searchsorted(np.array(cycles, dtype=np.int64), rows, side="right")
        same = np.concatenate(([False], cycle_count[1:] == cycle_count[:-1]))
        step = np.minimum(np.diff(frames.t[rows], prepend=0.0), MAX_STEP_S)
        self.speed_rows = rows
        self.added = np.where(same, np.concatenate(([0.0], speed[:-1])) * step, 0.0)
        self.counts = same

    def close(self, row: int, why: str) -> None:
        trip = self.watch.trip
        first = self.start
        if row > first:
            trip.start_s = float(self.t[first])
            trip.end_s = float(self.t[first:row].max())
            trip.messages = row - first
            lo, hi = np.searchsorted(self.speed_rows, [first, row])
            steps = self.added[lo:hi][self.counts[lo:hi]]
            trip.distance_m = float(np.cumsum(steps)[-1]) if len(steps) else 0.0
            self.start = row
        self.watch.close(why)


def bulk_log_trips(path: str, job: FleetJob) -> list[dict[str, Any]]:
    """`log_trips` on the bulk path: the same rows."""
    try:
        session = job.session(BulkSession)
        frames, _ = read_frames(path, Counter())
        watch = _Watch(session)
        t = frames.t
        jumps, gaps, cummax, _ = time_breaks(t, POWER_CYCLE_GAP_S, at_least=True)
        cycles = sorted(jumps + gaps)
        checks = _checks(t, cummax, jumps, cycles)
        trips = _Trips(watch, frames, cycles)
        cycle_rows = set(cycles)
        seen = [0]

        def before(row: int) -> None:
            if row in cycle_rows:
                trips.close(row, "power cycle")
                return
            stops = session.loading_stops()
            if stops > seen[0]:
                seen[0] = stops
                trips.close(row, "loading stop")

        with collector_paused():
            for estimate, published in session.feed_frames(frames, before, [*cycles, *checks]):
                watch.add_window(estimate.t_end_s, estimate.reason is None, published)
        trips.close(len(frames), "end of log")
        _names(watch, frames)
        return watch_rows(path, watch, session.stats(), job)
    except Exception as exc:  # a bad log is a row, never the end of the batch
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [failed_row(path, text)]


def _names(watch: _Watch, frames: Frames) -> None:
    """The engine's NAME and the VIN, through the watch's own reader, from the frames that can
    carry them (address claims, BAM, Vehicle Identification)."""
    pgn = (frames.can_id >> 8) & 0x3FFFF
    key = pgn >> 8
    maybe = (key == _CLAIM_KEY) | np.isin(key, _TP_KEYS) | (pgn == PGN_VI)
    for row in np.flatnonzero(maybe & (frames.kind == KIND_J1939)).tolist():
        watch._read(float(frames.t[row]), int(frames.can_id[row]), frames.payload(row))
        if watch.name is not None and watch.vin is not None:
            return


__all__ = ["bulk_log_trips"]
