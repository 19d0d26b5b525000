"""A log replayed by the bulk path: the same `Replay` report as `vlsd.replay.run_replay`.

`BulkSession` is the daemon's `Session` (model, calibration, aggregator, loading stops) with a
`BulkPipeline` in place of its pipeline: the session is fed only the frames where something
happens, and counts the others as if it had seen them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from vlsd.aggregate import Published
from vlsd.bulk.frames import KIND_ERROR, KIND_OTHER, Frames, read_frames
from vlsd.bulk.pipeline import BulkPipeline
from vlsd.replay import Replay, summarise
from vlsd.session import Session, WindowEstimate


class BulkSession(Session):
    """A session fed a whole log at once (`feed_frames`), once."""

    def feed_frames(self, frames: Frames) -> Iterator[tuple[WindowEstimate, Published]]:
        """Every window of the log with its estimate and what was published after it, in order
        (what `feed` gives message by message)."""
        bulk = BulkPipeline(self.config)
        self._pipeline = cast(Any, bulk)
        fed = 0
        for msg in bulk.load(frames):
            fed += 1
            yield from self.feed(cast(can.Message, msg))
        self._messages += len(frames) - fed
        for key, kind in (("error_frames", KIND_ERROR), ("not_j1939", KIND_OTHER)):
            n = int(np.count_nonzero(frames.kind == kind))
            if n:
                self._not_fed[key] += n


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
