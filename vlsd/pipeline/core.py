"""The pipeline object: feed it frames (with their timestamps), get accepted windows back.

Time comes only from frame timestamps, so the same log always gives the same windows. This
module wires the stages: decoding (the J1939 codec, EC1 by BAM), held signals with a source per
signal (signals.py), the 10 Hz grid and the windows (windows.py), and the gate (gate.py).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

from vlsd.j1939.codec import Codec, Group
from vlsd.j1939.ids import PGN_TP_CM, PGN_TP_DT, is_pdu1
from vlsd.j1939.tp import BamReassembler
from vlsd.pipeline.config import FEATURES, PipelineConfig
from vlsd.pipeline.gate import REASONS, REQUIRED, Gate
from vlsd.pipeline.grade import AccelOffset, grade_column
from vlsd.pipeline.signals import (
    ACCEL_GROUPS,
    SENSED_GROUP,
    SENSED_MEAN,
    SOURCE_GROUPS,
    TRACKED,
    SignalReport,
    Signals,
    groups_read,
)
from vlsd.pipeline.windows import Grid, Window, WindowBuffer

# The gate's reasons a sample may fail and still go to the trip fit, which has a gate of its
# own for gears and speeds (vlsd.tripfit.TripFitConfig): every other condition holds.
FIT_TOLERATED = frozenset({"not_top_gear", "speed_low", "speed_high"})
FitSample = tuple[float, tuple[float, ...], bool]  # time, row, passed by the gate itself
BACKWARD_TOLERANCE_S = 0.01  # loggers may reorder frames of different channels this much
# Frame times a log or a bus can sensibly carry (s since the epoch; 1e10 s is the year 2286).
MAX_TIMESTAMP_S = 1e10


def usable_time(t_s: float) -> bool:
    """A frame time the pipeline takes: finite, not negative, not absurdly large."""
    return 0.0 <= t_s <= MAX_TIMESTAMP_S  # NaN fails every comparison


class Pipeline:
    def __init__(self, config: PipelineConfig | None = None, codec: Codec | None = None) -> None:
        self.config = config or PipelineConfig()
        self.codec = codec or Codec.default()
        cfg = self.config
        tracked = dict(TRACKED)
        if not cfg.accel_from_wheel:
            tracked[(ACCEL_GROUPS[cfg.accel_source], "accel_mps2")] = "accel_mps2"
        by_group: dict[str, list[tuple[str, str]]] = {}  # group -> [(codec feature, signal)]
        for (group, feature), name in tracked.items():
            by_group.setdefault(group, []).append((feature, name))
        names = [*tracked.values(), "accel_mps2"]
        # where the network's acceleration is the wheel speed's slope (always so with the grade
        # input), the accelerometer averaged over each sample period, never gated on: the trip
        # fit's grade and the grade input (vlsd.pipeline.grade)
        if cfg.accel_from_wheel:
            by_group.setdefault(SENSED_GROUP, []).append(("accel_mps2", SENSED_MEAN))
            names.append(SENSED_MEAN)
        # pgn -> (group cut down to the fields read, so a frame decodes only those; its
        # configured source or None; [(codec feature, signal name)])
        self._routes: dict[int, tuple[Group, int | None, list[tuple[str, str]]]] = {}
        for group, fields in by_group.items():
            g = self.codec.group(group)
            read = {feature for feature, _ in fields}
            kept = replace(g, fields=tuple(f for f in g.fields if f.feature in read))
            self._routes[g.pgn] = (kept, cfg.sources.get(group), fields)
        self._ec1 = self.codec.group("EC1")
        self._counters: Counter[str] = Counter()  # per-frame trouble and events
        groups = {name: group for (group, _), name in tracked.items()}
        groups.setdefault("accel_mps2", "CCVS1")
        groups[SENSED_MEAN] = SENSED_GROUP
        span = cfg.derived_accel_span_s if cfg.accel_from_wheel else None
        self._dt = 1.0 / cfg.sample_rate_hz
        self._signals = Signals(
            tuple(dict.fromkeys(names)),
            cfg.staleness_s,
            cfg.sources,
            groups,
            span,
            self._counters,
            sensed_mean_s=self._dt,  # the accelerometer: the mean of a sample period's frames
        )
        self._gate = Gate(cfg, self._signals)
        self._tp = BamReassembler()
        self._rejections: Counter[str] = Counter()  # per-sample gate reasons (the first)
        self._conditions: Counter[str] = Counter()  # per-sample: every failing condition
        self._accepted = 0
        self._windows = 0
        self._last_t_s: float | None = None
        self._grid = Grid(self._dt)
        self._buffer = WindowBuffer(cfg.window_len, cfg.hop_len, self._dt, len(FEATURES))
        self._fit_rows: list[FitSample] | None = None
        # the accelerometer's offset, for the grade input (kept through resets: the sensor's)
        self._offset: AccelOffset | None = None
        if cfg.grade_input:
            self._offset = AccelOffset(self._dt, cfg.grade_min_distance_m)

    @property
    def accel_offset(self) -> AccelOffset | None:
        """The accelerometer's offset estimate (vlsd.pipeline.grade), where the grade is an
        input."""
        return self._offset

    def keep_fit_samples(self) -> list[FitSample]:
        """From now on, every sample for the trip fit goes into the list returned, as (time,
        row in FEATURES then AUX order, whether the gate passed it): the gated ones and those
        failing only FIT_TOLERATED reasons. Whoever asked empties it (nothing is kept until
        someone asks)."""
        self._fit_rows = []
        return self._fit_rows

    # -- input
    def feed(self, t_s: float, can_id: int, data: bytes) -> list[Window]:
        """One J1939 data frame (29-bit id); returns the windows completed by time `t_s`
        (usually none). A frame whose time is not finite, negative or absurdly large is
        counted (`bad_timestamp`) and dropped."""
        if not usable_time(t_s):
            self._counters["bad_timestamp"] += 1
            return []
        self._counters["frames"] += 1
        out: list[Window] = []
        last = self._last_t_s
        if last is not None:
            if t_s < last - BACKWARD_TOLERANCE_S:
                self._counters["time_jump"] += 1
                self.reset()
            elif t_s - last > self.config.gap_s:
                self._counters["gap"] += 1
                self._buffer.end()
                self._grid.restart()
        for tick in self._grid.due(t_s):
            window = self._sample(tick)
            if window is not None:
                out.append(window)
        if self._last_t_s is None or t_s > self._last_t_s:
            self._last_t_s = t_s
        self._apply(t_s, can_id, data)
        return out

    def _apply(self, t_s: float, can_id: int, data: bytes) -> None:
        pgn = (can_id >> 8) & 0x3FFFF
        sa = can_id & 0xFF
        if is_pdu1(pgn):  # PS is a destination
            pgn &= 0x3FF00
            if pgn in (PGN_TP_CM, PGN_TP_DT):
                done = self._tp.feed(can_id, data, t_s)
                if done is not None and done.pgn == self._ec1.pgn:
                    values = self.codec.decode_payload(self._ec1, done.payload)
                    ref = values["reference_torque_nm"]
                    self._signals.reference.offer(done.sa, ref, self._signals.engine_sa())
                return
        route = self._routes.get(pgn)
        if route is None:
            self._counters["other_pgn"] += 1
            return
        g, sa_only, fields = route
        if sa_only is not None and sa != sa_only:
            self._counters["other_source"] += 1
            return
        if len(data) < g.length:
            self._counters["short_frame"] += 1
        values = self.codec.decode_payload(g, data)
        offer = self._signals.offer
        refused = False
        for feature, name in fields:
            if offer(t_s, sa, name, values[feature]) < 0:
                refused = True
        if refused:  # a value another sender's lock (or a configured source) keeps out
            self._counters["other_sender"] += 1

    # -- resampling, gate, windows
    def reference_torque(self) -> float | None:
        value, _ = self._signals.reference.value(self._signals.engine_sa())
        return value if value is not None else self.config.reference_torque_nm

    def _sample(self, t: float) -> Window | None:
        ref = self.reference_torque()
        if self._offset is not None:
            signals = self._signals
            speed = signals.fresh_value("speed_mps", t)
            self._offset.tick(t, speed, signals.fresh_value(SENSED_MEAN, t))
        return self._judged(t, self._gate.check(t, ref is not None), ref)

    def _judged(
        self,
        t: float,
        failing: list[str],
        ref: float | None,
        row: tuple[float, ...] | None = None,
    ) -> Window | None:
        """The sample at t as the gate judged it (`failing`: every condition it failed):
        refused and counted, or into the windows (flagged where its reason is flag-only).
        `row`: the sample, where the caller has it (else read from the signals)."""
        flag = ""
        reason = failing[0] if failing else None
        if reason is not None and reason in self.config.flag_only:
            self._rejections[f"flagged:{reason}"] += 1
            flag, reason = reason, None
        if reason is not None:
            self._rejections[reason] += 1
            self._conditions.update(failing)
            self._buffer.end()
            if self._fit_rows is not None and FIT_TOLERATED.issuperset(failing):
                assert ref is not None  # "no_reference_torque" is not tolerated
                self._fit_rows.append((t, row or self._row(t, ref), False))
            return None
        assert ref is not None
        return self._accept(t, row or self._row(t, ref), flag)

    def _row(self, t: float, ref: float) -> tuple[float, ...]:
        """The sample at t from the signals held (FEATURES then AUX order, and the averaged
        accelerometer where the grade is an input)."""
        sig = self._signals.by_name
        row = (
            sig["speed_mps"].value,
            sig["accel_mps2"].value,
            sig["engine_speed_rpm"].value,
            sig["actual_torque_pct"].value / 100.0 * ref,
            sig["pedal_pct"].value,
            *self._signals.accelerations(t),
        )
        if self._offset is None:
            return row
        return (*row, self._signals.fresh_value(SENSED_MEAN, t))

    def _accept(self, t: float, row: tuple[float, ...], flag: str) -> Window | None:
        """A sample the gate passed (its row in FEATURES then AUX order) into the windows."""
        self._accepted += 1
        if self._fit_rows is not None and (not flag or flag in FIT_TOLERATED):
            self._fit_rows.append((t, row, not flag))
        window = self._buffer.add(t, row, flag)
        if window is not None:
            self._windows += 1
            if self._offset is not None:
                window.offset_mps2 = self._offset.value()
                window.x = grade_column(window.x, window.aux, window.offset_mps2)
        return window

    def reset(self) -> None:
        """Forget everything held (after a backward time jump)."""
        self._signals.forget()
        self._buffer.end()
        self._grid.restart()
        self._last_t_s = None

    def new_load(self) -> None:
        """A loading stop: the engine's next reference torque is taken afresh."""
        self._signals.reference.release()

    # -- reporting
    def latest(self, name: str, t_s: float) -> float | None:
        """The held value of a tracked signal if fresh at t_s (for the session's own logic)."""
        s = self._signals
        return s.by_name[name].value if s.fresh(name, t_s) is None else None

    def stats(self) -> PipelineStats:
        """A snapshot of the counts so far (the pipeline's only read-out besides `latest`)."""
        value, sa = self._signals.reference.value(self._signals.engine_sa())
        if value is not None:
            source = "EC1"
        else:
            source = "config" if self.config.reference_torque_nm is not None else "none"
        return PipelineStats(
            frames=self._counters["frames"],
            samples_accepted=self._accepted,
            windows=self._windows,
            rejections=Counter(dict(sorted(self._rejections.items(), key=lambda kv: -kv[1]))),
            events=Counter({k: v for k, v in sorted(self._counters.items()) if k != "frames"}),
            transport=Counter(self._tp.counters),
            reference_torque_nm=self.reference_torque(),
            reference_torque_source=source,
            last_t_s=self._last_t_s,
            conditions=Counter(dict(sorted(self._conditions.items(), key=lambda kv: -kv[1]))),
            signals=self._signals.report(),
            reference_torque_sa=sa,
            gearbox=self._gate.gearbox(self._last_t_s) if self._last_t_s is not None else None,
            warnings=tuple(self._signals.warnings),
        )


@dataclass(frozen=True)
class PipelineStats:
    """What a pipeline has counted so far (a snapshot: later frames do not change it; counts
    are Counters, so an absent reason reads 0)."""

    frames: int  # J1939 data frames fed
    samples_accepted: int  # grid samples the gate passed
    windows: int  # windows completed
    rejections: Counter[str]  # samples refused, by gate reason (most frequent first)
    events: Counter[str]  # per-frame trouble and events (gap, time_jump, short_frame, ...)
    transport: Counter[str]  # the BAM reassembler's counters
    reference_torque_nm: float | None  # in use: EC1's, else the configured one
    reference_torque_source: str  # "EC1", "config" or "none"
    last_t_s: float | None  # the latest frame time
    # every failing condition of the refused samples (a sample counts once per condition)
    conditions: Counter[str] = field(default_factory=Counter)
    signals: dict[str, SignalReport] = field(default_factory=dict)  # who supplied each signal
    reference_torque_sa: int | None = None  # the EC1 sender in use
    gearbox: str | None = None  # the gearbox rule in use at the latest frame
    warnings: tuple[str, ...] = ()  # sentences, one per kind of refused input, in order


__all__ = [
    "ACCEL_GROUPS",
    "FIT_TOLERATED",
    "FitSample",
    "MAX_TIMESTAMP_S",
    "usable_time",
    "REASONS",
    "REQUIRED",
    "SOURCE_GROUPS",
    "TRACKED",
    "Pipeline",
    "PipelineStats",
    "Window",
    "groups_read",
]
