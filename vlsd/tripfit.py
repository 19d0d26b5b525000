"""The trip fit: the mass from every gated second since the load last changed, with grade, wind
and rolling resistance kept out of it.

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

Observations are 1-s means (the pipeline's hop) of consecutive gated samples, so neighbouring
observations are nearly independent and the slope's standard error, from the residuals, means
what it says. The fit is published when its relative standard error is at most
`TripFitConfig.max_se_pct` after `min_seconds` of gated driving (`bench/published.py` compares
the defaults on tuning seeds of the test cycle; `vlsd evaluate --conditions` judges them on its
own seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlsd.pipeline.config import FEATURES
from vlsd.rls import DrivelineModel
from vlsd.truck import REFERENCE_TRUCK, TruckParams

_SPEED = FEATURES.index("speed_mps")
_RPM = FEATURES.index("engine_speed_rpm")
_TORQUE = FEATURES.index("engine_torque_nm")
SOURCES = ("accelerometer", "wheel")  # what the fit's regressor is, in order of preference
# a fit's matrix is inverted by numpy's LU rather than its adjugate where the determinant's
# terms cancel to within this share of their size (the adjugate loses the digits they share)
CANCELLATION = 1e-6


@dataclass(frozen=True)
class TripFitConfig:
    max_se_pct: float = 1.0  # publishable: the slope's standard error within this share
    min_seconds: int = 20  # 1-s observations at least before anything is published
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

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_se_pct) and self.max_se_pct > 0):
            raise ValueError(f"Expected max_se_pct > 0, but got {self.max_se_pct}.")
        for name in ("min_seconds", "speed_term_seconds"):
            if getattr(self, name) < 3:
                raise ValueError(f"Expected {name} >= 3, but got {getattr(self, name)}.")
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


class TripFit:
    """Feed it gated samples (`add`: network inputs and the pipeline's `aux` accelerations);
    `estimate()` gives the fit, `publishable()` whether it may be published."""

    def __init__(
        self,
        params: TruckParams = REFERENCE_TRUCK,
        config: TripFitConfig | None = None,
        calibration: Any = None,
        gears: tuple[int, ...] = (),
    ) -> None:
        self.config = config or TripFitConfig()
        self.model = DrivelineModel.of(params, params.top_gear)
        # the gated gears (empty: the top gear alone), each second's the one its engine speed
        # over wheel speed gives
        self.gears = gears or (params.top_gear,)
        self._models = {g: DrivelineModel.of(params, g) for g in self.gears}
        self.calibration = calibration  # vlsd.calibration.Calibration (fit_features, fit_mass)
        self.reset()

    def reset(self) -> None:
        """A new load: forget every observation."""
        self._wheel = _Sums(2)
        # the accelerometer's fits, without and with the speed term, each a pair by instrument:
        # the wheel slope, and the wheel slope plus the last second's grade
        self._accelerometer = {term: (_Sums(2 + term), _Sums(2 + term)) for term in (0, 1)}
        self._grade: float | None = None  # the last second's accelerometer minus wheel slope
        self._block: list[np.ndarray] = []
        self._block_aux: list[np.ndarray] = []
        self._last_t: float | None = None

    def add(self, t_s: float, x: np.ndarray, aux: np.ndarray, dt: float) -> None:
        """Consecutive gated samples ending at t_s (rows of `x` in FEATURES order, `aux` in
        vlsd.pipeline.windows.AUX order), `dt` apart. Rows at or before the last one added are
        skipped, so overlapping windows can be fed whole."""
        n = x.shape[0]
        t_s = float(t_s)
        # row i is at t_s - dt * (n - 1 - i): the new ones are those after the last one added
        start = 0
        if self._last_t is not None:
            after = self._last_t + 0.5 * dt
            start = n
            while start > 0 and t_s - dt * (n - start) > after:
                start -= 1
            if start == n:
                return
            if t_s - dt * (n - 1 - start) > self._last_t + 1.5 * dt:  # a gap: not whole
                self._block, self._block_aux = [], []
        else:
            self._block, self._block_aux = [], []
        self._last_t = t_s
        per_block = max(1, round(1.0 / dt))
        block, block_aux = self._block, self._block_aux  # the second so far, in pieces
        have = sum(len(piece) for piece in block)
        while start < n:
            end = min(n, start + per_block - have)
            block.append(x[start:end])
            block_aux.append(aux[start:end])
            have += end - start
            start = end
            if have == per_block:
                whole = len(block) == 1
                self._observe(
                    block[0] if whole else np.concatenate(block),
                    block_aux[0] if whole else np.concatenate(block_aux),
                )
                block, block_aux, have = [], [], 0
        self._block, self._block_aux = block, block_aux

    def _observe(self, rows: np.ndarray, aux: np.ndarray) -> None:
        """One second's samples: the force per sample (the driveline model is not linear in
        torque), then the second's means (plain floats: a second is a handful of samples)."""
        if self.calibration is not None:
            rows = self.calibration.fit_features(rows)
        n = len(rows)
        speed_col, rpm_col = rows[:, _SPEED], rows[:, _RPM]
        speed, rpm = sum(speed_col.tolist()) / n, sum(rpm_col.tolist()) / n
        k = self._models[self.model.params.nearest_gear(speed, rpm, self.gears)]
        force = sum(k.net_force_n(speed_col, rpm_col, rows[:, _TORQUE]).tolist()) / n
        wheel_col, sensed_col = aux.T.tolist()
        wheel, sensed = sum(wheel_col) / n, sum(sensed_col) / n
        y = force - k.m_rot * wheel
        if not (math.isfinite(wheel) and math.isfinite(y)):
            return
        z = (wheel, 1.0)
        self._wheel.add(z, z, y)
        if not math.isfinite(sensed):
            return
        grade, self._grade = self._grade, sensed - wheel
        # this second's wheel slope, and it plus the grade the last second read (from the
        # second one on)
        instruments = (wheel,) if grade is None else (wheel, wheel + grade)
        no_term, term = self._accelerometer[0], self._accelerometer[1]
        for instrument, two, three in zip(instruments, no_term, term, strict=False):
            two.add((instrument, 1.0), (sensed, 1.0), y)
            three.add((instrument, speed, 1.0), (sensed, speed, 1.0), y)

    def estimate(self) -> FitEstimate | None:
        """The fit of the preferred regressor with enough seconds; None while undetermined."""
        wheel_n = self._wheel.n
        cfg = self.config
        with_speed = int(cfg.speed_term and wheel_n >= cfg.speed_term_seconds)
        for source in SOURCES:
            fits = self._accelerometer[with_speed] if source == "accelerometer" else (self._wheel,)
            if fits[0].n < cfg.min_accelerometer_share * wheel_n:
                continue
            # of its instruments' fits, the surer (the first where they are as sure)
            solved = [(sums, r) for sums in fits if (r := sums.solve()) is not None]
            if not solved:
                continue
            sums, (m, d, se) = min(solved, key=lambda fit: fit[1][2])
            if self.calibration is not None:
                m, se = self.calibration.fit_mass(m, se)
            return FitEstimate(m, se, sums.n, source, d)
        return None

    def publishable(self, fit: FitEstimate | None) -> bool:
        cfg = self.config
        return (
            fit is not None
            and fit.mass_kg > 0
            and fit.seconds >= cfg.min_seconds
            and fit.se_pct <= cfg.max_se_pct
        )


__all__ = ["SOURCES", "FitEstimate", "TripFit", "TripFitConfig"]
