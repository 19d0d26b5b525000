"""Model-based baseline: recursive least squares (RLS) with forgetting for the vehicle mass.

The method follows Vahidi, Stefanopoulou and Peng (2005), "Recursive least squares with
forgetting for online estimation of vehicle mass and road grade", Vehicle System Dynamics 43(1),
restricted to the mass on a flat road (the seed paper's setting), and is fed the same gated
windows as the LSTM (rows in `FEATURES` order, `PipelineConfig.sample_rate_hz`).
`RlsMassGradeEstimator` (end of the module) is the paper's full method: mass and grade together.

Model (the seed paper's eqs (1)-(5), flat road, no brake, clutch closed in `gear`)::

    (m + m_rot) * a = F_traction - F_aero - mu(m) * m * g
    =>  y = m * phi,   y = F_traction - F_aero - m_rot * a,   phi = a + g * mu(m)

F_traction comes from the reported J1939 torque with the configured truck's model
(`TruckParams`): net torque = indicated (SPN 513) + motoring curve at the engine speed (the
friction, negative), minus the auxiliaries' torque, times the gear ratio and the gearbox
efficiency (divided by it when the engine brakes), minus the axle loss, times final drive over
wheel radius. mu(m) is VECTO's load-dependent coefficient; since both axles scale as
m ** (beta - 1) it is evaluated exactly at the current estimate (a pseudo-linear regression)
rather than at a fixed nominal mass (6.8 t vs 10.8 t: 5 % apart, ~1 % of phi at 0.4 m/s2).

Signals. `accel_from="speed"` (default) differentiates the wheel speed (CCVS1): the speed step
(v[k] - v[k-1]) / dt is paired with F_net at the centre of that step, shifted back by
`speed_lag_s` (the held CCVS1 value is on average half its 100-ms period older than the 10-ms
EEC1 torque; 0.05 s, physical, not fitted). Both sequences and the constant 1 (which carries
g * mu) pass through the same 2nd-order Butterworth low-pass (bilinear, prewarped; the filter
of the paper's ref. [8]) started at rest, so y = m * phi holds for the filtered values from
the first sample on (linear filter, one initial state for all) while the differentiated speed
noise (~0.2 m/s2 per raw step) that would bias the estimate low (noise in phi) is removed.
Starting the filters in steady state on the first value instead let that first noisy step
dominate a window (tried: 5.2 % RMS at best on the tuning set, against 1.9 % from rest).
`accel_from="signal"` uses the VDC2/ACCS column (0.1 m/s2 J1939 resolution, per-run bias):
far worse, kept for comparison.

Excitation threshold. A sample updates the estimate only if |a_filtered| >= `min_accel_mps2`
(0.1 m/s2, the |a| rule of the seed paper's ref. [7]). The threshold is on the inertial part
of phi, not on |phi|: at constant speed phi = g * mu ~ 0.07 m/s2 is nowhere near zero, and a
mass from rolling resistance alone divides every force error by 0.07 m/s2 (60 N -> ~800 kg).
Skipped samples neither update nor forget (no covariance wind-up), so a window without
excitation returns the prior (`updates == 0`, `variance == initial_variance`).

Covariance. P is kept in kg2 (RLS with forgetting scaled by the residual variance
`noise_n ** 2`), so `variance` is a mass variance. It is optimistic: the filtered residuals
are correlated over seconds and the ECU's torque-map error is systematic.

Defaults, tuned on training-grid manoeuvres only (never on the WLTC test windows): 467 windows
of `DatasetSpec(range_t=4, masses=5, manoeuvre_stride=4)` (6.8..10.8 t), checked on 367
held-out windows (manoeuvres `training_grid()[2::4]` at 7.3/8.3/9.3/10.3 t, other seeds).
Tried forgetting 0.9..1, cutoff none/0.2..2 Hz, threshold 0..0.2 m/s2, speed lag 0..0.1 s,
prior sd 0.5..20 t, noise 100..1000 N, accelerometer vs speed:

- forgetting 0.995: 0.98..1 are equal within 0.06 % RMS in a 10-s window; 0.95 +0.3..0.5 %,
  0.9 +1.2..1.3 %. 0.995 keeps `update` able to follow a load change when streaming (memory ~200
  excited samples, ~20 s of acceleration).
- cutoff 0.3 Hz: 0.2 within 0.15 %, 0.5 Hz +0.2 % RMS, 1 Hz 10 % RMS, no filter -51 % bias
  (noise in phi).
- min_accel 0.1 m/s2: the lowest RMS over all windows among thresholds > 0; 0.02-0.08 let
  noise-driven samples of cruising windows through (max errors 32-46 %); 0.15-0.2 abstain on
  more windows (11-18 %).
- speed_lag 0.05 s: 0.025 within 0.06 %, 0 -0.8 % bias, 0.1 +1.1 % bias.
- prior: mass curb + 2 t (the middle of the paper's widest range), sd 2 t; noise_n 100 N (the
  measured residual sd at the true mass, 60-110 N). A tighter prior (0.5 t) gains ~0.1 % RMS
  by pulling towards the middle of the range: not taken.

Measured with these defaults (held-out set): windows with >= 10 excited samples (90 %):
2.1 % RMS, 96 % within 5 %, bias +0.2 %, worst 13 %; the other 10 % (cruising on the 90 km/h
limiter) return the prior (4.6 % RMS over all windows). Without the ECU torque-map error
1.8 % RMS. min_accel 0 (trusting the rolling-resistance model at steady speed, which this
simulator shares exactly with the estimator) gives 2.1 % RMS over all windows; the
accelerometer instead of the speed 8-13 % RMS.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlsd.pipeline.config import FEATURES
from vlsd.truck import REFERENCE_TRUCK, RPM_TO_RADS, TruckParams

REQUIRED_FEATURES = ("speed_mps", "engine_speed_rpm", "engine_torque_nm", "accel_mps2")
ACCEL_FROM = ("speed", "signal")
SCALAR_BELOW = 8  # estimate_windows runs fewer windows than this one by one


def butterworth2(cutoff_hz: float, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of a 2nd-order Butterworth low-pass, bilinear transform with prewarping."""
    if not 0.0 < cutoff_hz < 0.5 * sample_rate_hz:
        raise ValueError(
            f"Expected a cutoff in (0, {0.5 * sample_rate_hz:g}) Hz (below Nyquist), "
            f"but got {cutoff_hz!r}."
        )
    k = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2.0 * b0, b0])
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm])
    return b, a


_REST = (0.0, 0.0)


@dataclass(frozen=True)
class RlsConfig:
    """The estimator's settings, checked; `RlsMassEstimator`'s keyword arguments (see there)."""

    forgetting: float
    initial_mass_kg: float
    initial_variance: float
    gear: int
    features: tuple[str, ...]
    min_accel_mps2: float
    cutoff_hz: float | None
    accel_from: str
    noise_n: float
    sample_rate_hz: float
    speed_lag_s: float

    def __post_init__(self) -> None:
        if not 0.5 < self.forgetting <= 1.0:
            raise ValueError(
                f"Expected a forgetting factor in (0.5, 1], but got {self.forgetting!r}."
            )
        _check_positive("an initial mass", "kg", self.initial_mass_kg)
        _check_positive("an initial variance", "kg2", self.initial_variance)
        if not (math.isfinite(self.min_accel_mps2) and self.min_accel_mps2 >= 0.0):
            raise ValueError(f"Expected min_accel_mps2 >= 0, but got {self.min_accel_mps2!r}.")
        _check_positive("noise_n", "N", self.noise_n)
        _check_positive("a sample rate", "Hz", self.sample_rate_hz)
        dt = 1.0 / self.sample_rate_hz
        if not (math.isfinite(self.speed_lag_s) and 0.0 <= self.speed_lag_s <= dt):
            raise ValueError(
                f"Expected a speed lag in [0, {dt:g}] s (one sample), but got {self.speed_lag_s!r}."
            )
        if self.accel_from not in ACCEL_FROM:
            raise ValueError(
                f"Expected accel_from one of {', '.join(ACCEL_FROM)}, but got {self.accel_from!r}."
            )
        needed = REQUIRED_FEATURES if self.accel_from == "signal" else REQUIRED_FEATURES[:-1]
        missing = [f for f in needed if f not in self.features]
        if missing:
            raise ValueError(
                f"Expected features including {', '.join(needed)}, "
                f"but got {self.features} (missing {', '.join(missing)})."
            )

    def speed_step_weights(self) -> tuple[float, float, float]:
        """Weights of F_net at rows k, k-1, k-2 matching the speed step v[k] - v[k-1]: its
        interval's centre lies 0.5 + lag/dt samples back."""
        c = 0.5 + self.speed_lag_s * self.sample_rate_hz
        if c <= 1.0:
            return (1.0 - c, c, 0.0)
        return (0.0, 2.0 - c, c - 1.0)


def _check_positive(what: str, unit: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"Expected {what} > 0 {unit}, but got {value!r}.")


@dataclass(frozen=True, eq=False)
class DrivelineModel:
    """The method's model of the truck in one gear: the constants of F_traction - F_aero and
    of mu(m), derived once from a `TruckParams`."""

    params: TruckParams
    ratio: float
    eta: float
    gf_over_r: float
    k_aero: float
    m_rot: float
    g: float
    # mu(m) = mu_ref * (m / m_ref) ** (beta - 1): exact for VECTO's formula (both axles scale
    # with the same power of the load).
    m_ref: float
    mu_ref: float
    mu_exp: float
    m_lo: float  # clamp for mu's argument only
    m_hi: float
    rpm: np.ndarray
    mot: np.ndarray
    rpm_min: float  # the auxiliaries' torque is taken at idle speed at least
    aux_w: float
    ax0: float
    ax_x1: float
    ax_y1: float
    ax_s0: float
    ax_s1: float

    @classmethod
    def of(cls, p: TruckParams, gear: int) -> DrivelineModel:
        if not 1 <= gear <= len(p.gear_ratios):
            raise ValueError(f"Expected a gear in 1..{len(p.gear_ratios)}, but got {gear!r}.")
        x, yl = p.axle_loss_input_nm, p.axle_loss_nm
        return cls(
            params=p,
            ratio=p.gear_ratios[gear - 1],
            eta=p.gear_efficiency[gear - 1],
            gf_over_r=p.final_drive / p.wheel_radius_m,
            k_aero=0.5 * p.air_density_kgpm3 * p.cda_m2,
            m_rot=p.rotating_mass_kg(gear),
            g=p.gravity_mps2,
            m_ref=p.curb_mass_kg,
            mu_ref=p.rolling_resistance_coefficient(p.curb_mass_kg),
            mu_exp=p.rrc_exponent - 1.0,
            m_lo=0.5 * p.curb_mass_kg,
            m_hi=p.max_mass_kg,
            rpm=np.asarray(p.engine_rpm, dtype=np.float64),
            mot=np.asarray(p.motoring_torque_nm, dtype=np.float64),
            rpm_min=p.idle_rpm,
            aux_w=p.aux_power_w,
            ax0=yl[0],
            ax_x1=x[1],
            ax_y1=yl[1],
            ax_s0=(yl[1] - yl[0]) / (x[1] - x[0]),
            ax_s1=(yl[2] - yl[1]) / (x[2] - x[1]),
        )

    def net_force_n(
        self, speed_mps: np.ndarray, rpm: np.ndarray, torque_nm: np.ndarray
    ) -> np.ndarray:
        """F_traction - F_aero (N) from reported speed, engine speed and indicated torque
        (arrays of one shape; the vectorised twin of `RlsMassEstimator._net_force_scalar`)."""
        k = self
        speed = np.asarray(speed_mps, dtype=np.float64)
        rpm_a = np.asarray(rpm, dtype=np.float64)
        t_net = np.asarray(torque_nm, dtype=np.float64) + np.interp(rpm_a, k.rpm, k.mot)
        w = np.maximum(rpm_a, k.rpm_min) * RPM_TO_RADS
        t_cl = t_net - k.aux_w / w
        t_prop = np.where(t_cl > 0.0, t_cl * k.ratio * k.eta, t_cl * k.ratio / k.eta)
        t_abs = np.abs(t_prop)
        loss = np.where(
            t_abs < k.ax_x1,
            k.ax0 + k.ax_s0 * t_abs,
            k.ax_y1 + k.ax_s1 * (t_abs - k.ax_x1),
        )
        return np.asarray((t_prop - loss) * k.gf_over_r - k.k_aero * speed * np.abs(speed))


class RlsMassEstimator:
    """Scalar RLS with exponential forgetting for the mass, one sample (row) at a time.

    `update(row)` takes one row in `features` order and returns the current estimate (kg);
    consecutive rows must be consecutive samples at `sample_rate_hz` (call `reset()` at a gap).
    `estimate_window(x)` resets and runs one window; `estimate_windows(xs)` does the same for a
    stack of windows, vectorised over windows (identical arithmetic). `config` holds the
    checked settings, `model` the truck's constants.
    """

    def __init__(
        self,
        params: TruckParams = REFERENCE_TRUCK,
        forgetting: float = 0.995,
        initial_mass_kg: float | None = None,
        initial_variance: float = 2000.0**2,
        gear: int | None = None,
        features: Sequence[str] = FEATURES,
        *,
        min_accel_mps2: float = 0.1,
        cutoff_hz: float | None = 0.3,
        accel_from: str = "speed",
        noise_n: float = 100.0,
        sample_rate_hz: float = 10.0,
        speed_lag_s: float = 0.05,
    ) -> None:
        if initial_mass_kg is None:
            initial_mass_kg = params.curb_mass_kg + 2000.0  # the middle of R4 = curb + 0..4 t
        gear = params.top_gear if gear is None else gear
        self.model = DrivelineModel.of(params, gear)
        self.config = config = RlsConfig(
            forgetting=float(forgetting),
            initial_mass_kg=float(initial_mass_kg),
            initial_variance=float(initial_variance),
            gear=gear,
            features=tuple(features),
            min_accel_mps2=float(min_accel_mps2),
            cutoff_hz=cutoff_hz,
            accel_from=accel_from,
            noise_n=float(noise_n),
            sample_rate_hz=float(sample_rate_hz),
            speed_lag_s=float(speed_lag_s),
        )
        self.params = params
        self.forgetting = config.forgetting
        self.initial_mass_kg = config.initial_mass_kg
        self.initial_variance = config.initial_variance
        self.gear = gear
        self.features = names = config.features
        self.min_accel_mps2 = config.min_accel_mps2
        self.cutoff_hz = cutoff_hz
        self.accel_from = accel_from
        self.noise_n = config.noise_n
        self.sample_rate_hz = config.sample_rate_hz
        self.speed_lag_s = config.speed_lag_s
        self._wf = config.speed_step_weights()
        self._i_speed = names.index("speed_mps")
        self._i_accel = names.index("accel_mps2") if "accel_mps2" in names else -1
        self._i_rpm = names.index("engine_speed_rpm")
        self._i_torque = names.index("engine_torque_nm")
        self._dt = 1.0 / self.sample_rate_hz
        if cutoff_hz is None:
            self._b: tuple[float, float, float] | None = None
            self._a = (1.0, 0.0, 0.0)
        else:
            b, a = butterworth2(float(cutoff_hz), self.sample_rate_hz)
            self._b = (float(b[0]), float(b[1]), float(b[2]))
            self._a = (1.0, float(a[1]), float(a[2]))
        self._r = self.noise_n**2
        self.window_variances = np.zeros(0)  # set by estimate_windows
        self.window_updates = np.zeros(0, dtype=np.int64)  # set by estimate_windows
        self.reset()

    # -- the model
    def net_force_n(
        self, speed_mps: np.ndarray, rpm: np.ndarray, torque_nm: np.ndarray
    ) -> np.ndarray:
        """F_traction - F_aero (N): `DrivelineModel.net_force_n` of this truck and gear."""
        return self.model.net_force_n(speed_mps, rpm, torque_nm)

    def _net_force_scalar(self, speed: float, rpm: float, torque_nm: float) -> float:
        k = self.model
        t_net = torque_nm + k.params.motoring_torque(rpm)
        w = max(rpm, k.rpm_min) * RPM_TO_RADS
        t_cl = t_net - k.aux_w / w
        t_prop = t_cl * k.ratio * k.eta if t_cl > 0.0 else t_cl * k.ratio / k.eta
        loss = k.params.axle_loss(t_prop)
        return (t_prop - loss) * k.gf_over_r - k.k_aero * speed * abs(speed)

    def rolling_coefficient(self, mass_kg: np.ndarray | float) -> np.ndarray:
        k = self.model
        m = np.clip(np.asarray(mass_kg, dtype=np.float64), k.m_lo, k.m_hi)
        return np.asarray(k.mu_ref * (m / k.m_ref) ** k.mu_exp)

    # -- state
    def reset(self) -> None:
        """Back to the prior: initial mass and variance, filters and differencer empty."""
        self.mass_kg = self.initial_mass_kg
        self.variance = self.initial_variance
        self.updates = 0  # samples that passed the excitation threshold since reset
        self._prev: tuple[float, float, float] | None = None  # speed, F_net, F_net one back
        # Filter states of F_net, a and the constant 1 (all start at rest: see the module doc).
        self._zf = self._za = self._zs = _REST

    def _filter(self, x: float, z: tuple[float, float]) -> tuple[float, tuple[float, float]]:
        b = self._b
        if b is None:
            return x, z
        a1, a2 = self._a[1], self._a[2]
        y = b[0] * x + z[0]
        return y, (b[1] * x - a1 * y + z[1], b[2] * x - a2 * y)

    def update(self, sample: Sequence[float]) -> float:
        """One row in `features` order; returns the mass estimate (kg) after it.

        A row with a non-finite value restarts the differencing and the filters (the estimate
        and its variance are kept)."""
        if len(sample) != len(self.features):
            raise ValueError(
                f"Expected a row of {len(self.features)} values ({', '.join(self.features)}), "
                f"but got {len(sample)}."
            )
        speed = float(sample[self._i_speed])
        rpm = float(sample[self._i_rpm])
        torque = float(sample[self._i_torque])
        a_sig = float(sample[self._i_accel]) if self.accel_from == "signal" else 0.0
        if not all(map(math.isfinite, (speed, rpm, torque, a_sig))):
            self._prev = None
            self._zf = self._za = self._zs = _REST
            return self.mass_kg
        f_net = self._net_force_scalar(speed, rpm, torque)
        if self.accel_from == "speed":
            prev = self._prev
            if prev is None:
                self._prev = (speed, f_net, f_net)
                return self.mass_kg
            self._prev = (speed, f_net, prev[1])
            a_raw = (speed - prev[0]) / self._dt
            w0, w1, w2 = self._wf
            f_raw = w0 * f_net + w1 * prev[1] + w2 * prev[2]
        else:
            a_raw = a_sig
            f_raw = f_net
        f_f, self._zf = self._filter(f_raw, self._zf)
        a_f, self._za = self._filter(a_raw, self._za)
        s_f, self._zs = self._filter(1.0, self._zs)
        if abs(a_f) < self.min_accel_mps2:
            return self.mass_kg
        k = self.model
        m = min(max(self.mass_kg, k.m_lo), k.m_hi)
        phi = a_f + s_f * k.g * k.mu_ref * (m / k.m_ref) ** k.mu_exp
        y = f_f - k.m_rot * a_f
        p = self.variance / self.forgetting
        gain = p * phi / (self._r + phi * phi * p)
        self.mass_kg += gain * (y - phi * self.mass_kg)
        self.variance = (1.0 - gain * phi) * p
        self.updates += 1
        return self.mass_kg

    # -- windows
    def estimate_window(self, x: np.ndarray) -> float:
        """Reset, run the window's rows (T, F) through `update`, return the final estimate (kg).

        Afterwards `mass_kg`, `variance` and `updates` describe this window."""
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != len(self.features):
            raise ValueError(
                f"Expected a window of shape (T, {len(self.features)}), but got shape {arr.shape}."
            )
        self.reset()
        for row in arr.tolist():
            self.update(row)
        return self.mass_kg

    def estimate_windows(self, xs: np.ndarray) -> np.ndarray:
        """Final estimates (kg) of windows (N, T, F), each from the prior: the same arithmetic
        as `estimate_window`, vectorised over N (windows holding a non-finite value go through
        `estimate_window`). `window_variances` holds each window's final variance; the
        estimator is left reset."""
        arr = np.asarray(xs, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[2] != len(self.features):
            raise ValueError(
                f"Expected windows of shape (N, T, {len(self.features)}), "
                f"but got shape {arr.shape}."
            )
        n = arr.shape[0]
        if n < SCALAR_BELOW:  # numpy's per-call overhead beats the vector loop for a few windows
            masses, variances, updates = [], [], []
            for w in arr:
                masses.append(self.estimate_window(w))
                variances.append(self.variance)
                updates.append(self.updates)
            self.window_variances = np.array(variances)
            self.window_updates = np.array(updates, dtype=np.int64)
            self.reset()
            return np.array(masses)
        used_cols = [self._i_speed, self._i_rpm, self._i_torque]
        if self.accel_from == "signal":
            used_cols.append(self._i_accel)
        bad = np.asarray(~np.isfinite(arr[:, :, used_cols]).all(axis=(1, 2)), dtype=bool)
        if bad.any():
            arr = arr.copy()
            arr[bad] = 0.0  # estimated one by one below; zeros keep the vector pass quiet
        speed = arr[:, :, self._i_speed]
        f_net = self.net_force_n(speed, arr[:, :, self._i_rpm], arr[:, :, self._i_torque])
        if self.accel_from == "speed":
            a_raw = np.diff(speed, axis=1) / self._dt
            w0, w1, w2 = self._wf
            back2 = np.concatenate([f_net[:, :1], f_net[:, :-2]], axis=1)[:, : a_raw.shape[1]]
            f_raw = w0 * f_net[:, 1:] + w1 * f_net[:, :-1] + w2 * back2
        else:
            a_raw = arr[:, :, self._i_accel]
            f_raw = f_net
        f_f = self._filter_block(f_raw)
        a_f = self._filter_block(a_raw)
        s_f = self._filter_block(np.ones((1, a_raw.shape[1])))[0]
        theta = np.full(n, self.initial_mass_kg)
        p_var = np.full(n, self.initial_variance)
        used = np.zeros(n, dtype=np.int64)
        model = self.model
        g, lam, r, m_rot = model.g, self.forgetting, self._r, model.m_rot
        g_mu = g * model.mu_ref
        m_lo, m_hi, m_ref, mu_exp = model.m_lo, model.m_hi, model.m_ref, model.mu_exp
        for k in range(a_f.shape[1]):
            a = a_f[:, k]
            use = np.abs(a) >= self.min_accel_mps2
            if not use.any():
                continue
            m = np.clip(theta, m_lo, m_hi)
            phi = a + s_f[k] * g_mu * (m / m_ref) ** mu_exp
            y = f_f[:, k] - m_rot * a
            p = np.where(use, p_var / lam, p_var)
            gain = np.where(use, p * phi / (r + phi * phi * p), 0.0)
            theta = theta + gain * (y - phi * theta)
            p_var = (1.0 - gain * phi) * p
            used += use
        for i in np.flatnonzero(bad):
            theta[i] = self.estimate_window(np.asarray(xs[i], dtype=np.float64))
            p_var[i] = self.variance
            used[i] = self.updates
        self.window_variances = p_var
        self.window_updates = used
        self.reset()
        return theta

    def _filter_block(self, x: np.ndarray) -> np.ndarray:
        """The Butterworth along axis 1 of (N, T), from rest (the twin of `_filter`)."""
        b = self._b
        if b is None or x.shape[1] == 0:
            return x.copy()
        a1, a2 = self._a[1], self._a[2]
        out = np.empty_like(x)
        z0 = np.zeros(x.shape[0])
        z1 = np.zeros(x.shape[0])
        for k in range(x.shape[1]):
            xk = x[:, k]
            yk = b[0] * xk + z0
            z0 = b[1] * xk - a1 * yk + z1
            z1 = b[2] * xk - a2 * yk
            out[:, k] = yk
        return out


GRADE_FROM = ("estimate", "accelerometer")


class RlsMassGradeEstimator:
    """Mass and road grade together: RLS with multiple forgetting factors (Vahidi, Stefanopoulou
    and Peng 2005, "Recursive least squares with forgetting for online estimation of vehicle mass
    and road grade: theory and experiments", Vehicle System Dynamics 43(1), 31-55).

    The longitudinal model with the grade θ (small angle: cos θ = 1), in the paper's linear form::

        a + g * mu(m) = (F_net - m_rot * a) / m - g * sin(θ)
        =>  y = phi1 * (1/m) + phi2 * sin(θ),  y = a + g mu,  phi1 = F_net - m_rot a,  phi2 = -g

    Two stages, each a scalar RLS with its own forgetting factor on the residual left by the
    other's latest value (the paper's multiple-forgetting method): the mass (1/m) forgets
    slowly (`forgetting_mass`, it is constant over a trip), the grade fast (`forgetting_grade`,
    it changes with the road). The mass stage updates only on excited samples (|a| >=
    `min_accel_mps2`, as `RlsMassEstimator`); the grade stage on every sample. Signals, force
    model, filters and their start at rest are `RlsMassEstimator`'s (its `net_force_n`,
    `_filter_block`), so the two baselines differ only in the grade.

    `grade_from="accelerometer"` does not estimate the grade but measures it: the window's
    acceleration column must then be the accelerometer (VDC2 / ACCS: a pipeline with
    `accel_source` vdc2 or accs), which senses a + g sin θ, while the wheel speed's derivative
    gives a; their difference, through the same low-pass as the other signals, is g sin θ (plus
    the accelerometer's offset, which this does not remove).

    Defaults, tuned on 511 windows of training-grid manoeuvres on random roads and winds
    (`DatasetSpec(range_t=4, masses=5, manoeuvre_stride=8, conditions="random", seed=3)`), never
    on the test cycle: forgetting 0.95..1 for the grade, grade prior sd 1..5 %, mass prior sd 1
    or 2 t, noise 0.006 or 0.024 m/s2. Forgetting the grade fastest (0.95), the tightest priors
    and the larger noise gave the lowest RMS: 60 % (p95 43 %), against 117 % (p95 180 %) for the
    mass-only `RlsMassEstimator` on the same windows. Within one 10-s window the grade and the
    mass are told apart only by how the force and the acceleration vary together, which most
    manoeuvre windows do too little for: the grade is found (a few tenths of a percent), the mass
    much less well.
    """

    def __init__(
        self,
        params: TruckParams = REFERENCE_TRUCK,
        initial_mass_kg: float | None = None,
        mass_sd_kg: float = 1000.0,
        grade_sd_pct: float = 1.0,
        forgetting_mass: float = 0.995,
        forgetting_grade: float = 0.95,
        grade_from: str = "estimate",
        noise_mps2: float = 0.024,
        **kwargs: object,
    ) -> None:
        if grade_from not in GRADE_FROM:
            raise ValueError(
                f"Expected grade_from one of {', '.join(GRADE_FROM)}, but got {grade_from!r}."
            )
        for name, lam in (("forgetting_mass", forgetting_mass),
                          ("forgetting_grade", forgetting_grade)):  # fmt: skip
            if not 0.5 < lam <= 1.0:
                raise ValueError(f"Expected {name} in (0.5, 1], but got {lam!r}.")
        _check_positive("a mass sd", "kg", mass_sd_kg)
        _check_positive("a grade sd", "%", grade_sd_pct)
        _check_positive("noise_mps2", "m/s2", noise_mps2)
        self.base = RlsMassEstimator(params, initial_mass_kg=initial_mass_kg, **kwargs)  # type: ignore[arg-type]
        m0 = self.base.initial_mass_kg
        self.initial_mass_kg = m0
        self.p0 = ((mass_sd_kg / m0**2) ** 2, (grade_sd_pct / 100.0) ** 2)
        self.forgetting = (float(forgetting_mass), float(forgetting_grade))
        self.grade_from = grade_from
        self.r = noise_mps2**2
        self.window_grades = np.zeros(0)  # sin θ at each window's end, set by estimate_windows

    def estimate_window(self, x: np.ndarray) -> float:
        """The mass (kg) at the end of one window (T, F), from the prior."""
        return float(self.estimate_windows(np.asarray(x, dtype=np.float64)[None])[0])

    def estimate_windows(self, xs: np.ndarray) -> np.ndarray:
        """Final mass estimates (kg) of windows (N, T, F), each from the prior; the grade
        (sin θ) at each window's end goes to `window_grades`. Non-finite values are taken as 0
        (the evaluation's windows hold none)."""
        b = self.base
        arr = np.nan_to_num(np.asarray(xs, dtype=np.float64))
        if arr.ndim != 3 or arr.shape[2] != len(b.features):
            raise ValueError(
                f"Expected windows of shape (N, T, {len(b.features)}), but got shape {arr.shape}."
            )
        speed = arr[:, :, b._i_speed]
        f_net = b.net_force_n(speed, arr[:, :, b._i_rpm], arr[:, :, b._i_torque])
        a_raw = np.diff(speed, axis=1) / b._dt
        w0, w1, w2 = b._wf
        back2 = np.concatenate([f_net[:, :1], f_net[:, :-2]], axis=1)[:, : a_raw.shape[1]]
        f_f = b._filter_block(w0 * f_net[:, 1:] + w1 * f_net[:, :-1] + w2 * back2)
        a_f = b._filter_block(a_raw)
        s_f = b._filter_block(np.ones((1, a_raw.shape[1])))[0]
        model = b.model
        g = model.g
        measured = None
        if self.grade_from == "accelerometer":
            acc = arr[:, :, b._i_accel]
            sensed = 0.5 * (acc[:, 1:] + acc[:, :-1])  # at the speed step's centre
            measured = b._filter_block(sensed - a_raw) / g  # sin θ, through the same filter
        n = arr.shape[0]
        inv_m = np.full(n, 1.0 / self.initial_mass_kg)
        sin_t = np.zeros(n)
        p1, p2 = np.full(n, self.p0[0]), np.full(n, self.p0[1])
        lam1, lam2 = self.forgetting
        r = self.r
        lo, hi = 1.0 / (2.0 * model.m_hi), 1.0 / model.m_lo  # 1/m kept within a truck's masses
        for k in range(a_f.shape[1]):
            a = a_f[:, k]
            m = np.clip(1.0 / inv_m, model.m_lo, model.m_hi)
            y = a + s_f[k] * g * model.mu_ref * (m / model.m_ref) ** model.mu_exp
            phi1 = f_f[:, k] - model.m_rot * a
            phi2 = -g * s_f[k]
            if measured is None:  # stage 2: the grade, on every sample
                p = p2 / lam2
                gain = p * phi2 / (r + phi2 * phi2 * p)
                sin_t = sin_t + gain * (y - phi1 * inv_m - phi2 * sin_t)
                p2 = (1.0 - gain * phi2) * p
            else:
                sin_t = measured[:, k]
            use = np.abs(a) >= b.min_accel_mps2  # stage 1: the mass, on excited samples
            p = np.where(use, p1 / lam1, p1)
            gain = np.where(use, p * phi1 / (r + phi1 * phi1 * p), 0.0)
            inv_m = np.clip(inv_m + gain * (y - phi1 * inv_m - phi2 * sin_t), lo, hi)
            p1 = (1.0 - gain * phi1) * p
        self.window_grades = sin_t
        return np.asarray(1.0 / inv_m)


__all__ = [
    "DrivelineModel",
    "RlsConfig",
    "RlsMassEstimator",
    "RlsMassGradeEstimator",
    "butterworth2",
]
