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
    floats as it adds (numpy's per-call cost is far more than the arithmetic of matrices this
    small); solved by `_solved`, which takes one state of the sums or many (`columns`)."""

    __slots__ = ("n", "k", "za", "zz", "aa", "zy", "ay", "yy")

    def __init__(self, k: int = 2) -> None:
        if k not in (2, 3):
            raise ValueError(f"Expected a fit of 2 or 3 terms, but got {k}.")
        self.n = 0
        self.k = k
        # the k x k sums row by row (za[i * k + j]: the sum of z_i a_j), the k-vectors
        self.za, self.zz, self.aa = [0.0] * (k * k), [0.0] * (k * k), [0.0] * (k * k)
        self.zy, self.ay = [0.0] * k, [0.0] * k
        self.yy = 0.0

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

    def add_many(self, z: np.ndarray, a: np.ndarray, y: np.ndarray) -> _Columns:
        """`add` for each row of z and a (rows x k) and y, in order (numpy's cumulative sums
        add in the same order as `add`); the sums after each number of rows (column c: after
        the first c)."""
        m, k = len(y), self.k
        z, a, y = z.reshape(m, k), a.reshape(m, k), y.reshape(m)

        def running(start: list[float], terms: np.ndarray) -> np.ndarray:
            return np.cumsum(np.vstack([np.asarray(start)[None], terms]), axis=0)

        out = _Columns(
            k,
            self.n + np.arange(m + 1),
            running(self.za, (z[:, :, None] * a[:, None, :]).reshape(m, k * k)),
            running(self.zz, (z[:, :, None] * z[:, None, :]).reshape(m, k * k)),
            running(self.aa, (a[:, :, None] * a[:, None, :]).reshape(m, k * k)),
            running(self.zy, z * y[:, None]),
            running(self.ay, a * y[:, None]),
            running([self.yy], (y * y)[:, None])[:, 0],
        )
        last = out.state(m)
        self.n, self.yy = last.n, last.yy
        self.za, self.zz, self.aa, self.zy, self.ay = last.za, last.zz, last.aa, last.zy, last.ay
        return out

    def __add__(self, other: _Sums) -> _Sums:
        """The sums of both fits' observations (one fit of them all)."""
        out = _Sums(self.k)
        out.n = self.n + other.n
        for name in ("za", "zz", "aa", "zy", "ay"):
            pairs = zip(getattr(self, name), getattr(other, name), strict=True)
            setattr(out, name, [a + b for a, b in pairs])
        out.yy = self.yy + other.yy
        return out

    def columns(self) -> _Columns:
        """The sums as one column."""
        za, zz, aa, zy, ay = (np.array([v]) for v in (self.za, self.zz, self.aa, self.zy, self.ay))
        return _Columns(self.k, np.array([self.n]), za, zz, aa, zy, ay, np.array([self.yy]))

    def solve(self) -> tuple[float, float, float] | None:
        """(slope, intercept, slope's standard error), None while not determined."""
        ok, slope, intercept, se = _solved(self.columns())
        return (float(slope[0]), float(intercept[0]), float(se[0])) if ok[0] else None


@dataclass
class _Columns:
    """Many states of one fit's sums side by side, one column each (`_Sums`' fields as
    arrays: za (m, k * k), zy (m, k), n and yy (m,)): what `_solved` reads."""

    k: int
    n: np.ndarray
    za: np.ndarray
    zz: np.ndarray
    aa: np.ndarray
    zy: np.ndarray
    ay: np.ndarray
    yy: np.ndarray

    def take(self, rows: np.ndarray) -> _Columns:
        return _Columns(self.k, *(getattr(self, f)[rows] for f in _COLUMN_FIELDS))

    def plus(self, sums: _Sums) -> _Columns:
        """Each state with `sums` added (`_Sums.__add__`)."""
        added = (getattr(self, f) + np.asarray(getattr(sums, f)) for f in _COLUMN_FIELDS)
        return _Columns(self.k, *added)

    def state(self, c: int) -> _Sums:
        """One column as `_Sums`."""
        out = _Sums(self.k)
        out.n = int(self.n[c])
        out.za, out.zz, out.aa = self.za[c].tolist(), self.zz[c].tolist(), self.aa[c].tolist()
        out.zy, out.ay, out.yy = self.zy[c].tolist(), self.ay[c].tolist(), float(self.yy[c])
        return out


_COLUMN_FIELDS = ("n", "za", "zz", "aa", "zy", "ay", "yy")  # _Columns' arrays, in order


def _solved(fit: _Columns) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per column: whether the fit is determined, its slope, intercept and the slope's standard
    error. Each column's arithmetic in the order plain floats would take it (numpy's float64
    operations round alike), so one column or many give the same."""
    k = fit.k
    za, zz, aa, zy, ay = (getattr(fit, f).T for f in ("za", "zz", "aa", "zy", "ay"))
    rows = range(k)
    with np.errstate(all="ignore"):  # undetermined columns' values are not read
        inv, ok = _inverse(za, k)  # the normal equations with instruments: Z'A beta = Z'y
        ok &= fit.n > k
        beta = [sum(inv[i * k + j] * zy[j] for j in rows) for i in rows]
        quad_aa = sum(beta[i] * sum(aa[i * k + j] * beta[j] for j in rows) for i in rows)
        rss = fit.yy - 2.0 * sum(b * v for b, v in zip(beta, ay, strict=True)) + quad_aa
        s2 = np.maximum(rss, 0.0) / (fit.n - k)
        # Var(beta) = s2 (Z'A)^-1 Z'Z (A'Z)^-1; the slope's, from the inverse's first row
        r0 = inv[:k]
        var = s2 * sum(r0[i] * sum(zz[i * k + j] * r0[j] for j in rows) for i in rows)
        return ok, np.asarray(beta[0]), np.asarray(beta[-1]), np.sqrt(np.maximum(var, 0.0))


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

    def columns(self) -> _LoadColumns:
        """The sums as one column."""
        accelerometer = {
            term: (fits[0].columns(), fits[1].columns())
            for term, fits in self.accelerometer.items()
        }
        return _LoadColumns(self.wheel.columns(), accelerometer, np.array([self.seconds]))


@dataclass
class _LoadColumns:
    """Many states of one load's sums side by side (`_LoadSums`' fits as `_Columns`)."""

    wheel: _Columns
    accelerometer: dict[int, tuple[_Columns, _Columns]]
    seconds: np.ndarray

    def take(self, rows: np.ndarray) -> _LoadColumns:
        accelerometer = {
            term: (fits[0].take(rows), fits[1].take(rows))
            for term, fits in self.accelerometer.items()
        }
        return _LoadColumns(self.wheel.take(rows), accelerometer, self.seconds[rows])

    def plus(self, sums: _LoadSums) -> _LoadColumns:
        """Each state with `sums` added (`_LoadSums.__add__`)."""
        accelerometer = {
            term: (
                fits[0].plus(sums.accelerometer[term][0]),
                fits[1].plus(sums.accelerometer[term][1]),
            )
            for term, fits in self.accelerometer.items()
        }
        return _LoadColumns(self.wheel.plus(sums.wheel), accelerometer, self.seconds + sums.seconds)


def _inverse(m: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of each column's k x k matrix (`m`: k * k rows, row by row; k 2 or 3) by its
    adjugate, and whether it has one; a singular or nearly singular matrix (its determinant's
    terms cancel to within CANCELLATION) by numpy's LU, whose verdict on it stands."""
    if k == 2:
        a, b, c, d = m
        terms: tuple[np.ndarray, ...] = (a * d, -b * c)
        adj = [d, -b, -c, a]
    else:
        a, b, c, d, e, f, g, h, i = m
        c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
        terms = (a * c0, b * c1, c * c2)
        adj = [c0, c * h - b * i, b * f - c * e, c1, a * i - c * g, c * d - a * f, c2]
        adj += [b * g - a * h, a * e - b * d]
    det = sum(terms)
    ok = np.isfinite(det) & (np.abs(det) > CANCELLATION * sum(map(np.abs, terms)))
    inv = np.array([v / det for v in adj])
    for col in np.flatnonzero(~ok).tolist():
        try:
            lu = np.linalg.inv(m[:, col].reshape(k, k))
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(lu)):
            inv[:, col], ok[col] = lu.ravel(), True
    return inv, ok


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
                fitted = self._estimates(sums.columns())[0]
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
        counted, columns_after = self._observe_many(*observed)
        steps = np.searchsorted(np.asarray(ends), at[counted], side="right")
        last_of: dict[int, int] = {}  # step -> its last second (among this call's)
        for k, step in enumerate(steps.tolist()):
            last_of[step] = k
        took = sorted(last_of)
        ks = np.array([last_of[step] for step in took], np.int64)
        fitted = dict(zip(took, self._fitted(columns_after(ks)), strict=True))
        return [
            (True, fitted[step]) if step in fitted else (False, None) for step in range(len(ends))
        ]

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
    ) -> tuple[np.ndarray, Callable[[np.ndarray], _LoadColumns]]:
        """`_observe` on arrays, for whole seconds (seconds x samples x columns), the sums and
        the grade left as it leaves them: the samples (of `ends`) that end the seconds counted,
        and a call that gives this load's sums after each k-th of them."""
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

        def columns_after(k: np.ndarray) -> _LoadColumns:
            at = [c[k] for c in taken]
            pairs = {
                0: (fits[0].take(at[1]), fits[2].take(at[3])),
                1: (fits[1].take(at[2]), fits[3].take(at[4])),
            }
            return _LoadColumns(wheel_fit.take(at[0]), pairs, seconds_before + k + 1)

        return ends[counted], columns_after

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
        return self._fitted(self._sums.columns())[0]

    def _fitted_sums(self, sums: _LoadSums) -> tuple[_LoadSums, bool | None]:
        """This load's seconds, with the earlier load's where they agree (`_agrees`), and
        whether they do."""
        agrees = self._agrees(self._estimates(sums.columns())[0])
        if agrees and self._earlier is not None:
            return self._earlier[0] + sums, agrees
        return sums, agrees

    def _agrees(self, own: FitEstimate | None) -> bool | None:
        """Whether this load's own fit, with min_seconds and within carry_max_se_pct, agrees
        with the earlier load's within carry_sigmas (None: no earlier load, or this load's own
        fit cannot tell yet)."""
        earlier = self._earlier
        if earlier is None:
            return None
        cfg = self.config
        if own is None or own.seconds < cfg.min_seconds or not own.se_pct <= cfg.carry_max_se_pct:
            return None  # not yet sure enough to tell (a few seconds' error says little)
        before = earlier[1]
        limit = cfg.carry_sigmas * math.hypot(own.se_kg, before.se_kg)
        # False: another load, as far as this load's seconds tell now
        return not abs(own.mass_kg - before.mass_kg) > limit

    def _fitted(self, columns: _LoadColumns) -> list[FitEstimate | None]:
        """`estimate()` for each state of this load's sums: of them, or of them and the earlier
        load's where they agree."""
        own = self._estimates(columns)
        earlier = self._earlier
        if earlier is None:
            return own
        agree = [self._agrees(fit) is True for fit in own]
        if not any(agree):
            return own
        rows = np.flatnonzero(agree)
        both = iter(self._estimates(columns.take(rows).plus(earlier[0])))
        return [next(both) if a else fit for fit, a in zip(own, agree, strict=True)]

    def _estimates(self, columns: _LoadColumns) -> list[FitEstimate | None]:
        """The fit for each state of a load's sums: the first regressor of SOURCES with enough
        seconds that is determined, of its instruments' fits the surer (the first where they
        are as sure); None where none is."""
        cfg = self.config
        seconds = columns.seconds
        m = len(seconds)
        mass, se, intercept = np.full(m, math.nan), np.full(m, math.nan), np.full(m, math.nan)
        used = np.zeros(m, np.int64)  # the chosen fit's observations
        source = np.full(m, -1)  # into SOURCES
        with_speed = seconds >= cfg.speed_term_seconds if cfg.speed_term else np.zeros(m, bool)
        for term in (0, 1):  # the accelerometer's fits: the speed term's where it is due
            rows = np.flatnonzero(with_speed == bool(term))
            fits = [fit.take(rows) for fit in columns.accelerometer[term]]
            enough = ~(fits[0].n < cfg.min_accelerometer_share * seconds[rows])
            (ok_a, *first), (ok_b, *second) = _solved(fits[0]), _solved(fits[1])
            ok_a, ok_b = ok_a & enough, ok_b & enough
            surer = ok_b & (~ok_a | (second[2] < first[2]))
            for pick, fit, (m_, d_, se_) in (
                (ok_a & ~surer, fits[0], first),
                (surer, fits[1], second),
            ):
                at = rows[pick]
                mass[at], intercept[at], se[at], used[at] = (
                    m_[pick],
                    d_[pick],
                    se_[pick],
                    fit.n[pick],
                )
                source[at] = SOURCES.index("accelerometer")
        rows = np.flatnonzero(source < 0)  # the wheel speed's fit
        wheel = columns.wheel.take(rows)
        ok, m_, d_, se_ = _solved(wheel)
        at = rows[ok]
        mass[at], intercept[at], se[at], used[at] = m_[ok], d_[ok], se_[ok], wheel.n[ok]
        source[at] = SOURCES.index("wheel")
        out: list[FitEstimate | None] = []
        fields = (mass.tolist(), se.tolist(), used.tolist(), source.tolist(), intercept.tolist())
        for m_k, se_k, n_k, source_k, d_k, gated in zip(
            *fields, columns.wheel.n.tolist(), strict=True
        ):
            if source_k < 0:
                out.append(None)
                continue
            if self.calibration is not None:
                m_k, se_k = self.calibration.fit_mass(m_k, se_k)
            out.append(FitEstimate(m_k, se_k, n_k, SOURCES[source_k], d_k, gated))
        return out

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
