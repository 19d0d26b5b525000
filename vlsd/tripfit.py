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
the regressor), so the slope is an instrumental-variables estimate: the instrument is the wheel
speed's slope, which holds the truck's acceleration as s does but not the accelerometer's noise.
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
    length k with the constant 1 last (the intercept); beta[0] is the mass."""

    __slots__ = ("n", "za", "zz", "aa", "zy", "ay", "yy")

    def __init__(self, k: int = 2) -> None:
        self.n = 0
        self.za, self.zz, self.aa = np.zeros((k, k)), np.zeros((k, k)), np.zeros((k, k))
        self.zy, self.ay = np.zeros(k), np.zeros(k)
        self.yy = 0.0

    def add(self, z: np.ndarray, a: np.ndarray, y: float) -> None:
        self.n += 1
        self.za += np.outer(z, a)
        self.zz += np.outer(z, z)
        self.aa += np.outer(a, a)
        self.zy += z * y
        self.ay += a * y
        self.yy += y * y

    def solve(self) -> tuple[float, float, float] | None:
        """(slope, intercept, slope's standard error), None while not determined."""
        k = len(self.zy)
        if self.n <= k:
            return None
        try:
            inv = np.linalg.inv(self.za)  # the normal equations with instruments: Z'A beta = Z'y
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(inv)):
            return None
        beta = inv @ self.zy
        rss = self.yy - 2.0 * float(beta @ self.ay) + float(beta @ self.aa @ beta)
        s2 = max(rss, 0.0) / (self.n - k)
        var = s2 * float((inv @ self.zz @ inv.T)[0, 0])  # Var(beta) = s2 (Z'A)^-1 Z'Z (A'Z)^-1
        return float(beta[0]), float(beta[-1]), math.sqrt(max(var, 0.0))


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
        self._fits = {source: _Sums(2) for source in SOURCES}
        self._speed_fit = _Sums(3)  # the accelerometer's, with the speed term
        self._block: list[np.ndarray] = []
        self._block_aux: list[np.ndarray] = []
        self._last_t: float | None = None

    def add(self, t_s: float, x: np.ndarray, aux: np.ndarray, dt: float) -> None:
        """Consecutive gated samples ending at t_s (rows of `x` in FEATURES order, `aux` in
        vlsd.pipeline.windows.AUX order), `dt` apart. Rows at or before the last one added are
        skipped, so overlapping windows can be fed whole."""
        n = x.shape[0]
        times = t_s - dt * np.arange(n - 1, -1, -1)
        if self._last_t is not None:
            new = times > self._last_t + 0.5 * dt
            if not new.any():
                return
            if times[new][0] > self._last_t + 1.5 * dt:  # a gap: the block so far is not whole
                self._block, self._block_aux = [], []
            x, aux, times = x[new], aux[new], times[new]
        else:
            self._block, self._block_aux = [], []
        self._last_t = float(times[-1])
        per_block = max(1, round(1.0 / dt))
        for row, acc in zip(x, aux, strict=True):
            self._block.append(row)
            self._block_aux.append(acc)
            if len(self._block) == per_block:
                self._observe(np.asarray(self._block), np.asarray(self._block_aux))
                self._block, self._block_aux = [], []

    def _observe(self, rows: np.ndarray, aux: np.ndarray) -> None:
        """One second's samples: the force per sample (the driveline model is not linear in
        torque), then the second's means."""
        if self.calibration is not None:
            rows = self.calibration.fit_features(rows)
        speed, rpm = float(np.mean(rows[:, _SPEED])), float(np.mean(rows[:, _RPM]))
        k = self._models[self.model.params.nearest_gear(speed, rpm, self.gears)]
        force = k.net_force_n(rows[:, _SPEED], rows[:, _RPM], rows[:, _TORQUE])
        wheel, sensed = (float(v) for v in aux.mean(axis=0))
        y = float(np.mean(force)) - k.m_rot * wheel
        if not (math.isfinite(wheel) and math.isfinite(y)):
            return
        z = np.array((wheel, 1.0))
        self._fits["wheel"].add(z, z, y)
        if math.isfinite(sensed):
            self._fits["accelerometer"].add(z, np.array((sensed, 1.0)), y)
            z = np.array((wheel, speed, 1.0))
            self._speed_fit.add(z, np.array((sensed, speed, 1.0)), y)

    def estimate(self) -> FitEstimate | None:
        """The fit of the preferred regressor with enough seconds; None while undetermined."""
        wheel_n = self._fits["wheel"].n
        cfg = self.config
        with_speed = cfg.speed_term and wheel_n >= cfg.speed_term_seconds
        for source in SOURCES:
            sums = self._fits[source]
            if source == "accelerometer" and with_speed:
                sums = self._speed_fit
            if source == "accelerometer" and sums.n < cfg.min_accelerometer_share * wheel_n:
                continue
            solved = sums.solve()
            if solved is None:
                continue
            m, d, se = solved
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
