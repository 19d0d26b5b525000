"""A log replayed by the bulk path: the same `Replay` report as `vlsd.replay.run_replay`.

`BulkSession` is the daemon's `Session` (model, calibration, aggregator, loading stops) with a
`BulkPipeline` in place of its pipeline: the session is fed only the frames where something
happens, and counts the others as if it had seen them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from vlsd.aggregate import Published
from vlsd.bulk.frames import KIND_ERROR, KIND_J1939, KIND_OTHER, Frames, read_frames
from vlsd.bulk.pipeline import BulkPipeline, time_breaks
from vlsd.pipeline.core import MAX_TIMESTAMP_S
from vlsd.replay import Replay, summarise
from vlsd.session import POWER_CYCLE_GAP_S, PowerCycles, Session, WindowEstimate


class _Msg:
    """What `Session.feed` reads of a message, for the frames the bulk run feeds it."""

    __slots__ = ("timestamp", "arbitration_id", "data", "is_error_frame", "is_extended_id")
    is_remote_frame = False

    def __init__(self, timestamp: float, can_id: int, data: bytes, kind: int) -> None:
        self.timestamp = timestamp
        self.arbitration_id = can_id
        self.data = data
        self.is_error_frame = kind == KIND_ERROR
        self.is_extended_id = kind == KIND_J1939


class _Cycles(PowerCycles):
    """The power cycles of a whole log, found beforehand: `new` answers for the row fed."""

    def __init__(self, rows: set[int]) -> None:
        super().__init__()
        self.rows = rows
        self.row = -1

    def new(self, t_s: float) -> bool:
        cycle = self.row in self.rows
        self.count += cycle
        return cycle


class BulkSession(Session):
    """A session fed a whole log at once (`feed_frames`), once."""

    def feed_frames(
        self,
        frames: Frames,
        before: Callable[[int], None] | None = None,
        before_rows: Iterable[int] = (),
    ) -> Iterator[tuple[WindowEstimate, Published]]:
        """Every window of the log with its estimate and what was published after it, in order
        (what `feed` gives message by message): only the frames where something happens are
        fed, the others counted. `before(row)` is called just before each of `before_rows` would
        be fed (with the session as it then stands)."""
        bulk = BulkPipeline(self.config)
        self._pipeline = cast(Any, bulk)
        events = bulk.prepare(frames)
        t = frames.t
        usable = np.flatnonzero((t >= 0.0) & (t <= MAX_TIMESTAMP_S))
        jumps, gaps, _, _ = time_breaks(t[usable], POWER_CYCLE_GAP_S, at_least=True)
        cycles = _Cycles(set(usable[jumps + gaps].tolist()))
        self._power_cycles = cycles
        hooked = set(before_rows)
        rows = sorted(cycles.rows.union(events, hooked))
        kinds = frames.kind[rows].tolist()
        ids = frames.can_id[rows].tolist()
        tp = bulk.tp_rows
        for row, kind, can_id, t_s in zip(rows, kinds, ids, t[rows].tolist(), strict=True):
            if before is not None and row in hooked:
                before(row)
            bulk.at(row)
            cycles.row = row
            data = frames.payload(row) if row in tp else b""
            yield from self.feed(cast(can.Message, _Msg(t_s, can_id, data, kind)))
        bulk.finish()
        self._messages += len(frames) - len(rows)
        for key, kind in (("error_frames", KIND_ERROR), ("not_j1939", KIND_OTHER)):
            n = int(np.count_nonzero(frames.kind == kind)) - kinds.count(kind)
            if n:
                self._not_fed[key] += n

    def loading_stops(self) -> int:
        """The loading stops recognised so far (`stats().loading_stops`, without the rest)."""
        return self._aggregator.loading_stops


def replay_bulk(path: str | Path, session: BulkSession) -> Replay:
    """The whole log through the bulk path, then the report (as `run_replay`)."""
    read: Counter[str] = Counter()
    frames, fmt = read_frames(path, read)
    report = Replay(str(path), fmt, session.config)
    report.t_first_s = float(frames.t[0]) if len(frames) else None
    report.windows.extend(session.feed_frames(frames))
    report.summary = summarise(
        report.file, fmt, session.stats(), read, session.config, report.t_first_s
    )
    return report


__all__ = ["BulkSession", "replay_bulk"]
