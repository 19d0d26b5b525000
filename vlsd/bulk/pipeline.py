"""The streaming pipeline's semantics over a whole log at once: the same windows, counts and
reasons as `vlsd.pipeline.Pipeline` fed the same frames one by one.

What the pipeline does per frame splits into what arrays can do and what they cannot:

- Time: the backward jumps (which forget everything held), the gaps, and the 10 Hz ticks with
  the frame that makes each due, from the timestamps with running maxima and `searchsorted`.
- Signals: each tracked signal's state (value, when it was last valid or "not available", the
  source it is locked to) after each frame offered to it, as a `History`. The state of one
  signal depends only on the frames offered to it, so each is worked out on its own: by arrays
  where one sender alone gives valid values (the lock can never move), else by the pipeline's own
  `Signal.offer` in a loop over that signal's frames only. The wheel speed always takes the loop
  (`Signals.offer`: its jump check and the acceleration derived from it), at its 10-20 Hz.
- Everything else stays the pipeline's own code, run only at the frames where something
  happens ("events"): at each tick the histories are loaded into the pipeline's `Signal`s and its
  own `_sample` runs the gate and fills the windows; BAM frames go through its `_apply` (EC1's
  reference torque); `latest` and `new_load` serve the session's loading-stop watch.

`BulkPipeline` stands in for the pipeline inside a `vlsd.session.Session` (see
`vlsd.bulk.replay`), so the model, the aggregator and the loading stops are the session's own.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from vlsd.bulk.frames import KIND_J1939, Frames, decode
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_TP_CM, PGN_TP_DT
from vlsd.pipeline.config import GEAR_RATIO_TOLERANCE, PipelineConfig
from vlsd.pipeline.core import (
    BACKWARD_TOLERANCE_S,
    MAX_TIMESTAMP_S,
    FitSample,
    Pipeline,
    PipelineStats,
)
from vlsd.pipeline.gate import DRIVELINE, MIN_RATIO_SPEED_MPS, REQUIRED
from vlsd.pipeline.grade import AccelOffset
from vlsd.pipeline.signals import (
    MAX_ACCEL_MISMATCH_MPS2,
    NO_SOURCE,
    SENSED_MEAN,
    MeanSignal,
    Signal,
)
from vlsd.pipeline.windows import Window

CHUNK = 1 << 16  # frames looked at per step while searching for backward jumps
NEG_INF = -math.inf


@dataclass
class History:
    """One signal's state after each frame offered to it: `idx` the frame (position among the
    frames fed), `seg` the number of backward jumps before it; a state of an earlier segment
    reads as forgotten (`Signal.forget`) where `forgets`."""

    signal: Signal
    forgets: bool = True
    idx: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    # arrays, or lists while a loop records them
    seg: np.ndarray | list[int] = field(default_factory=list)
    value: np.ndarray | list[float] = field(default_factory=list)
    t_valid: np.ndarray | list[float] = field(default_factory=list)
    t_missing: np.ndarray | list[float] = field(default_factory=list)
    sa: np.ndarray | list[int] = field(default_factory=list)
    first_valid: int | None = None  # the frame of the first valid value (valid_from not empty)

    def recorder(self) -> Callable[[], None]:
        """A call that records the signal's state as it stands (once per offer: the lists
        looked up once)."""
        s = self.signal
        value, t_valid, t_missing, sa = (
            cast(list, self.value).append,
            cast(list, self.t_valid).append,
            cast(list, self.t_missing).append,
            cast(list, self.sa).append,
        )

        def record() -> None:
            value(s.value)
            t_valid(s.t_valid)
            t_missing(s.t_missing)
            sa(s.sa)

        return record

    def columns(
        self, pos: np.ndarray, seg: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The signal's value, t_valid, t_missing and sa after its first `pos` offers, in
        segment `seg`, for each of many (pos, seg)."""
        if not len(self.idx):
            n = len(pos)
            return np.zeros(n), np.full(n, NEG_INF), np.full(n, NEG_INF), np.full(n, NO_SOURCE)
        p = np.maximum(pos - 1, 0)
        none = pos == 0
        forgot = none | (self.forgets & (np.asarray(self.seg)[p] != seg))
        value = np.where(none, 0.0, np.asarray(self.value)[p])
        t_valid = np.where(forgot, NEG_INF, np.asarray(self.t_valid)[p])
        t_missing = np.where(forgot, NEG_INF, np.asarray(self.t_missing)[p])
        sa = np.where(forgot, NO_SOURCE, np.asarray(self.sa)[p])
        return value, t_valid, t_missing, sa

    def states(self, pos: np.ndarray, seg: np.ndarray) -> list[tuple[float, float, float, int]]:
        """`columns` as one (value, t_valid, t_missing, sa) per (pos, seg)."""
        columns = [c.tolist() for c in self.columns(pos, seg)]
        return list(zip(*columns, strict=True))


@dataclass
class _Offers:
    """The frames offered to one signal: position, time, sender, value (NaN: none)."""

    idx: np.ndarray
    t: np.ndarray
    sa: np.ndarray
    v: np.ndarray
    seg: np.ndarray


def _senders(sa: np.ndarray) -> np.ndarray:
    """The source addresses (0-255) among `sa`, ascending (np.unique, by counting)."""
    return np.flatnonzero(np.bincount(sa, minlength=256))


def _vectorised(h: History, o: _Offers) -> None:
    """The history where one sender alone gives valid values: the signal locks to it on its
    first valid value after each jump and never moves; "not available" counts from it, or from
    anyone while nothing is locked."""
    n = len(o.idx)
    valid = ~np.isnan(o.v)
    pos = np.arange(n)
    senders = _senders(o.sa[valid])
    only = int(senders[0]) if len(senders) else NO_SOURCE
    seg_start = np.searchsorted(o.seg, o.seg, side="left")
    last_valid = np.maximum.accumulate(np.where(valid, pos, -1))
    in_seg = last_valid >= seg_start
    before = np.concatenate(([-1], last_valid[:-1]))  # the last valid one before each offer
    locked_before = before >= seg_start
    counts = ~valid & ((o.sa == only) | ~locked_before)
    last_missing = np.maximum.accumulate(np.where(counts, pos, -1))
    lv = np.maximum(last_valid, 0)
    lm = np.maximum(last_missing, 0)
    h.idx = o.idx
    h.seg = o.seg
    h.value = np.where(last_valid >= 0, o.v[lv], 0.0)
    h.t_valid = np.where(in_seg, o.t[lv], NEG_INF)
    h.t_missing = np.where(last_missing >= seg_start, o.t[lm], NEG_INF)
    h.sa = np.where(in_seg, only, NO_SOURCE)
    s = h.signal
    if isinstance(s, MeanSignal):  # its value: the mean over its span at each valid one
        h.value = np.where(last_valid >= 0, _span_means(o, valid, s.span_s)[lv], 0.0)
    s.valid_from.update(senders.tolist())
    s.missing_from.update(_senders(o.sa[~valid]).tolist())
    if valid.any():
        s.peak = max(s.peak, float(o.v[valid].max()))
        h.first_valid = int(o.idx[valid][0])


def _ordered(o: _Offers) -> bool:
    """Whether the valid values' times never go back within a segment (what `_span_means`
    needs; a log's reordered frames take the pipeline's own loop)."""
    valid = ~np.isnan(o.v)
    t, seg = o.t[valid], o.seg[valid]
    return bool(np.all((np.diff(t) >= 0) | (np.diff(seg) != 0)))


def _span_means(o: _Offers, valid: np.ndarray, span_s: float) -> np.ndarray:
    """`MeanSignal`'s value after each valid offer (one sender, times in order within each
    segment): the mean of the valid values in (t - span_s, t] of its segment, summed in the
    same order as the deque's (adding 0.0 changes no sum), so equal to the streaming one."""
    out = np.zeros(len(o.v))
    pos = np.flatnonzero(valid)
    if not len(pos):
        return out
    t, v, seg = o.t[pos], o.v[pos], o.seg[pos]
    q = np.arange(len(pos))
    start = np.empty(len(pos), np.int64)
    bounds = np.flatnonzero(np.diff(seg)) + 1  # times go back only between segments
    for a, b in zip([0, *bounds.tolist()], [*bounds.tolist(), len(pos)], strict=True):
        start[a:b] = a + np.searchsorted(t[a:b], t[a:b] - span_s, side="right")
    total = np.zeros(len(pos))
    for m in range(int((q - start).max()) + 1):
        k = start + m
        total = total + np.where(k <= q, v[np.minimum(k, q)], 0.0)
    out[pos] = total / (q - start + 1)
    return out


def time_breaks(
    t: np.ndarray, gap_s: float, at_least: bool = False
) -> tuple[list[int], list[int], np.ndarray, float | None]:
    """Where frame times break: backward jumps (earlier than the latest time so far by more
    than BACKWARD_TOLERANCE_S, which start afresh from that frame's time) and gaps (later than
    it by more than `gap_s`, or `at_least` that much); the running maximum of time since the
    last jump; and the latest time at the end (None without frames)."""
    n = len(t)
    jumps: list[int] = []
    gaps: list[int] = []
    cummax = np.empty(n)
    last: float | None = None
    pos = 0
    while pos < n:
        end = min(n, pos + CHUNK)
        part = t[pos:end]
        m = np.maximum.accumulate(part)
        if last is not None:
            m = np.maximum(m, last)
        prev = np.concatenate(([math.nan if last is None else last], m[:-1]))
        with np.errstate(invalid="ignore"):
            jump = np.flatnonzero(part < prev - BACKWARD_TOLERANCE_S)
            gap = part - prev >= gap_s if at_least else part - prev > gap_s
        if len(jump):
            j = int(jump[0])
            gaps.extend((np.flatnonzero(gap[:j]) + pos).tolist())
            cummax[pos : pos + j] = m[:j]
            jumps.append(pos + j)
            cummax[pos + j] = last = float(t[pos + j])
            pos += j + 1
        else:
            gaps.extend((np.flatnonzero(gap) + pos).tolist())
            cummax[pos:end] = m
            last = float(m[-1])
            pos = end
    return jumps, gaps, cummax, last


def _ticks(t0: float, t_max: float, dt: float) -> np.ndarray:
    """The grid's ticks after a restart at t0, up to t_max: k * dt for k > floor(t0 / dt)."""
    first = math.floor(t0 / dt) + 1
    last = math.floor(t_max / dt)
    while (last + 1) * dt <= t_max:
        last += 1
    while last >= first and last * dt > t_max:
        last -= 1
    return np.arange(first, last + 1, dtype=np.int64) * dt


def _observations(t: np.ndarray, dt: float) -> list[int]:
    """The frames at which the session looks for a loading stop (`Session._observe`): the first,
    then each one outside [last, last + dt) of the last one looked at."""
    n = len(t)
    if n == 0:
        return []
    running = np.maximum.accumulate(t)
    behind = (np.flatnonzero(t[1:] < running[:-1]) + 1).tolist()  # earlier than one before
    # from each frame: the first frame at or past its time + dt (ignoring the ones behind)
    reach = np.searchsorted(running, t + dt, side="left")
    out = [0]
    i, b = 0, 0
    while True:
        last = float(t[i])
        j = int(reach[i])
        while b < len(behind) and behind[b] <= i:
            b += 1
        while b < len(behind) and behind[b] < j:
            if t[behind[b]] < last:
                j = behind[b]
                break
            b += 1
        if j >= n:
            return out
        out.append(j)
        i = j


class BulkPipeline:
    """A `Pipeline` run over a whole log's arrays (`load`), then fed by its session the frames
    where something happens (`events`), in order."""

    def __init__(self, config: PipelineConfig | None = None, codec: Codec | None = None) -> None:
        self.pipeline = Pipeline(config, codec)
        self.config = self.pipeline.config
        self.histories: list[History] = []
        self._cursor = 0  # the event being fed
        self._events: list[int] = []
        self._frames: Frames | None = None

    # -- preparing the whole log
    def prepare(self, frames: Frames) -> list[int]:
        """Work out the log; the rows of `frames` to feed, in order: one per event (each
        preceded by `at(row)`; other frames may be fed too, they change nothing); then
        `finish`."""
        p = self.pipeline
        counters = p._counters
        j1939 = np.flatnonzero(frames.kind == KIND_J1939)
        t_all = frames.t[j1939]
        usable = (t_all >= 0.0) & (t_all <= MAX_TIMESTAMP_S)
        self._rows = rows = j1939[usable]
        _add(counters, "bad_timestamp", int(len(j1939) - len(rows)))
        t = frames.t[rows]
        n = len(rows)
        _add(counters, "frames", n)
        self._frames = frames
        self._t = t
        jumps, gaps, cummax, last = time_breaks(t, self.config.gap_s)
        self._jumps = jumps
        _add(counters, "time_jump", len(jumps))
        _add(counters, "gap", len(gaps))
        tick_at, tick_t = self._grid(t, cummax, [0, *jumps, *gaps])
        can_id = frames.can_id[rows]
        tp = self._signals(t, can_id, frames.data[rows], frames.length[rows], jumps)
        observe = _observations(t, 1.0 / self.config.sample_rate_hz)
        boundaries = set(jumps) | set(gaps)
        self._boundaries = boundaries
        order = np.argsort(tick_at, kind="stable")  # each frame's ticks together, in order
        tick_at, tick_t = tick_at[order], tick_t[order]
        ticks: dict[int, list[float]] = {}
        for i, tick in zip(tick_at.tolist(), tick_t.tolist(), strict=True):
            ticks.setdefault(i, []).append(tick)
        self._tp = set(tp)
        events = sorted(boundaries | set(ticks) | self._tp | set(observe))
        self._events = events
        ev = np.array(events, dtype=np.int64)
        jumps_arr = np.array(jumps, dtype=np.int64)
        self._seg = np.searchsorted(jumps_arr, ev, side="right")
        self._ev = ev
        self._ev_t = t[ev]
        self._ev_times: list[float] = self._ev_t.tolist()
        # each signal's state before each frame with ticks due (what the gate sees)
        due = np.array(sorted(ticks), dtype=np.int64)
        first = np.searchsorted(tick_at, due, side="left").tolist()
        self._ticks = {i: (ticks[i], first[k]) for k, i in enumerate(due.tolist())}
        self._passes(tick_at, tick_t, np.searchsorted(jumps_arr, tick_at, side="right"))
        # the engine speed's source before each BAM frame (whose EC1 it may accept)
        engine = p._signals.by_name["engine_speed_rpm"]
        self._engine: dict[int, tuple[float, float, float, int]] = {}
        for h in self.histories:
            if h.signal is engine and tp:
                tp_arr = np.array(tp, dtype=np.int64)
                tp_seg = np.searchsorted(jumps_arr, tp_arr, side="right")
                states = h.states(np.searchsorted(h.idx, tp_arr, side="left"), tp_seg)
                self._engine = dict(zip(tp, states, strict=True))
        self._after: dict[str, list[float | None]] = {}
        # valid_from as it stood at each tick: empty until the signal's first valid value
        self._valid_from = sorted(
            ((h.first_valid, k) for k, h in enumerate(self.histories) if h.first_valid is not None),
            reverse=True,
        )
        self._final_from = [set(h.signal.valid_from) for h in self.histories]
        for h in self.histories:
            h.signal.valid_from.clear()
        self._last = last
        self.tp_rows = set(rows[tp].tolist())  # the frames whose payload `feed` reads
        # the frames only the session's loading-stop watch looks at: `feed` does nothing there
        only_observed = set(observe) - boundaries - set(ticks) - self._tp
        self.observed_rows = set(rows[sorted(only_observed)].tolist())
        event_rows = rows[ev].tolist()
        self._event_of = {row: k for k, row in enumerate(event_rows)}
        return event_rows

    def at(self, row: int) -> None:
        """The next frame fed is this row of the log."""
        self._cursor = self._event_of.get(row, -1)

    def finish(self) -> None:
        """After the last event: the pipeline holds what it would after the whole log."""
        p = self.pipeline
        last_seg = np.array([len(self._jumps)])
        for h, final in zip(self.histories, self._final_from, strict=True):
            state = h.states(np.array([len(h.idx)]), last_seg)[0]
            h.signal.value, h.signal.t_valid, h.signal.t_missing, h.signal.sa = state
            h.signal.valid_from.update(final)
        p._last_t_s = self._last

    def _grid(
        self, t: np.ndarray, cummax: np.ndarray, starts: list[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every tick and the frame that makes it due (the grid restarts at each start)."""
        dt = 1.0 / self.config.sample_rate_hz
        starts = sorted(set(starts)) if len(t) else []
        ends = [*starts[1:], len(t)][: len(starts)]
        at: list[np.ndarray] = []
        times: list[np.ndarray] = []
        for b, e in zip(starts, ends, strict=True):
            if e - b < 2:
                continue
            ticks = _ticks(float(t[b]), float(cummax[e - 1]), dt)
            at.append(b + 1 + np.searchsorted(cummax[b + 1 : e], ticks, side="left"))
            times.append(ticks)
        if not at:
            return np.empty(0, np.int64), np.empty(0)
        return np.concatenate(at), np.concatenate(times)

    def _passes(self, at: np.ndarray, t: np.ndarray, seg: np.ndarray) -> None:
        """Per tick (due at time `t` with frame `at`, in segment `seg`), from the signals' states
        before that frame: every condition the gate's verdict depends on, as the bits of one
        number (`_keys`: ticks with the same number, and a reference torque or none, get the
        same verdict, so the gate itself judges each such case once); whether it passes for
        certain where there is a reference torque (`_clean`), and the sample it then is."""
        p = self.pipeline
        signals = p._signals
        by_name = signals.by_name
        of = {id(h.signal): h for h in self.histories}
        value: dict[str, np.ndarray] = {}
        fresh: dict[str, np.ndarray] = {}
        missing: dict[str, np.ndarray] = {}  # "not available" lately (Signals.fresh: invalid)
        engine_sa = np.full(len(at), NO_SOURCE)
        # the tracked signals' states at each tick, to load where the gate itself judges it
        self._before: list[tuple[Signal, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        held = {name: (sig, signals.stale_s[name]) for name, sig in by_name.items()}
        if signals.wheel_slope is not None:
            held["wheel_slope"] = (signals.wheel_slope, signals.stale_s["speed_mps"])
        for name, (sig, limit) in held.items():
            h = of.get(id(sig)) or History(sig)
            v, t_valid, t_missing, sa = h.columns(np.searchsorted(h.idx, at, side="left"), seg)
            if id(sig) in of:
                self._before.append((sig, v, t_valid, t_missing, sa))
            value[name] = v
            fresh[name] = (t - t_valid <= limit) & (t_valid >= t_missing)  # Signal.fresh
            missing[name] = t - t_missing <= limit
            if name == "engine_speed_rpm":
                engine_sa = sa
        none = np.zeros(len(at), dtype=bool)
        bits: list[np.ndarray] = []
        for name in dict.fromkeys(
            (*REQUIRED, *(n for rule in DRIVELINE.values() for n, _ in rule))
        ):
            bits += [fresh.get(name, none), missing.get(name, none)]
        clean = np.logical_and.reduce([fresh.get(name, none) for name in REQUIRED])
        if "wheel_slope" in fresh:  # Signals.accel_implausible
            mismatch = np.abs(value["accel_mps2"] - value["wheel_slope"]) > MAX_ACCEL_MISMATCH_MPS2
            implausible = fresh["wheel_slope"] & mismatch
            bits.append(implausible)
            clean &= ~implausible
        closed = {}
        for kind, rule in DRIVELINE.items():
            closed[kind] = np.ones(len(at), dtype=bool)
            for name, wanted in rule:
                holds = value.get(name, np.full(len(at), math.nan)) == wanted
                bits.append(holds)
                closed[kind] &= fresh.get(name, none) & holds
        gearbox = self.config.gearbox
        if gearbox != "auto":
            clean &= closed[gearbox]
        else:  # Gate.gearbox: the clutch while fresh, else lockup once it was ever valid
            lockup = next(
                (h for h in self.histories if h.signal is by_name["lockup_engaged"]), None
            )
            ever = at > lockup.first_valid if lockup and lockup.first_valid is not None else none
            bits.append(ever)
            converter = np.where(ever, closed["torque_converter"], closed["amt"])
            clean &= np.where(fresh["clutch_switch"], closed["manual"], converter)
        gear = np.round(value["current_gear"])
        speed, rpm = value["speed_mps"], value["engine_speed_rpm"]
        matches = np.ones(len(at), dtype=bool)
        k = self.config.gear_rpm_per_mps
        if k:  # Gate._gear_matches
            checked = (gear >= 1) & (gear <= len(k)) & ~(speed < MIN_RATIO_SPEED_MPS)
            expected = np.asarray(k)[np.clip(gear, 1, len(k)).astype(np.int64) - 1] * speed
            matches = ~checked | (np.abs(rpm - expected) <= GEAR_RATIO_TOLERANCE * expected)
        conditions = [
            np.isin(gear, sorted(self.config.gated_gears)),
            matches,
            value["brake_switch"] == 0.0,
            ~(speed < p._gate._min_mps),
            ~(speed > p._gate._max_mps),
        ]
        bits += conditions
        clean &= np.logical_and.reduce(conditions)
        assert len(bits) < 63
        self._keys: list[int] = sum(
            (b.astype(np.int64) << i for i, b in enumerate(bits)), np.zeros(len(at), np.int64)
        ).tolist()
        if signals.derived is not None:  # Signals.accelerations
            a_wheel = value["accel_mps2"]
            known = SENSED_MEAN in fresh
            sensed = np.where(fresh[SENSED_MEAN], value[SENSED_MEAN], math.nan) if known else None
        else:
            wheel = fresh.get("wheel_slope", none)
            a_wheel = np.where(wheel, value.get("wheel_slope", 0.0), math.nan)
            sensed = value["accel_mps2"]
        columns = [speed, value["accel_mps2"], rpm, value["actual_torque_pct"]]
        columns += [
            value["pedal_pct"],
            a_wheel,
            np.full(len(at), math.nan) if sensed is None else sensed,
        ]
        self._clean: list[bool] = clean.tolist()
        self._engine_sa: list[int] = engine_sa.tolist()
        if p._offset is not None:  # Pipeline._sample: the offset's tick, every tick
            moving = np.where(fresh["speed_mps"], speed, math.nan).tolist()
            mean = np.where(fresh[SENSED_MEAN], value[SENSED_MEAN], math.nan)
            self._offset_in = list(zip(moving, mean.tolist(), strict=True))
            columns.append(mean)  # Pipeline._row: the grade's accelerometer
        self._samples = list(zip(*(c.tolist() for c in columns), strict=True))
        self._verdicts: dict[tuple[int, bool], list[str]] = {}

    def _signals(
        self,
        t: np.ndarray,
        can_id: np.ndarray,
        data: np.ndarray,
        length: np.ndarray,
        jumps: list[int],
    ) -> list[int]:
        """Decode every tracked group and build each signal's history; the BAM frames."""
        p = self.pipeline
        counters = p._counters
        signals = p._signals
        pgn = (can_id >> 8) & 0x3FFFF
        pdu1 = ((pgn >> 8) & 0xFF) < 240
        pgn = np.where(pdu1, pgn & 0x3FF00, pgn)
        tp = pdu1 & ((pgn == PGN_TP_CM) | (pgn == PGN_TP_DT))
        sa_all = can_id & 0xFF
        jumps_arr = np.array(jumps, dtype=np.int64)
        routable = np.where(tp, -1, pgn)  # BAM frames go to the reassembler
        routed = 0
        offered: dict[str, _Offers] = {}
        refused_frames: list[np.ndarray] = []
        for route_pgn, (g, sa_only, fields) in p._routes.items():
            rows = np.flatnonzero(routable == route_pgn)
            routed += len(rows)
            if sa_only is not None:
                keep = sa_all[rows] == sa_only
                _add(counters, "other_source", int(len(rows) - keep.sum()))
                rows = rows[keep]
            _add(counters, "short_frame", int((length[rows] < g.length).sum()))
            values = decode(g, data[rows])
            sa = sa_all[rows]
            seg = np.searchsorted(jumps_arr, rows, side="right")
            refused = np.zeros(len(rows), dtype=bool)
            t_rows = t[rows]
            for feature, name in fields:
                fixed = signals.by_name[name].fixed
                if fixed is None:  # every sender's
                    offered[name] = _Offers(rows, t_rows, sa, values[feature], seg)
                    continue
                mine = sa == fixed
                refused |= ~mine
                offered[name] = _Offers(
                    rows[mine], t_rows[mine], sa[mine], values[feature][mine], seg[mine]
                )
            refused_frames.append(rows[refused])
        _add(counters, "other_pgn", int(len(t) - routed - tp.sum()))
        seq_refused: list[int] = []
        for name, o in offered.items():
            if name == "speed_mps":
                self._speed_loop(o, seq_refused)
            elif len(_senders(o.sa[~np.isnan(o.v)])) <= 1 and (
                not isinstance(signals.by_name[name], MeanSignal) or _ordered(o)
            ):
                h = History(signals.by_name[name])
                _vectorised(h, o)
                self.histories.append(h)
            else:
                self._loop(name, o, seq_refused)
        refused_any = np.union1d(
            np.concatenate([np.empty(0, np.int64), *refused_frames]), seq_refused
        )
        _add(counters, "other_sender", len(refused_any))
        return np.flatnonzero(tp).tolist()

    def _loop(self, name: str, o: _Offers, refused: list[int]) -> None:
        """A signal with several senders of valid values: the pipeline's own arbitration, frame
        by frame."""
        signals = self.pipeline._signals
        s = signals.by_name[name]
        limit = signals.stale_s[name]
        h = History(s, idx=o.idx, seg=o.seg)
        record = h.recorder()
        offer = s.offer
        seg = 0
        for i, t, sa, v, k in zip(
            o.idx.tolist(), o.t.tolist(), o.sa.tolist(), o.v.tolist(), o.seg.tolist(), strict=True
        ):
            if k != seg:
                s.forget()
                seg = k
            if offer(t, sa, None if v != v else v, limit) < 0:
                refused.append(i)
            if h.first_valid is None and s.valid_from:
                h.first_valid = i
            record()
        self.histories.append(h)

    def _speed_loop(self, o: _Offers, refused: list[int]) -> None:
        """The wheel speed through `Signals.offer` (its jump check, the derived acceleration, the
        slope a measured acceleration is checked against), recording all it changes."""
        signals = self.pipeline._signals
        by_name = signals.by_name
        seg_list = o.seg.tolist()
        touched = [History(by_name["speed_mps"], idx=o.idx, seg=o.seg)]
        if signals.derived is not None:
            touched.append(History(by_name["accel_mps2"], idx=o.idx, seg=o.seg))
        if signals.wheel_slope is not None:
            touched.append(History(signals.wheel_slope, False, o.idx, o.seg))
        speed = touched[0]
        records = [h.recorder() for h in touched]
        seg = 0
        offer = signals.offer
        for i, t, sa, v, k in zip(
            o.idx.tolist(), o.t.tolist(), o.sa.tolist(), o.v.tolist(), seg_list, strict=True
        ):
            if k != seg:
                signals.forget()
                seg = k
            if offer(t, sa, "speed_mps", None if v != v else v) < 0:
                refused.append(i)
            if speed.first_valid is None and speed.signal.valid_from:
                speed.first_valid = i
            for record in records:
                record()
        self.histories.extend(touched)

    # -- what the session calls
    def feed(self, t_s: float, can_id: int, data: bytes) -> list[Window]:
        """The current event's frame: ends, ticks (the gate and windows) and BAM."""
        k = self._cursor
        if k < 0:  # not an event: nothing happens at this frame
            return []
        i = self._events[k]
        p = self.pipeline
        if i in self._boundaries:
            p._buffer.end()
        pending = self._valid_from
        while pending and pending[-1][0] < i:
            _, h = pending.pop()
            self.histories[h].signal.valid_from.update(self._final_from[h])
        out: list[Window] = []
        due = self._ticks.get(i)
        if due is not None:
            ticks, first = due
            engine_rpm = p._signals.by_name["engine_speed_rpm"]
            flag_only = self.config.flag_only
            loaded = False
            offset = p._offset
            for n, tick in enumerate(ticks, first):
                engine_rpm.sa = self._engine_sa[n]
                ref = p.reference_torque()
                if offset is not None:
                    offset.tick(tick, *self._offset_in[n])
                row = None  # the sample as `_sample` has it
                if ref is not None:
                    speed, accel, rpm, torque_pct, pedal, *aux = self._samples[n]
                    row = (speed, accel, rpm, torque_pct / 100.0 * ref, pedal, *aux)
                if row is not None and self._clean[n]:  # passed
                    window = p._accept(tick, row, "")
                else:
                    case = (self._keys[n], ref is not None)
                    failing = self._verdicts.get(case)
                    if failing is None or not failing or failing[0] in flag_only:
                        if not loaded:  # the gate itself, on the signals as they stand
                            for sig, v, t_valid, t_missing, sa in self._before:
                                sig.value, sig.t_valid = v[first].item(), t_valid[first].item()
                                sig.t_missing, sig.sa = t_missing[first].item(), sa[first].item()
                            loaded = True
                        failing = self._verdicts[case] = p._gate.check(tick, ref is not None)
                    window = p._judged(tick, failing, ref, row)  # reads no signal
                if window is not None:
                    out.append(window)
        if i in self._tp:
            engine = self._engine.get(i)
            if engine is not None:
                sig = p._signals.by_name["engine_speed_rpm"]
                sig.value, sig.t_valid, sig.t_missing, sig.sa = engine
            p._apply(t_s, can_id, data)
        return out

    @property
    def accel_offset(self) -> AccelOffset | None:
        """The pipeline's offset estimate (Pipeline.accel_offset), ticked as it would be."""
        return self.pipeline.accel_offset

    def latest(self, name: str, t_s: float) -> float | None:
        """A signal's held value after the current event's frame, if fresh at t_s (the
        pipeline's `latest`, worked out for every event at the first call: the session asks at
        each event's own time)."""
        k = self._cursor
        values = self._after.get(name)
        if values is None:
            sig = self.pipeline._signals.by_name[name]
            h = next((h for h in self.histories if h.signal is sig), History(sig))
            pos = np.searchsorted(h.idx, self._ev, side="right")
            value, t_valid, t_missing, _ = h.columns(pos, self._seg)
            limit = self.pipeline._signals.stale_s[name]
            fresh = (self._ev_t - t_valid <= limit) & (t_valid >= t_missing)  # Signal.fresh
            values = [v if f else None for v, f in zip(value.tolist(), fresh.tolist(), strict=True)]
            self._after[name] = values
        if k < 0 or t_s != self._ev_times[k]:
            raise ValueError(f"Expected the time of the event fed, but got {t_s}.")
        return values[k]

    def new_load(self) -> None:
        self.pipeline.new_load()

    def keep_fit_samples(self) -> list[FitSample]:
        return self.pipeline.keep_fit_samples()

    def stats(self) -> PipelineStats:
        return self.pipeline.stats()


def _add(counters: dict[str, int], key: str, n: int) -> None:
    if n:
        counters[key] = counters.get(key, 0) + n


__all__ = ["BulkPipeline", "History"]
