"""A log replayed by the bulk path: the same `Replay` report as `vlsd.replay.run_replay`.

`BulkSession` is the daemon's `Session` (model, calibration, aggregator, loading stops) with a
`BulkPipeline` in place of its pipeline: the session is fed only the frames where something
happens, and counts the others as if it had seen them.

The model runs on many windows at once (`LstmModel.predict` on MODEL_BATCH windows, about 5
times cheaper per window than one call each): the windows wait, and so does all the session
does to its aggregator and trip fit meanwhile (observations, new estimates, resets), in order;
then the masses are worked out together, the trip fit's samples and new loads taken in their
order on arrays (`TripFit.add_samples`), and everything waiting is done in its order, so the
aggregator sees what it would have seen. What cannot wait is known without it: the loading
stops, from a twin aggregator that sees only the observations (they depend on nothing else).
The masses differ from one window's call by rounding alone (about 1e-12 kg).
"""

from __future__ import annotations

import dataclasses
import gc
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from vlsd.aggregate import Aggregator, Published
from vlsd.bulk.frames import KIND_ERROR, KIND_J1939, KIND_OTHER, Frames, read_frames
from vlsd.bulk.pipeline import BulkPipeline, time_breaks
from vlsd.model import LstmModel
from vlsd.pipeline.core import MAX_TIMESTAMP_S, FitSample
from vlsd.pipeline.windows import Window
from vlsd.replay import Replay, summarise
from vlsd.session import POWER_CYCLE_GAP_S, PowerCycles, Session, WindowEstimate
from vlsd.tripfit import FitEstimate, TripFit

# windows per model call: numpy's per-call cost spread over them. Measured here with one OpenBLAS
# thread (what `vlsd replay` and `vlsd fleet` set), 591 windows of the shipped N4: 48 ms in
# batches of 64, 45 in 128, 44 in 256, 42 in one; a window one at a time ~356 us. With OpenBLAS's
# threads the CPU time of batches past 96 doubles (the threads spin), hence the setting.
MODEL_BATCH = 256
MAX_QUEUE = 4096  # calls waiting at most (a log without windows: its observations)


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


def masses(model: LstmModel, windows: list[np.ndarray]) -> list[float]:
    """The model's mass for each window, MODEL_BATCH at a time; NaN for a window with
    non-finite features (where `predict_one` refuses it)."""
    out = [math.nan] * len(windows)
    finite = [k for k, x in enumerate(windows) if np.isfinite(x).all()]
    for start in range(0, len(finite), MODEL_BATCH):
        rows = finite[start : start + MODEL_BATCH]
        batch = model.predict(np.stack([windows[k] for k in rows])).tolist()
        for k, mass in zip(rows, batch, strict=True):
            out[k] = mass
    return out


class _Moving:
    """Loading-stop looks in a row with nothing between them in the queue, each finding the truck
    not at a standstill: to the aggregator they are one look at the latest of their times (each
    such look only moves its clock forward and ends any standstill)."""

    __slots__ = ("real", "t_s", "speed_mps", "parking_brake")

    def __init__(
        self, real: Aggregator, t_s: float, speed_mps: float | None, parking_brake: float | None
    ) -> None:
        self.real = real
        self.t_s, self.speed_mps, self.parking_brake = t_s, speed_mps, parking_brake

    def __call__(self) -> None:
        self.real.observe(self.t_s, self.speed_mps, self.parking_brake)


class _Waiting:
    """The aggregator while windows wait for the model: what changes it waits too (`queue`),
    the loading stops are counted at once by a twin that sees only the observations; the rest
    is the aggregator's own (read after the queue is done)."""

    def __init__(self, aggregator: Aggregator, queue: list[Any]) -> None:
        self.real = aggregator
        self.queue = queue
        self.twin = Aggregator(aggregator.config)
        self._moving: _Moving | None = None

    @property
    def loading_stops(self) -> int:
        return self.twin.loading_stops

    def observe(self, t_s: float, speed_mps: float | None, parking_brake: float | None) -> None:
        twin, queue = self.twin, self.queue
        twin.observe(t_s, speed_mps, parking_brake)
        if twin._standstill_since is not None:  # at a standstill: the look itself waits
            queue.append(partial(self.real.observe, t_s, speed_mps, parking_brake))
            return
        moving = self._moving
        if moving is not None and queue and queue[-1] is moving:  # the run goes on
            moving.t_s = max(moving.t_s, t_s)
        else:
            self._moving = _Moving(self.real, t_s, speed_mps, parking_brake)
            queue.append(self._moving)

    def new_estimate(self) -> None:
        self.queue.append(self.real.new_estimate)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)


class _FitStep:
    """The samples one frame gave the trip fit (up to `end` of the session's waiting samples):
    taken together with the steps around them when the queue is done (`TripFit.add_samples`),
    then the aggregator told at this step's turn (`took`: it took a second; `fitted`: the fit
    after it)."""

    __slots__ = ("end", "took", "fitted")

    def __init__(self, end: int) -> None:
        self.end = end
        self.took = False
        self.fitted: FitEstimate | None = None


class _WaitingFit:
    """The trip fit while windows wait: its new loads wait in the same queue (this wrapper
    marks each)."""

    def __init__(self, fit: TripFit, queue: list[Any]) -> None:
        self.real = fit
        self.queue = queue

    def new_load(self) -> None:
        self.queue.append(self)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)


class BulkSession(Session):
    """A session fed a whole log at once (`feed_frames`), once."""

    _queue: list[Any]  # what waits for the model: windows and calls, in order
    _waiting: int  # windows among them

    def _estimates(self, windows: list[Window]) -> list[tuple[WindowEstimate, Published]]:
        """The windows wait for the model (`_done`); none is given back now."""
        if self.calibration is not None:  # the calibration's own path, a window at a time
            return super()._estimates(windows)
        self._queue.extend(windows)
        self._waiting += len(windows)
        return []

    def _fit_step(self, rows: list[FitSample]) -> None:
        """The trip fit's samples wait with the windows (not with a calibration's path)."""
        if self.calibration is not None:
            super()._fit_step(rows)
            return
        self._fit_samples.extend(rows)
        self._queue.append(_FitStep(len(self._fit_samples)))

    def _fit_ahead(self, queue: list[Any], fit: TripFit) -> None:
        """The trip fit's waiting samples, step by step, and its new loads, in order (the fit
        sees nothing else): each step's result kept on it for its turn in the queue."""
        samples = self._fit_samples
        steps: list[_FitStep] = []
        start = 0

        def run() -> None:
            nonlocal start
            if steps:
                ends = [step.end - start for step in steps]
                done = fit.add_samples(samples[start : steps[-1].end], ends)
                for step, (took, fitted) in zip(steps, done, strict=True):
                    step.took, step.fitted = took, fitted
                start = steps[-1].end
                steps.clear()

        for item in queue:
            if isinstance(item, _FitStep):
                steps.append(item)
            elif isinstance(item, _WaitingFit):
                run()
                fit.new_load()
        run()
        samples.clear()

    def _done(self) -> list[tuple[WindowEstimate, Published]]:
        """Everything waiting, in order: the windows with their masses, one model call per
        MODEL_BATCH of them; the trip fit's samples on arrays."""
        queue = self._queue
        fit = cast(_WaitingFit, self._fit).real
        self._fit_ahead(queue, fit)
        aggregator = self._aggregator
        windows = [w for w in queue if isinstance(w, Window)]
        mass = iter(masses(self.model, [self.main_inputs(w.x) for w in windows]))
        grade = self.grade_model
        grade_of: dict[int, float] = {}  # by window, where the grade model's mass is needed
        if grade is not None:
            on_grade = [w for w in windows if self.on_grade(w)]
            found = masses(grade, [w.x for w in on_grade])
            grade_of = {id(w): m for w, m in zip(on_grade, found, strict=True)}
        grade_mass = (grade_of.get(id(w), math.nan) for w in windows)
        out = []
        for item in queue:
            if isinstance(item, Window):
                out.append(self._estimate(item, next(mass), next(grade_mass)))
            elif isinstance(item, _FitStep):  # Session._fit_step, the fit's part done ahead
                if item.took:
                    aggregator.add_fit(item.fitted, fit.publishable(item.fitted))
                    self._fit_moved = True
            elif not isinstance(item, _WaitingFit):  # (a new load: done ahead)
                item()
        queue.clear()
        self._waiting = 0
        return out

    def feed_frames(
        self,
        frames: Frames,
        before: Callable[[int], None] | None = None,
        before_rows: Iterable[int] = (),
    ) -> Iterator[tuple[WindowEstimate, Published]]:
        """Every window of the log with its estimate and what was published after it, in order
        (what `feed` gives message by message): only the frames where something happens are
        fed, the others counted. `before(row)` is called just before each of `before_rows` would
        be fed, with the session as it then stands where a trip may end (a power cycle, or a
        loading stop since the last call: every window before has been given); elsewhere
        windows may still wait for the model (`loading_stops` is always up to date)."""
        aggregator, fit = self._aggregator, self._fit
        self._queue, self._waiting = [], 0
        self._fit_samples: list[FitSample] = []  # the trip fit's, waiting with the queue
        waiting = _Waiting(aggregator, self._queue)
        self._aggregator = cast(Any, waiting)
        self._fit = cast(Any, _WaitingFit(fit, self._queue))
        stops = 0  # the loading stops when the queue was last done
        bulk = BulkPipeline(self.config)
        carried = self.carried_offset()  # restored before (`restore_offset`), or nothing yet
        self._pipeline = cast(Any, bulk)
        if carried is not None:
            self.restore_offset(carried)
        self._fit_rows = bulk.keep_fit_samples()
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
        observed = bulk.observed_rows - hooked - cycles.rows
        plain = set(events).difference(hooked, cycles.rows)  # J1939, beginning no power cycle
        for row, kind, can_id, t_s in zip(rows, kinds, ids, t[rows].tolist(), strict=True):
            bulk.at(row)
            if row in observed:  # what `feed` does at a frame that changes nothing else
                self._messages += 1
                self._observe(t_s)
                continue
            if before is not None and row in hooked:
                if row in cycles.rows or waiting.loading_stops != stops:
                    yield from self._done()
                    stops = waiting.loading_stops
                before(row)
            data = frames.payload(row) if row in tp else b""
            if row in plain:  # what `feed` does at such a frame, without the message
                self._messages += 1
                out = self._estimates(self._fitted(bulk.feed(t_s, can_id, data)))
                self._observe(t_s)
                yield from out
            else:
                cycles.row = row
                yield from self.feed(cast(can.Message, _Msg(t_s, can_id, data, kind)))
            if self._waiting >= MODEL_BATCH or len(self._queue) >= MAX_QUEUE:
                yield from self._done()
                stops = waiting.loading_stops
        yield from self._done()
        self._aggregator, self._fit = aggregator, fit
        bulk.finish()
        self._messages += len(frames) - len(rows)
        for key, kind in (("error_frames", KIND_ERROR), ("not_j1939", KIND_OTHER)):
            n = int(np.count_nonzero(frames.kind == kind)) - kinds.count(kind)
            if n:
                self._not_fed[key] += n

    def loading_stops(self) -> int:
        """The loading stops recognised so far (`stats().loading_stops`, without the rest)."""
        return self._aggregator.loading_stops


MASS_REL_TOL = 1e-9  # what the batched model's rounding may move a mass (relative)


def difference(got: Any, want: Any, where: str = "") -> str | None:
    """Where two results (reports, rows, stats: dataclasses, dicts, sequences, numbers) differ
    by more than the batched model's rounding (MASS_REL_TOL, floats), else None."""
    if dataclasses.is_dataclass(got) and not isinstance(got, type):
        if type(got) is not type(want):
            return f"{where}: {type(got).__name__} against {type(want).__name__}"
        got, want = dataclasses.asdict(got), dataclasses.asdict(want)
    if isinstance(got, dict) and isinstance(want, dict):
        if got.keys() != want.keys():
            return f"{where}: keys {sorted(map(str, got))} against {sorted(map(str, want))}"
        found = (difference(got[k], want[k], f"{where}.{k}") for k in got)
        return next((d for d in found if d is not None), None)
    if isinstance(got, (list, tuple)) and isinstance(want, (list, tuple)):
        if len(got) != len(want) or type(got) is not type(want):
            return f"{where}: {len(got)} items against {len(want)}"
        pairs = enumerate(zip(got, want, strict=True))
        found = (difference(a, b, f"{where}[{k}]") for k, (a, b) in pairs)
        return next((d for d in found if d is not None), None)
    if isinstance(got, float) and isinstance(want, float):
        if got == want or (math.isnan(got) and math.isnan(want)):
            return None
        if math.isclose(got, want, rel_tol=MASS_REL_TOL, abs_tol=MASS_REL_TOL):
            return None
    elif type(got) is type(want) and got == want:
        return None
    return f"{where}: {got!r} against {want!r}"


@contextmanager
def collector_paused() -> Iterator[None]:
    """Python's cyclic garbage collector paused meanwhile (as it was after): a log's run makes
    objects by the hundred thousand and keeps most of them to its end, so the collector's passes
    found little and took up to a tenth of the run (bench/bulk.py); what they would have found
    is collected at its next pass."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()


def replay_bulk(path: str | Path, session: BulkSession) -> Replay:
    """The whole log through the bulk path, then the report (as `run_replay`)."""
    read: Counter[str] = Counter()
    with collector_paused():
        frames, fmt = read_frames(path, read)
        report = Replay(str(path), fmt, session.config)
        report.t_first_s = float(frames.t[0]) if len(frames) else None
        report.windows.extend(session.feed_frames(frames))
    report.summary = summarise(
        report.file, fmt, session.stats(), read, session.config, report.t_first_s
    )
    return report


__all__ = ["MODEL_BATCH", "BulkSession", "collector_paused", "difference", "masses", "replay_bulk"]
