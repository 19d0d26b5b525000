"""The trip fit: the mass from every second of its own gate since the load last changed, with
grade, wind and rolling resistance kept out of it. A loading stop or a power cycle only may
have changed the load: where `TripFitConfig.carry_sigmas` says so, the seconds before it count
again while the new load's own fit agrees with them.

The truck's longitudinal balance in a closed gear (small grade θ, vlsd.rls's driveline model)::

    F_net - m_rot a = m (a + g sin θ) + m g mu + F_wind

with F_net the wheel force from the engine's torque minus the still-air drag, a the truck's
acceleration, m_rot the rotating parts' equivalent mass. An accelerometer (VDC2) senses the
specific force s = a + g sin θ + b, b its mounting offset, so::

    y = F_net - m_rot a = m s + d,      d = m (g mu - b) + F_wind

and d stays the same from sample to sample while the offset, the rolling resistance and the wind
do: the mass is the slope of y against s over the trip, whatever the road, and a steady head
wind, a wrong rolling resistance or the accelerometer's offset move only the intercept d. (A
network sees 10 s at a time and cannot tell a steady wind from mass: both add force.) A steady
wind w changes the drag by rho CdA (w v + w^2 / 2), so part of it goes with the speed: with
`speed_term` the accelerometer's fit is y = m s + e v + d, the speed its own instrument.

The accelerometer's own noise would bias an ordinary least-squares slope toward zero (noise in
the regressor), so the slope is an instrumental-variables estimate, with two instruments, each
its own fit, and the one with the smaller standard error used: the wheel speed's slope, which
holds the truck's acceleration as s does but not the accelerometer's noise; and the wheel
speed's slope plus the grade the previous second read (its s minus its wheel speed's slope),
which holds the grade as well, but also the previous second's noise. On a flat road the first is
the surer (in four 10-s pulls the second's standard error was 2.38 % against 2.18 %); on hills
the second, since with the wheel speed's slope alone only the acceleration tells the mass and
the grade's share of s is lost: on the test cycle over rolling hills of +-3 % (tuning
seeds 14 and 15, 9.8 and 10.8 t) the final standard error was 0.93-1.06 % and is now 0.50-0.62 %,
and 1 % was reached after 62-100 s of fit instead of 184-248 s (or never); at a constant speed
over hills the grade alone now tells the mass. A grade held across a gap in the gated seconds
is still a valid instrument (it is not this second's noise), only a weaker one.
A truck without an accelerometer gets the same fit with the wheel speed's slope as regressor and
instrument; grade is then not measured but a disturbance (README: what accuracy that reaches).

The accelerometer is read at every frame (VDC2 every 10 ms), each sample period's mean, not the
last frame before the tick: its noise times the mass is most of the residual (the simulated
VDC2's 0.05 m/s^2 of noise and 0.1 m/s^2 steps are 160-170 N in a second's mean of 10 held
frames at 9 t), so the mean of 100 frames a second takes about a third of it. The period's mean
lags the tick's force by half a period, which matters against an instrument that lags by half
a second, so each sample takes the mean of its period and the next's (`sensed_period_mean`).

Observations are 1-s means of consecutive samples of the fit's own gate (`TripFitConfig`: the
network's gate in more gears and at lower speeds), so neighbouring
observations are nearly independent and the slope's standard error, from the residuals, means
what it says. The fit is published when its relative standard error is at most
`TripFitConfig.max_se_pct` after `min_seconds` of its seconds (`bench/published.py` compares
the defaults on tuning seeds of the test cycle; `vlsd evaluate --conditions` judges them on its
own seed).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlsd.pipeline.config import FEATURES
from vlsd.pipeline.core import FitSample
from vlsd.pipeline.windows import AUX
from vlsd.rls import DrivelineModel
from vlsd.truck import REFERENCE_TRUCK, TruckParams

_SPEED = FEATURES.index("speed_mps")
_RPM = FEATURES.index("engine_speed_rpm")
_TORQUE = FEATURES.index("engine_torque_nm")
_SENSED = len(FEATURES) + AUX.index("sensed_accel_mps2")  # in a sample's row
SOURCES = ("accelerometer", "wheel")  # what the fit's regressor is, in order of preference
# a fit's matrix is inverted by numpy's LU rather than its adjugate where the determinant's
# terms cancel to within this share of their size (the adjugate loses the digits they share)
CANCELLATION = 1e-6


@dataclass(frozen=True)
class TripFitConfig:
    # publishable: the slope's standard error within this share. 0.6 % since the fit's own gate
    # takes in the lower gears: their seconds make it sure early, but less right than its
    # standard error says (the torque map's error and the wheel slope's lag weigh more there).
    # On tuning cycles (seeds 14 and 16, 6 masses each, 7 conditions; the published estimate's
    # worst error after its first value) 1 % gave 5.30 % on the flat and 3.98 % in the head
    # wind, 0.7 % 2.27 % (+2 % grade), 0.6 % 1.51 %, every cycle publishing.
    max_se_pct: float = 0.6
    # the same for the wheel speed's fit (no accelerometer: grade not measured); that fit reads
    # only the seconds the network's gate passed, from wheel_settle_s after it opened (the
    # wheel speed's slope still holds the shift before). No VDC2, tuning seed 13 (6.8, 8.8 and
    # 10.8 t), worst published error flat / head / tail wind: every gated second 1.52 / 2.56 /
    # 5.45 %, from 1 s 1.28 / 2.11 / 3.21 %, from 2 s 0.46 / 2.02 / 1.90 %, from 3 s 0.46 /
    # 2.17 / 0.74 %
    wheel_max_se_pct: float = 1.0
    wheel_settle_s: float = 2.0
    min_seconds: int = 20  # 1-s observations at least before anything is published
    # of them, seconds the network's gate passed (settled, as the wheel speed's fit counts
    # them) before the fit is published: the lower gears' seconds alone are less right than
    # their standard error says (the torque map's error over their operating points). Reading
    # every accelerometer frame, the fit is sure within the tailored WLTC's city driving, 1-1.6 %
    # off (tuning seed 14, 6 masses, 7 conditions: flat 1.15 %, worst 1.88 %); from 10 gated
    # seconds, the network there to agree on the flat, and the seconds before a stop carried:
    # flat 0.61 %, worst 2.15 % (tail wind), first estimates after 15-52 s of gated driving,
    # 16-26 s on hills (bench/published.py; seed 16, 3 masses: flat 0.59 %, worst 1.75 %)
    min_gated_seconds: int = 10
    # the accelerometer's fit is used once it has this share of the wheel fit's seconds
    min_accelerometer_share: float = 0.5
    # a term in the speed as well: a steady wind w adds rho CdA w v to the drag (and a constant),
    # which the intercept alone cannot take; on tuning seeds (bench/published.py) it took the
    # tail wind's worst error from 3.23 % to 1.57 %. Only from speed_term_seconds on: a few
    # pulls at one speed cannot tell the term from the intercept (4 pulls of 10 s: 2.5 % low).
    # The accelerometer's fit only: the wheel speed's (no VDC2) got worse with it (tuning seed
    # 13 without VDC2: flat 1.98 -> 2.98 %, tail wind 1.82 -> 4.67 %)
    speed_term: bool = True
    speed_term_seconds: int = 60
    # The fit's own gate, wider than the network's: besides the network's gated samples, any
    # gear whose rotating parts weigh at most `max_rotating_share` of the curb mass (the error
    # of a profile's inertias goes into the mass in proportion) at `min_speed_kmh` or more. The
    # lower gears' accelerations are what tells the mass best: on tuning cycles (seeds 14, 16,
    # 7.2 and 10.8 t, flat, hills +-3 % and -2 %) the final standard error went from 0.45-0.91 %
    # (the top gear at 60-95 km/h) to 0.29-0.51 % (the reference truck's gears 4-6 from 30 km/h)
    # and the worst final error from 1.55 to 0.63 %.
    max_rotating_share: float = 0.2
    min_speed_kmh: float = 30.0
    # A loading stop or a power cycle may have changed the load, or not: a long wait at the
    # lights with the parking brake set is one too (the tailored WLTC's 68-s stop). The seconds
    # before it count again while the new load's own fit, with min_seconds and within
    # carry_max_se_pct, agrees with theirs within carry_sigmas of the two standard errors (the
    # torque map's error is the same truck's on both sides and does not count). Asked again
    # each second; 0 sigmas: every new load starts afresh. Before the fit waited for
    # min_gated_seconds, 2 sigmas took the held-out flat from 0.81 to 1.11 % (published from
    # the lower gears' seconds alone); since, on tuning seeds 14 and 16 the first estimate on
    # hills came after 31-40 s of gated driving not carried (min_gated_seconds 20) and after
    # 16-26 s carried (10); README, "On hills and in wind"
    carry_sigmas: float = 2.0
    carry_max_se_pct: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_se_pct", "wheel_max_se_pct"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"Expected {name} > 0, but got {value}.")
        if not (math.isfinite(self.wheel_settle_s) and self.wheel_settle_s >= 0):
            raise ValueError(f"Expected wheel_settle_s >= 0, but got {self.wheel_settle_s}.")
        if not (math.isfinite(self.min_speed_kmh) and self.min_speed_kmh >= 0):
            raise ValueError(f"Expected min_speed_kmh >= 0, but got {self.min_speed_kmh}.")
        if not (math.isfinite(self.max_rotating_share) and self.max_rotating_share >= 0):
            raise ValueError(
                f"Expected max_rotating_share >= 0, but got {self.max_rotating_share}."
            )
        for name in ("min_seconds", "speed_term_seconds"):
            if getattr(self, name) < 3:
                raise ValueError(f"Expected {name} >= 3, but got {getattr(self, name)}.")
        if self.min_gated_seconds < 0:
            raise ValueError(f"Expected min_gated_seconds >= 0, but got {self.min_gated_seconds}.")
        for name in ("carry_sigmas", "carry_max_se_pct"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Expected {name} >= 0, but got {value}.")
        if not 0 <= self.min_accelerometer_share <= 1:
            raise ValueError(
                "Expected min_accelerometer_share in [0, 1], but got "
                f"{self.min_accelerometer_share}."
            )


@dataclass(frozen=True)
class FitEstimate:
    """The fit now: mass and its standard error (kg), seconds used, which regressor."""

    mass_kg: float
    se_kg: float
    seconds: int
    source: str  # one of SOURCES
    # d: rolling resistance, wind and offset together (N; with the speed term, its value at 0 m/s)
    intercept_n: float
    gated_seconds: int = 0  # of the load's seconds, those the network's gate passed (settled)

    @property
    def se_pct(self) -> float:
        return 100.0 * self.se_kg / abs(self.mass_kg) if self.mass_kg else math.inf


class _Sums:
    """Running sums of one instrumental-variables fit y = beta . a with instruments z, both of
    length k (2 or 3) with the constant 1 last (the intercept); beta[0] is the mass. Plain
    floats: numpy's per-call cost is far more than the arithmetic of matrices this small."""

    __slots__ = ("n", "k", "za", "zz", "aa", "zy", "ay", "yy", "_solved", "_solved_n")

    def __init__(self, k: int = 2) -> None:
        if k not in (2, 3):
            raise ValueError(f"Expected a fit of 2 or 3 terms, but got {k}.")
        self.n = 0
        self.k = k
        # the k x k sums row by row (za[i * k + j]: the sum of z_i a_j), the k-vectors
        self.za, self.zz, self.aa = [0.0] * (k * k), [0.0] * (k * k), [0.0] * (k * k)
        self.zy, self.ay = [0.0] * k, [0.0] * k
        self.yy = 0.0
        self._solved: tuple[float, float, float] | None = None
        self._solved_n = -1  # the n `_solved` is for

    def add(self, z: Sequence[float], a: Sequence[float], y: float) -> None:
        z, a, y = [float(v) for v in z], [float(v) for v in a], float(y)
        self.n += 1
        za, zz, aa, zy, ay = self.za, self.zz, self.aa, self.zy, self.ay
        k = self.k
        for i in range(k):
            zi, ai = z[i], a[i]
            row = i * k
            for j in range(k):
                za[row + j] += zi * a[j]
                zz[row + j] += zi * z[j]
                aa[row + j] += ai * a[j]
            zy[i] += zi * y
            ay[i] += ai * y
        self.yy += y * y

    def add_many(self, z: np.ndarray, a: np.ndarray, y: np.ndarray) -> Callable[[int], _Sums]:
        """`add` for each row of z and a (rows x k) and y, in order (numpy's cumulative sums
        add in the same order as `add`); a call that gives the sums after the first c rows."""
        m, k = len(y), self.k
        z, a, y = z.reshape(m, k), a.reshape(m, k), y.reshape(m)

        def running(start: list[float], terms: np.ndarray) -> list[list[float]]:
            return np.cumsum(np.vstack([np.asarray(start)[None], terms]), axis=0).tolist()

        za = running(self.za, (z[:, :, None] * a[:, None, :]).reshape(m, k * k))
        zz = running(self.zz, (z[:, :, None] * z[:, None, :]).reshape(m, k * k))
        aa = running(self.aa, (a[:, :, None] * a[:, None, :]).reshape(m, k * k))
        zy, ay = running(self.zy, z * y[:, None]), running(self.ay, a * y[:, None])
        yy = running([self.yy], (y * y)[:, None])
        n0 = self.n

        def after(c: int) -> _Sums:
            out = _Sums(k)
            out.n = n0 + c
            out.za, out.zz, out.aa, out.zy, out.ay = za[c], zz[c], aa[c], zy[c], ay[c]
            out.yy = yy[c][0]
            return out

        last = after(m)
        self.n, self.yy = last.n, last.yy
        self.za, self.zz, self.aa, self.zy, self.ay = last.za, last.zz, last.aa, last.zy, last.ay
        return after

    def __add__(self, other: _Sums) -> _Sums:
        """The sums of both fits' observations (one fit of them all)."""
        out = _Sums(self.k)
        out.n = self.n + other.n
        for name in ("za", "zz", "aa", "zy", "ay"):
            pairs = zip(getattr(self, name), getattr(other, name), strict=True)
            setattr(out, name, [a + b for a, b in pairs])
        out.yy = self.yy + other.yy
        return out

    def solve(self) -> tuple[float, float, float] | None:
        """(slope, intercept, slope's standard error), None while not determined (worked out
        once per change of the sums)."""
        if self._solved_n != self.n:
            self._solved, self._solved_n = self._solve(), self.n
        return self._solved

    def _solve(self) -> tuple[float, float, float] | None:
        k = self.k
        if self.n <= k:
            return None
        inv = _inverse(self.za, k)  # the normal equations with instruments: Z'A beta = Z'y
        if inv is None:
            return None
        zy, ay, aa, zz = self.zy, self.ay, self.aa, self.zz
        rows = range(k)
        beta = [sum(inv[i * k + j] * zy[j] for j in rows) for i in rows]
        quad_aa = sum(beta[i] * sum(aa[i * k + j] * beta[j] for j in rows) for i in rows)
        rss = self.yy - 2.0 * sum(b * v for b, v in zip(beta, ay, strict=True)) + quad_aa
        s2 = max(rss, 0.0) / (self.n - k)
        # Var(beta) = s2 (Z'A)^-1 Z'Z (A'Z)^-1; the slope's, from the inverse's first row
        r0 = inv[:k]
        var = s2 * sum(r0[i] * sum(zz[i * k + j] * r0[j] for j in rows) for i in rows)
        return beta[0], beta[-1], math.sqrt(max(var, 0.0))


@dataclass
class _LoadSums:
    """The fits of one load's seconds: the wheel speed's, and the accelerometer's without and
    with the speed term, each a pair by instrument (the wheel slope, and the wheel slope plus
    the last second's grade); `seconds` counts the observations of either."""

    wheel: _Sums = field(default_factory=lambda: _Sums(2))
    accelerometer: dict[int, tuple[_Sums, _Sums]] = field(
        default_factory=lambda: {term: (_Sums(2 + term), _Sums(2 + term)) for term in (0, 1)}
    )
    seconds: int = 0

    def __add__(self, other: _LoadSums) -> _LoadSums:
        """One fit of both loads' seconds."""
        accelerometer = {
            term: (fits[0] + other.accelerometer[term][0], fits[1] + other.accelerometer[term][1])
            for term, fits in self.accelerometer.items()
        }
        return _LoadSums(self.wheel + other.wheel, accelerometer, self.seconds + other.seconds)


def _inverse(m: list[float], k: int) -> list[float] | None:
    """The inverse of the k x k matrix `m` (row by row; k 2 or 3) by its adjugate; a singular
    or nearly singular one (its determinant's terms cancel to within CANCELLATION) by numpy's
    LU, whose verdict on it stands (None: singular)."""
    if k == 2:
        a, b, c, d = m
        terms: tuple[float, ...] = (a * d, -b * c)
        adj = [d, -b, -c, a]
    else:
        a, b, c, d, e, f, g, h, i = m
        c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
        terms = (a * c0, b * c1, c * c2)
        adj = [c0, c * h - b * i, b * f - c * e, c1, a * i - c * g, c * d - a * f, c2]
        adj += [b * g - a * h, a * e - b * d]
    det = sum(terms)
    if math.isfinite(det) and abs(det) > CANCELLATION * sum(map(abs, terms)):
        return [v / det for v in adj]
    try:
        inv = np.linalg.inv(np.reshape(m, (k, k)))
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(inv)):
        return None
    return inv.ravel().tolist()


def _means(values: np.ndarray) -> np.ndarray:
    """Each row's mean, its values added first to last as `sum` adds a list."""
    total = values[:, 0].copy()
    for j in range(1, values.shape[1]):
        total += values[:, j]
    return total / values.shape[1]


class TripFit:
    """Feed it samples (`add_sample`: the network's inputs and the pipeline's `aux`
    accelerations, `dt_s` apart where consecutive); `estimate()` gives the fit,
    `publishable()` whether it may be published."""

    def __init__(
        self,
        params: TruckParams = REFERENCE_TRUCK,
        config: TripFitConfig | None = None,
        calibration: Any = None,
        gears: tuple[int, ...] = (),
        dt_s: float = 0.1,
        sensed_period_mean: bool = False,
    ) -> None:
        self.config = config or TripFitConfig()
        # the accelerometer column is the mean over each sample's period (t - dt_s, t], half a
        # period behind the sample's force: each sample then waits for the next to take the
        # two periods' mean, centred on its tick (vlsd.pipeline.signals.SENSED_MEAN). A lag of
        # 50 ms between force and accelerometer moves the fit: on tuning seed 12 (8.4 t, hills
        # +-1.5 %) the uncentred mean ended 0.6 % low, centred within 0.01 %.
        self.sensed_period_mean = sensed_period_mean
        cfg = self.config
        self.model = DrivelineModel.of(params, params.top_gear)
        # the fit's gears: the network's gated ones (`gears`; empty: the top gear) and every
        # gear light enough in its rotating parts; each second's the one its engine speed over
        # wheel speed gives, of all the truck's gears
        light = cfg.max_rotating_share * params.curb_mass_kg
        self.gears = tuple(
            sorted(
                set(gears or (params.top_gear,)).union(
                    g for g in range(1, params.top_gear + 1) if params.rotating_mass_kg(g) <= light
                )
            )
        )
        self._all_gears = tuple(range(1, len(params.gear_ratios) + 1))
        self._models = {g: DrivelineModel.of(params, g) for g in self.gears}
        self._min_mps = cfg.min_speed_kmh / 3.6
        self.calibration = calibration  # vlsd.calibration.Calibration (fit_features, fit_mass)
        self.dt_s = dt_s
        self._per_block = max(1, round(1.0 / dt_s))
        self.reset()

    def reset(self) -> None:
        """Forget every observation, the earlier load's too."""
        self._earlier: tuple[_LoadSums, FitEstimate] | None = None
        self._start_load()

    def new_load(self) -> None:
        """The load may have changed (a loading stop, a power cycle): the seconds so far are
        kept apart, to count again while the new load's own fit agrees with them
        (`TripFitConfig.carry_sigmas`)."""
        if self.config.carry_sigmas > 0:
            sums, agrees = self._fitted_sums(self._sums)  # with the earlier load's where they agree
            # where this load could not tell yet (a power cycle right after a loading stop),
            # the earlier load's seconds stay what the next is compared with
            if agrees is not None or self._earlier is None:
                fitted = self._estimate_of(sums)
                self._earlier = None if fitted is None else (sums, fitted)
        self._start_load()

    def _start_load(self) -> None:
        self._sums = _LoadSums()  # this load's seconds
        self._grade: float | None = None  # the last second's accelerometer minus wheel slope
        self._block: list[tuple[float, ...]] = []  # the second so far
        self._gated_since: float | None = None  # the current run of gated samples began
        self._last_t: float | None = None
        # (sensed_period_mean) the sample waiting for the next: time, row, gated
        self._waiting: tuple[float, tuple[float, ...], bool] | None = None

    @property
    def seconds(self) -> int:
        """1-s observations of this load so far."""
        return self._sums.seconds

    def add_sample(self, t_s: float, row: tuple[float, ...], gated: bool = True) -> None:
        """One sample at t_s (FEATURES then vlsd.pipeline.windows.AUX order; `gated`: the
        network's gate passed it). Consecutive ones (`dt_s` apart) make up the 1-s
        observations; a gap, or a sample below the fit's speed, ends the second so far
        unfinished. With `sensed_period_mean`, a sample counts when the next comes, its
        accelerometer the mean of its period's and the next's (the last before a gap keeps its
        own)."""
        if not self.sensed_period_mean:
            self._add(t_s, row, gated)
            return
        waiting, self._waiting = self._waiting, (t_s, row, gated)
        if waiting is None:
            return
        t_w, row_w, gated_w = waiting
        if t_s - t_w <= 1.5 * self.dt_s:
            mean = 0.5 * (row_w[_SENSED] + row[_SENSED])
            row_w = (*row_w[:_SENSED], mean, *row_w[_SENSED + 1 :])
        self._add(t_w, row_w, gated_w)

    def _add(self, t_s: float, row: tuple[float, ...], gated: bool) -> None:
        last, self._last_t = self._last_t, t_s
        block = self._block
        if last is not None and t_s - last > 1.5 * self.dt_s:
            block.clear()
            self._gated_since = None
        if not gated:
            self._gated_since = None
        elif self._gated_since is None:
            self._gated_since = t_s
        if not row[_SPEED] >= self._min_mps:
            block.clear()
            return
        block.append(row)
        if len(block) == self._per_block:
            # for the wheel speed's fit: gated throughout, the gate open wheel_settle_s by the
            # second's first sample (the run of gated samples began before it); samples lie on
            # a grid dt_s apart, so half a step of tolerance takes the rounding of frame times
            since = self._gated_since
            first_t = t_s - (len(block) - 1) * self.dt_s
            settle = self.config.wheel_settle_s - 0.5 * self.dt_s
            settled = since is not None and first_t - since >= settle
            whole = np.array(block)
            block.clear()
            self._observe(whole[:, : len(FEATURES)], whole[:, len(FEATURES) :], settled)

    def add_samples(
        self, samples: Sequence[FitSample], ends: Sequence[int]
    ) -> list[tuple[bool, FitEstimate | None]]:
        """`add_sample` for each of `samples` in order, on arrays (the bulk path's: a whole
        batch of a log's samples at once); `ends` split them into steps (increasing positions,
        the last len(samples)). Per step: whether it took a second, and `estimate()` after it.
        The same arithmetic in the same order as one sample at a time (tests/test_tripfit.py)."""
        out: list[tuple[bool, FitEstimate | None]] = []
        if not samples:
            return [(False, None)] * len(ends)
        t = np.array([s[0] for s in samples], dtype=np.float64)
        rows = np.array([s[1] for s in samples], dtype=np.float64)
        gated = np.array([s[2] for s in samples], dtype=bool)
        at = np.arange(len(t))  # the sample whose adding adds each of those below
        if self.sensed_period_mean:
            t, rows, gated, at = self._period_means(t, rows, gated)
        observed = self._blocks(t, rows, gated)
        if observed is None:
            return [(False, None)] * len(ends)
        counted, sums_after = self._observe_many(*observed)
        steps = np.searchsorted(np.asarray(ends), at[counted], side="right")
        last_of: dict[int, int] = {}  # step -> its last second (among this call's)
        for k, step in enumerate(steps.tolist()):
            last_of[step] = k
        for step in range(len(ends)):
            last = last_of.get(step)
            if last is None:
                out.append((False, None))
            else:
                out.append((True, self._estimate_of(self._fitted_sums(sums_after(last))[0])))
        return out

    def _period_means(
        self, t: np.ndarray, rows: np.ndarray, gated: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`add_sample`'s waiting for the next sample, on arrays: the samples that count now
        (the one waiting before first), each with its accelerometer the mean of its period's and
        the next's where the next follows, and the sample whose adding counts each."""
        waiting, n = self._waiting, len(t)
        if waiting is not None:
            t_w, row_w, gated_w = waiting
            t = np.concatenate(([t_w], t))
            rows = np.vstack([np.asarray(row_w, dtype=np.float64), rows])
            gated = np.concatenate(([gated_w], gated))
        self._waiting = (float(t[-1]), tuple(rows[-1].tolist()), bool(gated[-1]))
        counting = rows[:-1].copy()
        follows = t[1:] - t[:-1] <= 1.5 * self.dt_s
        mean = 0.5 * (rows[:-1][follows, _SENSED] + rows[1:][follows, _SENSED])
        counting[follows, _SENSED] = mean
        at = np.arange(len(counting)) + (0 if waiting is not None else 1)
        assert len(at) == 0 or at[-1] == n - 1
        return t[:-1], counting, gated[:-1], at

    def _blocks(
        self, t: np.ndarray, rows: np.ndarray, gated: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """`_add` on arrays: the whole seconds completed (their samples, whether settled for
        the wheel speed's fit, and the sample each ends with), the state left as `_add` leaves
        it; None where no sample was given."""
        n = len(t)
        if n == 0:
            return None
        dt = self.dt_s
        block = self._block
        prev_t = np.concatenate(([math.nan if self._last_t is None else self._last_t], t[:-1]))
        gap = t - prev_t > 1.5 * dt
        # the run of gated samples: it starts afresh after a gap or an ungated sample
        was_gated = np.concatenate(([self._gated_since is not None], gated[:-1]))
        starts = gated & (gap | ~was_gated)
        pos = np.arange(n)
        last_start = np.maximum.accumulate(np.where(starts, pos, -1))
        carried_since = math.nan if self._gated_since is None else self._gated_since
        since = np.where(last_start >= 0, t[np.maximum(last_start, 0)], carried_since)
        since = np.where(gated, since, math.nan)
        # the second so far: samples at speed, none across a gap or a sample below the speed
        fast = rows[:, _SPEED] >= self._min_mps
        slow_before = np.concatenate(([False], ~fast[:-1]))
        new_run = gap | slow_before
        new_run[0] = True
        run_start = np.maximum.accumulate(np.where(new_run, pos, 0))
        carried = len(block) if not gap[0] else 0
        in_run = pos - run_start + np.where(run_start == 0, carried, 0)
        per = self._per_block
        ends = np.flatnonzero(fast & ((in_run + 1) % per == 0))
        everything = np.vstack(
            [np.array(block[:carried], dtype=np.float64).reshape(-1, rows.shape[1]), rows]
        )
        take = carried + ends[:, None] + np.arange(1 - per, 1)
        seconds = everything[take]
        first_t = t[ends] - (per - 1) * dt
        settled = first_t - since[ends] >= self.config.wheel_settle_s - 0.5 * dt
        # the state as `_add` leaves it
        self._last_t = float(t[-1])
        self._gated_since = None if math.isnan(since[-1]) else float(since[-1])
        left = int(in_run[-1] + 1) % per if fast[-1] else 0
        block.clear()
        block.extend(tuple(r) for r in everything[carried + n - left : carried + n].tolist())
        return seconds, settled, ends

    def _observe_many(
        self, seconds: np.ndarray, settled: np.ndarray, ends: np.ndarray
    ) -> tuple[np.ndarray, Callable[[int], _LoadSums]]:
        """`_observe` on arrays, for whole seconds (seconds x samples x columns), the sums and
        the grade left as it leaves them: the samples (of `ends`) that end the seconds counted,
        and a call that gives this load's sums after the k-th of them."""
        if self.calibration is not None:  # as `_observe`: the features, not the accelerations
            features = self.calibration.fit_features(seconds[:, :, : len(FEATURES)])
            seconds = np.concatenate([features, seconds[:, :, len(FEATURES) :]], axis=2)
        columns = seconds.transpose(2, 0, 1)  # column x second x sample
        speed, rpm = _means(columns[_SPEED]), _means(columns[_RPM])
        wheel = _means(columns[len(FEATURES)])
        sensed = _means(columns[len(FEATURES) + 1])
        gears = np.array(
            [
                self.model.params.nearest_gear(v, r, self._all_gears)
                for v, r in zip(speed.tolist(), rpm.tolist(), strict=True)
            ],
            dtype=np.int64,
        )
        y = np.full(len(seconds), math.nan)
        for gear in set(gears.tolist()):
            k = self._models.get(gear)
            if k is None:  # a gear too heavy in its rotating parts for the fit
                continue
            mine = gears == gear
            force = k.net_force_n(
                columns[_SPEED][mine], columns[_RPM][mine], columns[_TORQUE][mine]
            )
            y[mine] = _means(force) - k.m_rot * wheel[mine]
        counted = np.flatnonzero(np.isfinite(wheel) & np.isfinite(y))
        wheel, sensed, y, speed = wheel[counted], sensed[counted], y[counted], speed[counted]
        settled = settled[counted]
        sums = self._sums
        seconds_before = sums.seconds
        sums.seconds += len(counted)
        one = np.ones(len(counted))
        z = np.stack([wheel, one], axis=1)
        wheel_fit = sums.wheel.add_many(z[settled], z[settled], y[settled])
        # the accelerometer's fits: the seconds it read, the grade of the one before as well
        read = np.flatnonzero(np.isfinite(sensed))
        grade = sensed[read] - wheel[read]
        carried = math.nan if self._grade is None else self._grade
        before = np.concatenate(([carried], grade))[:-1]
        if len(read):
            self._grade = float(grade[-1])
        both = np.isfinite(before)  # after a second that read it (not the load's first)
        instruments = (wheel[read], wheel[read][both] + before[both])
        kept = (read, read[both])
        no_term, term = sums.accelerometer[0], sums.accelerometer[1]
        fits = []
        for instrument, rows, two, three in zip(instruments, kept, no_term, term, strict=True):
            ones, v, s = one[rows], speed[rows], sensed[rows]
            fits.append(
                two.add_many(np.stack([instrument, ones], 1), np.stack([s, ones], 1), y[rows])
            )
            fits.append(
                three.add_many(
                    np.stack([instrument, v, ones], 1), np.stack([s, v, ones], 1), y[rows]
                )
            )
        # per second counted, how many rows each fit had taken by then (wheel, then each
        # instrument's fits without and with the speed term)
        taken = [np.cumsum(settled)]
        for rows in kept:
            mask = np.zeros(len(counted), dtype=bool)
            mask[rows] = True
            taken += [np.cumsum(mask)] * 2
        counts = [c.tolist() for c in taken]

        def sums_after(k: int) -> _LoadSums:
            at = [c[k] for c in counts]
            pairs = {
                0: (fits[0](at[1]), fits[2](at[3])),
                1: (fits[1](at[2]), fits[3](at[4])),
            }
            return _LoadSums(wheel_fit(at[0]), pairs, seconds_before + k + 1)

        return ends[counted], sums_after

    def _observe(self, rows: np.ndarray, aux: np.ndarray, settled: bool) -> None:
        """One second's samples: the force per sample (the driveline model is not linear in
        torque), then the second's means (plain floats: a second is a handful of samples)."""
        if self.calibration is not None:
            rows = self.calibration.fit_features(rows)
        n = len(rows)
        speed_col, rpm_col = rows[:, _SPEED], rows[:, _RPM]
        speed, rpm = sum(speed_col.tolist()) / n, sum(rpm_col.tolist()) / n
        gear = self.model.params.nearest_gear(speed, rpm, self._all_gears)
        k = self._models.get(gear)
        if k is None:  # a gear too heavy in its rotating parts for the fit
            return
        force = sum(k.net_force_n(speed_col, rpm_col, rows[:, _TORQUE]).tolist()) / n
        wheel_col, sensed_col = aux[:, 0].tolist(), aux[:, 1].tolist()
        wheel, sensed = sum(wheel_col) / n, sum(sensed_col) / n
        y = force - k.m_rot * wheel
        if not (math.isfinite(wheel) and math.isfinite(y)):
            return
        sums = self._sums
        sums.seconds += 1
        if settled:
            # the wheel speed's fit keeps to the network's gate: its slope, the regressor here,
            # lags the truck by half a second, which the lower gears' accelerations turn into
            # error (no VDC2, tuning seed 13, all of the fit's gate: flat 2.52 %, nothing at
            # one of 3 masses, head wind 5.27 %)
            z = (wheel, 1.0)
            sums.wheel.add(z, z, y)
        if not math.isfinite(sensed):
            return
        grade, self._grade = self._grade, sensed - wheel
        # this second's wheel slope, and it plus the grade the last second read (from the
        # second one on)
        instruments = (wheel,) if grade is None else (wheel, wheel + grade)
        no_term, term = sums.accelerometer[0], sums.accelerometer[1]
        for instrument, two, three in zip(instruments, no_term, term, strict=False):
            two.add((instrument, 1.0), (sensed, 1.0), y)
            three.add((instrument, speed, 1.0), (sensed, speed, 1.0), y)

    def estimate(self) -> FitEstimate | None:
        """The fit of the preferred regressor with enough seconds, of this load's seconds and
        the earlier load's while they agree (`new_load`); None while undetermined."""
        return self._estimate_of(self._fitted_sums(self._sums)[0])

    def _fitted_sums(self, sums: _LoadSums) -> tuple[_LoadSums, bool | None]:
        """This load's seconds, with the earlier load's where this load's own fit, with
        min_seconds and within carry_max_se_pct, agrees with theirs within carry_sigmas; and
        whether it agrees (None: no earlier load, or this load's own fit cannot tell yet)."""
        earlier = self._earlier
        if earlier is None:
            return sums, None
        own = self._estimate_of(sums)
        cfg = self.config
        if own is None or own.seconds < cfg.min_seconds or not own.se_pct <= cfg.carry_max_se_pct:
            return sums, None  # not yet sure enough to tell (a few seconds' error says little)
        before_sums, before = earlier
        limit = cfg.carry_sigmas * math.hypot(own.se_kg, before.se_kg)
        if abs(own.mass_kg - before.mass_kg) > limit:
            return sums, False  # another load, as far as this load's seconds tell now
        return before_sums + sums, True

    def _estimate_of(self, sums: _LoadSums) -> FitEstimate | None:
        seconds = sums.seconds
        cfg = self.config
        with_speed = int(cfg.speed_term and seconds >= cfg.speed_term_seconds)
        for source in SOURCES:
            fits: tuple[_Sums, ...]
            if source == "accelerometer":
                fits = sums.accelerometer[with_speed]
                if fits[0].n < cfg.min_accelerometer_share * seconds:
                    continue
            else:
                fits = (sums.wheel,)
            # of its instruments' fits, the surer (the first where they are as sure)
            solved = [(fit, r) for fit in fits if (r := fit.solve()) is not None]
            if not solved:
                continue
            best, (m, d, se) = min(solved, key=lambda fit: fit[1][2])
            if self.calibration is not None:
                m, se = self.calibration.fit_mass(m, se)
            return FitEstimate(m, se, best.n, source, d, sums.wheel.n)
        return None

    def publishable(self, fit: FitEstimate | None) -> bool:
        cfg = self.config
        return (
            fit is not None
            and fit.mass_kg > 0
            and fit.seconds >= cfg.min_seconds
            and fit.gated_seconds >= cfg.min_gated_seconds
            and fit.se_pct
            <= (cfg.max_se_pct if fit.source == "accelerometer" else cfg.wheel_max_se_pct)
        )


__all__ = ["SOURCES", "FitEstimate", "TripFit", "TripFitConfig"]
