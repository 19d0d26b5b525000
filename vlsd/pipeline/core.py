"""The pipeline object: feed it frames (with their timestamps), get accepted windows back.

Time comes only from frame timestamps, so the same log always gives the same windows.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_TP_CM, PGN_TP_DT, is_pdu1
from vlsd.j1939.tp import BamReassembler
from vlsd.pipeline.config import PipelineConfig

BACKWARD_TOLERANCE_S = 0.01  # loggers may reorder frames of different channels this much

# (group, codec signal) -> pipeline signal. Acceleration's group is added per configuration.
TRACKED = {
    ("EEC1", "engine_speed_rpm"): "engine_speed_rpm",
    ("EEC1", "actual_torque_pct"): "actual_torque_pct",
    ("EEC2", "pedal_pct"): "pedal_pct",
    ("CCVS1", "speed_mps"): "speed_mps",
    ("CCVS1", "clutch_switch"): "clutch_switch",
    ("CCVS1", "brake_switch"): "brake_switch",
    ("CCVS1", "parking_brake"): "parking_brake",
    ("ETC1", "driveline_engaged"): "driveline_engaged",
    ("ETC1", "shift_in_process"): "shift_in_process",
    ("ETC2", "current_gear"): "current_gear",
}
ACCEL_GROUPS = {"vdc2": "VDC2", "accs": "ACCS"}  # accel_source -> its group ("wheel": CCVS1)
# Every single-frame group the pipeline may read: the daemon's receive filters and the config's
# `sources` keys are drawn from this one list.
SOURCE_GROUPS = (*dict.fromkeys(group for group, _ in TRACKED), *ACCEL_GROUPS.values())


def groups_read(accel_source: str) -> tuple[str, ...]:
    """The single-frame groups a pipeline with this acceleration source reads (EC1, which
    arrives by transport protocol, aside)."""
    extra = (ACCEL_GROUPS[accel_source],) if accel_source in ACCEL_GROUPS else ()
    return (*dict.fromkeys(group for group, _ in TRACKED), *extra)


# Signals every accepted sample needs, in the order their trouble is reported.
REQUIRED = (
    "speed_mps",
    "accel_mps2",
    "engine_speed_rpm",
    "actual_torque_pct",
    "pedal_pct",
    "brake_switch",
    "current_gear",
)

# The gate's per-sample reasons, in the order of their VlsdMainRejection codes 1..8 (vlsd.publish).
REASONS = (
    "stale",  # a required signal older than its staleness limit (reason names the signal)
    "invalid",  # a required signal "not available" or in error (names the signal)
    "no_reference_torque",  # no EC1 yet and none configured
    "clutch_open",
    "not_top_gear",
    "braking",
    "speed_low",
    "speed_high",
)


@dataclass
class Window:
    """An accepted window: `x` is (window_len, len(FEATURES)) in FEATURES' units."""

    t_start_s: float
    t_end_s: float
    x: np.ndarray
    flags: frozenset[str] = frozenset()  # flag-only gate reasons met inside the window


class _Signal:
    __slots__ = ("value", "t_valid", "t_missing")

    def __init__(self) -> None:
        self.value = 0.0
        self.t_valid = -math.inf  # when a usable value last arrived
        self.t_missing = -math.inf  # when "not available" / error last arrived


class Pipeline:
    def __init__(self, config: PipelineConfig | None = None, codec: Codec | None = None) -> None:
        self.config = config or PipelineConfig()
        self.codec = codec or Codec.default()
        cfg = self.config
        tracked = dict(TRACKED)
        if cfg.accel_source in ACCEL_GROUPS:
            tracked[(ACCEL_GROUPS[cfg.accel_source], "accel_mps2")] = "accel_mps2"
        # pgn -> (group, [(codec feature, signal name)])
        self._routes: dict[int, tuple[str, list[tuple[str, str]]]] = {}
        for (group, feature), name in tracked.items():
            g = self.codec.group(group)
            self._routes.setdefault(g.pgn, (group, []))[1].append((feature, name))
        self._ec1 = self.codec.group("EC1")
        self._signals = {name: _Signal() for name in (*tracked.values(), "accel_mps2")}
        self._stale_s = {n: cfg.staleness_s.get(n, 0.35) for n in self._signals}
        self._tp = BamReassembler()
        self._ec1_torque_nm: float | None = None  # EC1's engine reference torque, once seen
        self._counters: Counter[str] = Counter()  # per-frame trouble and events
        self._rejections: Counter[str] = Counter()  # per-sample gate reasons
        self._accepted = 0
        self._windows = 0
        self._last_t_s: float | None = None
        self._dt = 1.0 / cfg.sample_rate_hz
        self._next_tick: int | None = None
        self._buffer: list[tuple[float, ...]] = []
        self._flags: list[str] = []  # per buffered sample: flag-only reason or ""
        self._buffer_t0 = 0.0
        self._speed_hist: deque[tuple[float, float]] = deque()
        self._min_mps = cfg.min_speed_kmh / 3.6
        self._max_mps = cfg.max_speed_kmh / 3.6

    # -- input
    def feed(self, t_s: float, can_id: int, data: bytes) -> list[Window]:
        """One J1939 data frame (29-bit id); returns the windows completed by time `t_s`
        (usually none)."""
        self._counters["frames"] += 1
        out: list[Window] = []
        last = self._last_t_s
        if last is not None:
            if t_s < last - BACKWARD_TOLERANCE_S:
                self._counters["time_jump"] += 1
                self.reset()
            elif t_s - last > self.config.gap_s:
                self._counters["gap"] += 1
                self._end_window()
                self._next_tick = None
        if self._next_tick is None:
            self._next_tick = math.floor(t_s / self._dt) + 1
        else:
            while self._next_tick * self._dt <= t_s:
                window = self._sample(self._next_tick * self._dt)
                if window is not None:
                    out.append(window)
                self._next_tick += 1
        if self._last_t_s is None or t_s > self._last_t_s:
            self._last_t_s = t_s
        self._apply(t_s, can_id, data)
        return out

    def _apply(self, t_s: float, can_id: int, data: bytes) -> None:
        pgn = (can_id >> 8) & 0x3FFFF
        if is_pdu1(pgn):  # PS is a destination
            pgn &= 0x3FF00
            if pgn in (PGN_TP_CM, PGN_TP_DT):
                done = self._tp.feed(can_id, data, t_s)
                if done is not None and done.pgn == self._ec1.pgn:
                    self._on_ec1(self.codec.decode_payload(self._ec1, done.payload))
                return
        route = self._routes.get(pgn)
        if route is None:
            self._counters["other_pgn"] += 1
            return
        group, fields = route
        sa_only = self.config.sources.get(group)
        if sa_only is not None and can_id & 0xFF != sa_only:
            self._counters["other_source"] += 1
            return
        g = self.codec.groups[group]
        if len(data) < g.length:
            self._counters["short_frame"] += 1
        values = self.codec.decode_payload(g, data)
        signals = self._signals
        for feature, name in fields:
            v = values[feature]
            s = signals[name]
            if v is None:
                s.t_missing = t_s
            else:
                s.value = v
                s.t_valid = t_s
        if group == "CCVS1" and self.config.accel_source == "wheel":
            self._derive_accel(t_s, values["speed_mps"])

    def _on_ec1(self, values: dict[str, float | None]) -> None:
        ref = values["reference_torque_nm"]
        if ref is not None and ref > 0:
            self._ec1_torque_nm = ref
        else:
            self._counters["ec1_without_reference_torque"] += 1

    def _derive_accel(self, t_s: float, speed: float | None) -> None:
        """Acceleration from wheel speed: least-squares slope over the last span (for trucks
        without VDC2/ACCS). It lags the truth by about half the span; training sees the same."""
        hist = self._speed_hist
        if speed is None:
            hist.clear()
            return
        hist.append((t_s, speed))
        span = self.config.derived_accel_span_s
        while hist and hist[0][0] < t_s - span:
            hist.popleft()
        if len(hist) < 3 or t_s - hist[0][0] < 0.6 * span:
            return
        n = len(hist)
        mt = sum(t for t, _ in hist) / n
        mv = sum(v for _, v in hist) / n
        den = sum((t - mt) ** 2 for t, _ in hist)
        if den <= 0:
            return
        slope = sum((t - mt) * (v - mv) for t, v in hist) / den
        s = self._signals["accel_mps2"]
        s.value = slope
        s.t_valid = t_s

    # -- resampling, gate, windows
    def reference_torque(self) -> float | None:
        if self._ec1_torque_nm is not None:
            return self._ec1_torque_nm
        return self.config.reference_torque_nm

    def _fresh(self, name: str, t: float) -> str | None:
        """None if the signal holds a fresh valid value at t, else the rejection reason."""
        s = self._signals[name]
        limit = self._stale_s[name]
        if t - s.t_valid <= limit and s.t_valid >= s.t_missing:
            return None
        if t - s.t_missing <= limit:
            return f"invalid:{name}"
        return f"stale:{name}"

    def _gate(self, t: float) -> str | None:
        for name in REQUIRED:
            reason = self._fresh(name, t)
            if reason is not None:
                return reason
        if self.reference_torque() is None:
            return "no_reference_torque"
        sig = self._signals
        if self._fresh("clutch_switch", t) is None:
            if sig["clutch_switch"].value != 0.0:
                return "clutch_open"
        else:  # automated gearbox: CCVS1's switch is "not available"
            for name in ("driveline_engaged", "shift_in_process"):
                reason = self._fresh(name, t)
                if reason is not None:
                    return reason
            if sig["driveline_engaged"].value != 1.0 or sig["shift_in_process"].value != 0.0:
                return "clutch_open"
        if round(sig["current_gear"].value) != self.config.top_gear:
            return "not_top_gear"
        if sig["brake_switch"].value != 0.0:
            return "braking"
        speed = sig["speed_mps"].value
        if speed < self._min_mps:
            return "speed_low"
        if speed > self._max_mps:
            return "speed_high"
        return None

    def _sample(self, t: float) -> Window | None:
        reason = self._gate(t)
        flag = ""
        if reason is not None and reason in self.config.flag_only:
            self._rejections[f"flagged:{reason}"] += 1
            flag, reason = reason, None
        if reason is not None:
            self._rejections[reason] += 1
            self._end_window()
            return None
        sig = self._signals
        ref = self.reference_torque()
        assert ref is not None
        row = (
            sig["speed_mps"].value,
            sig["accel_mps2"].value,
            sig["engine_speed_rpm"].value,
            sig["actual_torque_pct"].value / 100.0 * ref,
            sig["pedal_pct"].value,
        )
        if not self._buffer:
            self._buffer_t0 = t
        self._buffer.append(row)
        self._flags.append(flag)
        self._accepted += 1
        cfg = self.config
        if len(self._buffer) < cfg.window_len:
            return None
        x = np.asarray(self._buffer, dtype=np.float64)
        window = Window(self._buffer_t0, t, x, frozenset(f for f in self._flags if f))
        del self._buffer[: cfg.hop_len]
        del self._flags[: cfg.hop_len]
        self._buffer_t0 += cfg.hop_len * self._dt
        self._windows += 1
        return window

    def _end_window(self) -> None:
        self._buffer.clear()
        self._flags.clear()

    def reset(self) -> None:
        """Forget everything held (after a backward time jump)."""
        for s in self._signals.values():
            s.t_valid = -math.inf
            s.t_missing = -math.inf
        self._end_window()
        self._speed_hist.clear()
        self._next_tick = None
        self._last_t_s = None

    # -- reporting
    def latest(self, name: str, t_s: float) -> float | None:
        """The held value of a tracked signal if fresh at t_s (for the session's own logic)."""
        return self._signals[name].value if self._fresh(name, t_s) is None else None

    def stats(self) -> PipelineStats:
        """A snapshot of the counts so far (the pipeline's only read-out besides `latest`)."""
        if self._ec1_torque_nm is not None:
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


__all__ = [
    "ACCEL_GROUPS",
    "REASONS",
    "SOURCE_GROUPS",
    "TRACKED",
    "Pipeline",
    "PipelineStats",
    "Window",
    "groups_read",
]
