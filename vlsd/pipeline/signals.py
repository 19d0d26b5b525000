"""Held signal values: which sender supplies each signal, acceleration derived from wheel speed,
and the engine's reference torque.

Real trucks have several ECUs sending the same parameter group (the engine and a cab controller
both send CCVS1, one with the speed "not available", the other with the brake switch "not
available"). Arbitration is therefore per signal, not per frame: a signal locks to the first
source address that gives it a valid value, "not available" or error from another sender never
hides it, and the lock moves only when its source goes stale (or itself says "not available")
while another sends a valid value. A source configured for a signal (`PipelineConfig.sources`)
is the only one read.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

NO_SOURCE = -1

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
    ("ETC1", "lockup_engaged"): "lockup_engaged",
    ("ETC1", "shift_in_process"): "shift_in_process",
    ("ETC2", "current_gear"): "current_gear",
}
ACCEL_GROUPS = {"vdc2": "VDC2", "accs": "ACCS"}  # accel_source -> its group ("wheel": CCVS1)
# The accelerometer read besides the wheel speed when the network's acceleration is derived from
# wheel speed: it senses g sin(grade) too, which the trip fit (vlsd.tripfit) and the grade input
# (vlsd.pipeline.grade) need. It is averaged over each sample period (`MeanSignal`): every
# 10-ms frame counts, not the last before the tick alone; its noise is most of the trip fit's
# residual (the simulated VDC2's 0.05 m/s^2 and 0.1 m/s^2 steps, times the mass).
SENSED_GROUP = "VDC2"
SENSED_MEAN = "sensed_mean_mps2"
TRACKED_GROUPS = tuple(dict.fromkeys(group for group, _ in TRACKED))  # each once, in order
# Every single-frame group the pipeline may read: the daemon's receive filters and the config's
# `sources` keys are drawn from this one list.
SOURCE_GROUPS = (*TRACKED_GROUPS, *ACCEL_GROUPS.values())
# The signals `sources` may name one by one, besides the groups (reference torque: EC1's SPN 544).
SOURCE_SIGNALS = (*TRACKED.values(), "accel_mps2", "reference_torque")

# Engine reference torque (SPN 544) no truck engine has: real EC1s carry 1,109-2,524 N*m
# (public captures of heavy trucks); light commercial engines go down to a few hundred.
REFERENCE_TORQUE_RANGE_NM = (200.0, 4000.0)

# A truck's wheel speed cannot change faster than this (m/s per s): hard braking is about
# 8 m/s^2 (0.8 g); a larger step between two frames of one sender is not a truck's.
MAX_SPEED_RATE_MPS2 = 15.0
MIN_SPEED_JUMP_MPS = 1.0  # below this a step is never called a jump (quantisation, jitter)
# A measured acceleration (VDC2/ACCS) this far from the wheel speed's slope is not the truck's:
# an accelerometer also senses g sin(grade), about 1 m/s^2 on a 10 % grade.
MAX_ACCEL_MISMATCH_MPS2 = 2.0


def groups_read(accel_source: str) -> tuple[str, ...]:
    """The single-frame groups a pipeline with this acceleration source reads (EC1, which
    arrives by transport protocol, aside)."""
    extra = ACCEL_GROUPS.get(accel_source, SENSED_GROUP)
    return (*TRACKED_GROUPS, extra)


def source_key(sources: dict[str, int], group: str, name: str) -> int | None:
    """The source configured for one signal: by its own name, else by its group's."""
    sa = sources.get(name)
    return sources.get(group) if sa is None else sa


class Signal:
    """One signal's held value, the source it is locked to, and who sent what."""

    __slots__ = (
        "value",
        "t_valid",
        "t_missing",
        "sa",
        "fixed",
        "peak",
        "valid_from",
        "missing_from",
    )

    def __init__(self, fixed: int | None = None) -> None:
        self.value = 0.0
        self.t_valid = -math.inf  # when a usable value last arrived from the locked source
        self.t_missing = -math.inf  # when "not available" / error last arrived from it
        self.sa = NO_SOURCE  # the source address the signal is locked to
        self.fixed = fixed  # configured: the only source read
        self.peak = -math.inf  # the highest value adopted (for the reasons in words)
        self.valid_from: set[int] = set()  # senders that gave a valid value
        self.missing_from: set[int] = set()  # senders that said "not available" / error

    def fresh(self, t: float, limit: float) -> bool:
        return t - self.t_valid <= limit and self.t_valid >= self.t_missing

    def offer(self, t: float, sa: int, v: float | None, limit: float) -> int:
        """One sender's value at t: 1 adopted, 0 not ("not available"), -1 refused (another
        source holds the lock, or a configured source is not this one)."""
        if self.fixed is not None and sa != self.fixed:
            return -1
        if v is None:
            self.missing_from.add(sa)
            if self.sa == NO_SOURCE or sa == self.sa:
                self.t_missing = t
            return 0
        self.valid_from.add(sa)
        if sa != self.sa:
            if self.sa != NO_SOURCE and self.fresh(t, limit):
                return -1
            self.sa = sa
        self.value = v
        self.t_valid = t
        if v > self.peak:
            self.peak = v
        return 1

    def forget(self) -> None:
        self.t_valid = -math.inf
        self.t_missing = -math.inf
        self.sa = NO_SOURCE


class MeanSignal(Signal):
    """A signal whose value is the mean of what its source gave over the last `span_s` (an
    accelerometer sends VDC2 every 10 ms, the grid reads it every 100 ms: every frame counts,
    not the last alone). The mean is over the adopted values in (t - span_s, t], summed in the
    order they came; a new source or `forget` starts it afresh."""

    __slots__ = ("span_s", "_recent")

    def __init__(self, fixed: int | None, span_s: float) -> None:
        super().__init__(fixed)
        self.span_s = span_s
        self._recent: deque[tuple[float, float]] = deque()

    def offer(self, t: float, sa: int, v: float | None, limit: float) -> int:
        held_by = self.sa
        got = super().offer(t, sa, v, limit)
        if got == 1:
            assert v is not None
            recent = self._recent
            if self.sa != held_by:
                recent.clear()
            recent.append((t, v))
            while recent[0][0] <= t - self.span_s:
                recent.popleft()
            self.value = sum(x for _, x in recent) / len(recent)
        return got

    def forget(self) -> None:
        super().forget()
        self._recent.clear()


@dataclass(frozen=True)
class SignalReport:
    """Who supplied one signal: the source it is locked to, every sender of a valid value and
    of "not available", and the highest value seen (None: never)."""

    source: int | None
    valid_from: tuple[int, ...]
    missing_from: tuple[int, ...]
    peak: float | None

    @classmethod
    def of(cls, s: Signal) -> SignalReport:
        return cls(
            None if s.sa == NO_SOURCE else s.sa,
            tuple(sorted(s.valid_from)),
            tuple(sorted(s.missing_from)),
            s.peak if math.isfinite(s.peak) else None,
        )


class DerivedAccel:
    """Acceleration from wheel speed: the least-squares slope over the last `span_s` of one
    sender's speed (for trucks without VDC2/ACCS). It lags the truth by about half the span;
    training sees the same.

    O(1) per frame: running sums over the span (a deque drops what leaves it), with times
    relative to a reference time that is moved up, and the sums recomputed, once per span, so
    neither large timestamps nor the rounding of many additions and removals build up."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self._hist: deque[tuple[float, float]] = deque()
        self._clear_sums(0.0)

    def _clear_sums(self, t_ref: float) -> None:
        self._t_ref = t_ref
        self._st = self._sv = self._stt = self._stv = 0.0

    def clear(self) -> None:
        self._hist.clear()

    def update(self, t_s: float, speed: float) -> float | None:
        """Add one speed; the slope over the span, or None while the span is too short. The
        sums of dt (from the reference time), v, dt * dt and dt * v are worked in locals."""
        hist = self._hist
        if not hist:
            self._clear_sums(t_s)
        hist.append((t_s, speed))
        t_ref = self._t_ref
        dt = t_s - t_ref
        st, sv = self._st + dt, self._sv + speed
        stt, stv = self._stt + dt * dt, self._stv + dt * speed
        span = self.span_s
        while hist and hist[0][0] < t_s - span:
            t_old, v_old = hist.popleft()
            dt = t_old - t_ref
            st, sv, stt, stv = st - dt, sv - v_old, stt - dt * dt, stv - dt * v_old
        first = hist[0][0]
        if first - t_ref > span:  # re-base: exact sums again, once per span
            t_ref = first
            st = sv = stt = stv = 0.0
            for t, v in hist:
                dt = t - t_ref
                st, sv, stt, stv = st + dt, sv + v, stt + dt * dt, stv + dt * v
        self._t_ref, self._st, self._sv, self._stt, self._stv = t_ref, st, sv, stt, stv
        n = len(hist)
        if n < 3 or t_s - first < 0.6 * span:
            return None
        den = stt - st * st / n
        if den <= 0:
            return None
        return (stv - st * sv / n) / den


class ReferenceTorque:
    """The engine's reference torque (EC1, SPN 544), from the engine's own source only.

    Every EC1 is kept per sender (its first value); the one used is the engine's: the source
    configured for `reference_torque`, else the sender of EEC1 (the engine speed's source). A
    value outside REFERENCE_TORQUE_RANGE_NM is refused outright; a later, different value from
    the engine's source is refused until `release` (a loading stop; a power cycle starts a new
    pipeline). Each refusal is counted; the first of each kind leaves a warning."""

    def __init__(self, fixed: int | None, counters: Counter[str], warnings: list[str]) -> None:
        self.fixed = fixed
        self._by_sa: dict[int, float] = {}
        self._counters = counters
        self._warnings = warnings
        self._warned: set[str] = set()
        self._released = False  # after a loading stop: the next value replaces the held one

    def _warn(self, kind: str, text: str) -> None:
        self._counters[kind] += 1
        if kind not in self._warned:
            self._warned.add(kind)
            self._warnings.append(text)

    def offer(self, sa: int, value: float | None, engine_sa: int | None) -> None:
        if value is None or value <= 0:
            self._counters["ec1_without_reference_torque"] += 1
            return
        lo, hi = REFERENCE_TORQUE_RANGE_NM
        if not lo <= value <= hi:
            self._warn(
                "ec1_implausible",
                f"EC1 from 0x{sa:02X}: reference torque {value:.0f} N*m refused (no engine has "
                f"one outside {lo:.0f}-{hi:.0f} N*m)",
            )
            return
        engine = self.fixed if self.fixed is not None else engine_sa
        if engine is not None and sa != engine:
            self._warn(
                "ec1_other_source",
                f"EC1 from 0x{sa:02X} refused: the engine (0x{engine:02X}) supplies the "
                "reference torque",
            )
            return
        held = self._by_sa.get(sa)
        if held is None or self._released:
            self._by_sa[sa] = value
            self._released = False
        elif value != held:
            self._warn(
                "ec1_changed",
                f"EC1 from 0x{sa:02X}: reference torque changed {held:.0f} -> {value:.0f} N*m, "
                "refused until the next loading stop or power cycle",
            )

    def value(self, engine_sa: int | None) -> tuple[float | None, int | None]:
        """The reference torque in use and its source (None, None: none yet)."""
        engine = self.fixed if self.fixed is not None else engine_sa
        if engine is not None:
            v = self._by_sa.get(engine)
            return (v, engine) if v is not None else (None, None)
        if len(self._by_sa) == 1:  # no engine speed yet: the only sender so far
            ((sa, v),) = self._by_sa.items()
            return v, sa
        return None, None

    def release(self) -> None:
        """A loading stop: the engine's next EC1 value is taken afresh (the held one stays in
        use until then)."""
        self._released = True


class Signals:
    """Every tracked signal, fed decoded frames: arbitration, derived acceleration, plausibility
    of the speed stream, and the reference torque."""

    def __init__(
        self,
        names: tuple[str, ...],
        staleness_s: dict[str, float],
        sources: dict[str, int],
        groups: dict[str, str],
        derived_span_s: float | None,
        counters: Counter[str],
        sensed_mean_s: float = 0.1,
    ) -> None:
        self.counters = counters
        self.warnings: list[str] = []
        self.by_name = {
            n: MeanSignal(source_key(sources, groups.get(n, ""), n), sensed_mean_s)
            if n == SENSED_MEAN
            else Signal(source_key(sources, groups.get(n, ""), n))
            for n in names
        }
        self.stale_s = {n: staleness_s.get(n, 0.35) for n in self.by_name}
        self.derived = DerivedAccel(derived_span_s) if derived_span_s is not None else None
        # with a measured acceleration: the wheel speed's slope, to check it against
        self._check_span = DerivedAccel(1.0) if derived_span_s is None else None
        self.wheel_slope = Signal() if self._check_span is not None else None
        self.reference = ReferenceTorque(sources.get("reference_torque"), counters, self.warnings)

    def offer(self, t: float, sa: int, name: str, v: float | None) -> int:
        """One decoded value; see `Signal.offer`. The speed's adopted stream also feeds the
        derived acceleration and is checked for jumps no truck makes."""
        s = self.by_name[name]
        limit = self.stale_s[name]
        if name != "speed_mps":
            return s.offer(t, sa, v, limit)
        if v is not None and s.sa == sa and s.fresh(t, limit):
            dt = t - s.t_valid
            jump = abs(v - s.value)
            if jump > MIN_SPEED_JUMP_MPS and jump > MAX_SPEED_RATE_MPS2 * dt:
                self.counters["implausible:speed_mps"] += 1
                s.t_missing = t  # not believed: the sample is refused as invalid:speed_mps
                if self.derived is not None:
                    self.derived.clear()
                return 0
        got = s.offer(t, sa, v, limit)
        if self._check_span is not None and got > 0:
            slope = self._check_span.update(t, s.value)
            if slope is not None and self.wheel_slope is not None:
                self.wheel_slope.value = slope
                self.wheel_slope.t_valid = t
        if self.derived is not None and got >= 0:
            if got == 0:
                if s.sa == sa or s.sa == NO_SOURCE:
                    self.derived.clear()
            else:
                slope = self.derived.update(t, s.value)
                if slope is not None:
                    a = self.by_name["accel_mps2"]
                    a.value = slope
                    a.t_valid = t
                    a.sa = sa
        return got

    def fresh(self, name: str, t: float) -> str | None:
        """None if the signal holds a fresh valid value at t, else the rejection reason."""
        s = self.by_name[name]
        limit = self.stale_s[name]
        if s.fresh(t, limit):
            return None
        if t - s.t_missing <= limit:
            return f"invalid:{name}"
        return f"stale:{name}"

    def accel_implausible(self, t: float) -> bool:
        """A measured acceleration inconsistent with the change of the wheel speed (both fresh
        at t; never with acceleration derived from the wheel speed itself)."""
        w = self.wheel_slope
        if w is None or not w.fresh(t, self.stale_s["speed_mps"]):
            return False
        return abs(self.by_name["accel_mps2"].value - w.value) > MAX_ACCEL_MISMATCH_MPS2

    def accelerations(self, t: float) -> tuple[float, float]:
        """(wheel-speed slope, accelerometer) at t, NaN where not held fresh: what the trip fit
        reads besides the network's inputs. Where the network's acceleration is the wheel
        speed's slope, the accelerometer is the sample period's mean (SENSED_MEAN: it lags the
        tick by half a period, which `TripFit` takes back); else the network's own, held."""
        if self.derived is not None:  # the network's acceleration is the wheel speed's slope
            a_wheel = self.fresh_value("accel_mps2", t)
            sensed = SENSED_MEAN
        else:  # the network's is the accelerometer; the slope is the plausibility check's
            w = self.wheel_slope
            fresh = w is not None and w.fresh(t, self.stale_s["speed_mps"])
            a_wheel = w.value if fresh and w is not None else math.nan
            sensed = "accel_mps2"
        return a_wheel, self.fresh_value(sensed, t)

    def fresh_value(self, name: str, t: float) -> float:
        """A tracked signal's held value if fresh at t, else NaN (also when not tracked)."""
        if name not in self.by_name or self.fresh(name, t) is not None:
            return math.nan
        return self.by_name[name].value

    def engine_sa(self) -> int | None:
        sa = self.by_name["engine_speed_rpm"].sa
        return None if sa == NO_SOURCE else sa

    def forget(self) -> None:
        """Forget every held value and lock (a backward time jump); the reference torque and
        who-sent-what stay."""
        for s in self.by_name.values():
            s.forget()
        if self.derived is not None:
            self.derived.clear()
        if self._check_span is not None:
            self._check_span.clear()

    def report(self) -> dict[str, SignalReport]:
        return {n: SignalReport.of(s) for n, s in self.by_name.items()}


__all__ = [
    "ACCEL_GROUPS",
    "REFERENCE_TORQUE_RANGE_NM",
    "SENSED_GROUP",
    "SENSED_MEAN",
    "SOURCE_GROUPS",
    "SOURCE_SIGNALS",
    "TRACKED",
    "DerivedAccel",
    "MeanSignal",
    "ReferenceTorque",
    "Signal",
    "SignalReport",
    "Signals",
    "groups_read",
    "source_key",
]
