"""The RLS mass baseline: its model, exactness on its own model's data, simulated runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlsd.dataset import windows_of
from vlsd.pipeline import FEATURES, PipelineConfig
from vlsd.rls import SCALAR_BELOW, RlsMassEstimator, butterworth2
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import ManoeuvreRun, RunSpec
from vlsd.truck import REFERENCE_TRUCK

P = REFERENCE_TRUCK
DT = 0.1
T_S = np.arange(100) * DT  # one 10-s window at 10 Hz


def _torque_for(est: RlsMassEstimator, speed: np.ndarray, rpm: np.ndarray, force: np.ndarray):  # noqa: ANN202
    """Indicated torque giving `force` (N, F_traction - F_aero) in the estimator's model
    (monotonic in torque: bisection)."""
    lo = np.full(force.shape, -2000.0)
    hi = np.full(force.shape, 4000.0)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        low = est.net_force_n(speed, rpm, mid) < force
        lo = np.where(low, mid, lo)
        hi = np.where(low, hi, mid)
    return 0.5 * (lo + hi)


def synthetic_window(est: RlsMassEstimator, mass_kg: float, speed: np.ndarray) -> np.ndarray:
    """Rows that satisfy the estimator's own regression exactly for `mass_kg` (default lag:
    the speed step k-1 -> k pairs with the force of row k-1)."""
    assert est.speed_lag_s == pytest.approx(0.05) and est.accel_from == "speed"
    m_rot = P.rotating_mass_kg(P.top_gear)
    mu = float(est.rolling_coefficient(mass_kg))
    a = np.diff(speed) / DT
    force = np.empty_like(speed)
    force[:-1] = (mass_kg + m_rot) * a + mass_kg * P.gravity_mps2 * mu
    force[-1] = force[-2]
    rpm = np.array([P.engine_rpm_at(v, P.top_gear) for v in speed])
    torque = _torque_for(est, speed, rpm, force)
    accel = np.append(a, a[-1])
    return np.column_stack([speed, accel, rpm, torque, np.full_like(speed, 60.0)])


def synthetic_signal_window(est: RlsMassEstimator, mass_kg: float, accel: np.ndarray):  # noqa: ANN201
    """Rows exact for `accel_from="signal"`: the force of row k matches the accelerometer's."""
    m_rot = P.rotating_mass_kg(P.top_gear)
    mu = float(est.rolling_coefficient(mass_kg))
    speed = 20.0 + np.cumsum(accel) * DT
    force = (mass_kg + m_rot) * accel + mass_kg * P.gravity_mps2 * mu
    rpm = np.array([P.engine_rpm_at(v, P.top_gear) for v in speed])
    torque = _torque_for(est, speed, rpm, force)
    return np.column_stack([speed, accel, rpm, torque, np.full_like(speed, 60.0)])


def pulling_speed(t_s: np.ndarray, v0: float = 20.0) -> np.ndarray:
    """Accelerations between -0.3 and +0.6 m/s2: traction and engine braking."""
    return v0 + 0.15 * t_s + 0.5 * np.sin(0.9 * t_s)


# -- the model is the simulator's (same TruckParams)
@pytest.mark.parametrize("speed_kmh", [62.0, 75.0, 93.0])
@pytest.mark.parametrize("fuel", [0.0, 0.05, 0.4, 1.0])
def test_model_force_is_the_trucks(speed_kmh: float, fuel: float) -> None:
    est = RlsMassEstimator()
    v = speed_kmh / 3.6
    rpm = P.engine_rpm_at(v, P.top_gear)
    t_mot = P.motoring_torque(rpm)
    indicated = fuel * (P.full_load_torque(rpm) - t_mot)  # J1939 SPN 513: friction included
    aero = 0.5 * P.air_density_kgpm3 * P.cda_m2 * v * v
    expected = P.drive_force_n(P.top_gear, v, fuel) - aero
    got = float(est.net_force_n(np.array(v), np.array(rpm), np.array(indicated)))
    assert got == pytest.approx(expected, abs=1e-6)
    assert est._net_force_scalar(v, rpm, indicated) == pytest.approx(got, abs=1e-9)


def test_butterworth_gain() -> None:
    b, a = butterworth2(0.3, 10.0)
    assert b.sum() / a.sum() == pytest.approx(1.0)
    z = np.exp(1j * 2.0 * math.pi * 0.3 / 10.0)
    h = np.polyval(b[::-1], 1 / z) / np.polyval(a[::-1], 1 / z)
    assert abs(h) == pytest.approx(1.0 / math.sqrt(2.0), rel=1e-9)
    with pytest.raises(ValueError, match="below Nyquist"):
        butterworth2(5.0, 10.0)


# -- exact on its own model's data
@pytest.mark.parametrize("mass_kg", [6800.0, 9000.0, 10800.0])
def test_recovers_mass_from_exact_model_data(mass_kg: float) -> None:
    est = RlsMassEstimator()
    x = synthetic_window(est, mass_kg, pulling_speed(T_S))
    got = est.estimate_window(x)
    assert abs(got - mass_kg) / mass_kg < 0.005
    assert est.updates > 50
    assert est.variance < 0.01 * est.initial_variance


def test_recovers_mass_from_exact_accelerometer_data() -> None:
    est = RlsMassEstimator(accel_from="signal")
    accel = 0.15 + 0.45 * np.cos(0.9 * T_S)
    got = est.estimate_window(synthetic_signal_window(est, 8300.0, accel))
    assert abs(got - 8300.0) / 8300.0 < 0.005


def test_batch_equals_streaming() -> None:
    est = RlsMassEstimator()
    masses = np.linspace(6800.0, 10800.0, SCALAR_BELOW + 2)  # enough for the vectorised path
    xs = np.stack(
        [synthetic_window(est, m, pulling_speed(T_S, 18.0 + k)) for k, m in enumerate(masses)]
    )
    xs[:, :, 3] += np.random.default_rng(1).normal(0.0, 10.0, xs.shape[:2])  # torque noise
    batch = est.estimate_windows(xs)
    variances = est.window_variances.copy()
    for k, x in enumerate(xs):
        est.reset()
        streamed = [est.update(list(row)) for row in x][-1]
        assert est.estimate_window(x) == pytest.approx(streamed, abs=1e-9)
        assert batch[k] == pytest.approx(streamed, abs=1e-6)
        assert variances[k] == pytest.approx(est.variance, rel=1e-9)
    assert np.all(np.abs(batch - masses) / masses < 0.02)


def test_forgetting_follows_a_load_change() -> None:
    """Streaming: 15 s at 7 t, then 15 s at 10 t. Forgetting follows; without it, it lags."""
    t = np.arange(300) * DT
    speed = 20.0 + 0.5 * np.sin(0.9 * t) + 0.2 * np.sin(0.31 * t)
    probe = RlsMassEstimator()
    first = synthetic_window(probe, 7000.0, speed[:151])[:150]
    second = synthetic_window(probe, 10000.0, speed[149:])[1:]
    rows = np.vstack([first, second])
    results = {}
    for lam in (0.95, 0.995, 1.0):
        est = RlsMassEstimator(forgetting=lam)
        results[lam] = [est.update(list(r)) for r in rows][-1]
    assert abs(results[0.95] - 10000.0) < 50.0
    assert results[1.0] < results[0.995] < results[0.95]
    assert results[1.0] < 9000.0


# -- simulated runs through the pipeline
def _run_windows(mass_kg: float, manoeuvre: Manoeuvre, seed: int) -> np.ndarray:
    run = ManoeuvreRun(RunSpec(mass_kg=mass_kg, seed=seed), manoeuvre)
    windows, _ = windows_of(run.frames(), PipelineConfig())
    assert windows, "the gate accepted no window"
    return np.stack([w.x for w in windows])


def test_converges_on_simulated_runs() -> None:
    """Full-pedal pulls from 70 km/h. Over 72 such runs (65/70/80 km/h, ramps 1/2/5 s, 4 seeds,
    7.8 and 10.8 t) the worst window was 1.13 % off; the bound is twice that."""
    est = RlsMassEstimator()
    pull = Manoeuvre(70.0, 0.0, 1.0, 2.0, duration_s=11.0)
    light = est.estimate_windows(_run_windows(7800.0, pull, seed=3))
    heavy = est.estimate_windows(_run_windows(10800.0, pull, seed=4))
    assert np.all(np.abs(light - 7800.0) / 7800.0 < 0.025)
    assert np.all(np.abs(heavy - 10800.0) / 10800.0 < 0.025)
    assert heavy.min() > light.max() + 2000.0
    assert np.all(est.window_updates > 50)


# -- no excitation, bad values
def test_constant_speed_keeps_the_prior() -> None:
    est = RlsMassEstimator()
    rng = np.random.default_rng(7)
    speed = 22.0 + rng.normal(0.0, 0.05 / 3.6, T_S.shape)  # CCVS1-like noise, a = 0
    x = synthetic_window(est, 8000.0, np.full(T_S.shape, 22.0))
    x[:, 0] = speed
    x[:, 3] += rng.normal(0.0, 4.0, T_S.shape)
    got = est.estimate_window(x)
    assert got == est.initial_mass_kg
    assert est.updates == 0
    assert est.variance == est.initial_variance
    excited = RlsMassEstimator(min_accel_mps2=0.0).estimate_window(x)
    assert excited != est.initial_mass_kg  # without the threshold these rows do move it


def test_cruising_on_the_limiter_keeps_the_prior() -> None:
    est = RlsMassEstimator()
    xs = _run_windows(9800.0, Manoeuvre(90.0, 1.0, 1.0, 1.0, duration_s=11.0), seed=0)
    got = est.estimate_windows(xs)
    assert np.all(got == est.initial_mass_kg)
    assert np.all(est.window_updates == 0)


def test_non_finite_rows_never_give_nan() -> None:
    est = RlsMassEstimator()
    x = synthetic_window(est, 9000.0, pulling_speed(T_S))
    clean = est.estimate_window(x)
    x[40, 3] = np.nan
    x[41, 0] = np.inf
    broken = est.estimate_window(x)
    assert math.isfinite(broken) and math.isfinite(est.variance)
    assert abs(broken - 9000.0) / 9000.0 < 0.01
    assert broken != clean  # the filters restarted after the bad rows
    many = np.stack([x] * SCALAR_BELOW)
    assert np.all(est.estimate_windows(many) == broken)
    est.reset()
    assert math.isfinite(est.update([math.nan] * len(FEATURES)))


def test_bad_input() -> None:
    est = RlsMassEstimator()
    with pytest.raises(ValueError, match="shape"):
        est.estimate_window(np.zeros((10, 4)))
    with pytest.raises(ValueError, match="shape"):
        est.estimate_windows(np.zeros((10, 5)))
    with pytest.raises(ValueError, match="row of 5"):
        est.update([1.0, 2.0])
    with pytest.raises(ValueError, match="forgetting"):
        RlsMassEstimator(forgetting=1.2)
    with pytest.raises(ValueError, match="missing engine_torque_nm"):
        RlsMassEstimator(features=("speed_mps", "accel_mps2", "engine_speed_rpm"))
    with pytest.raises(ValueError, match="gear"):
        RlsMassEstimator(gear=7)
    with pytest.raises(ValueError, match="accel_from"):
        RlsMassEstimator(accel_from="gps")


def _grade_windows(grade_pct: float, accel_source: str = "wheel") -> tuple[np.ndarray, np.ndarray]:
    """Windows of three of the paper's pulls at two masses on a constant grade, through the
    pipeline (the accelerometer's offset set to 0: the grade alone is measured)."""
    from vlsd.dataset import road_and_wind_spec
    from vlsd.sim.ecu import SensorConfig

    xs, ms = [], []
    exact = SensorConfig(accel_bias_sigma_mps2=0.0)
    pulls = (Manoeuvre(65.0, 0.0, 1.0, 1.0), Manoeuvre(70.0, 0.0, 0.8, 2.0),
             Manoeuvre(62.0, 1.0, 0.5, 1.0))  # fmt: skip
    for mass in (7500.0, 10000.0):
        for pull in pulls:
            spec = road_and_wind_spec(mass, 5, f"grade:{grade_pct}", "calm", sensors=exact)
            run = ManoeuvreRun(spec, pull)
            windows, _ = windows_of(run.frames(), PipelineConfig(accel_source=accel_source))
            xs += [w.x for w in windows]
            ms += [mass] * len(windows)
    return np.stack(xs), np.array(ms)


@pytest.mark.parametrize("grade_pct", [2.0, -2.0])
def test_mass_and_grade_rls_finds_a_known_grade(grade_pct: float) -> None:
    """On a constant grade the mass-only RLS takes the grade's force for mass (tens of %); the
    two-stage RLS finds the grade within 0.5 %-points in every window, and the accelerometer's
    grade (VDC2 minus the wheel speed's derivative) within 0.25."""
    from vlsd.rls import RlsMassGradeEstimator

    xs, masses = _grade_windows(grade_pct)
    mass_only = RlsMassEstimator().estimate_windows(xs)
    assert np.median(np.abs(mass_only - masses) / masses) > 0.15
    both = RlsMassGradeEstimator()
    both.estimate_windows(xs)
    assert np.abs(100 * both.window_grades - grade_pct).max() < 0.5
    xs_vdc2, masses_vdc2 = _grade_windows(grade_pct, "vdc2")
    measured = RlsMassGradeEstimator(grade_from="accelerometer")
    est = measured.estimate_windows(xs_vdc2)
    assert np.abs(100 * measured.window_grades - grade_pct).max() < 0.25
    assert np.median(np.abs(est - masses_vdc2) / masses_vdc2) < 0.05
