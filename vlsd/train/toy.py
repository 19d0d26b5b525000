"""SYNTHETIC windows for tests and benchmarks, NOT the product's dataset.

The real training data come from simulated CAN traffic decoded by the daemon's own pipeline. This
module only makes arrays of the same shape with the same physics in them, cheaply, so the network
and the training loop can be tested and timed without that pipeline:

    (m + m_rot) a = eta * i_total * T_engine / r_wheel - 0.5 rho CdA v^2 - c_rr m g

with the reference truck of `vlsd.truck` (VECTO's generic Class 2 rigid truck, 6th gear; VECTO is
the European Commission's Vehicle Energy Consumption calculation TOol, whose generic vehicles are
published with it) simplified to a constant rolling resistance and driveline efficiency, and
manoeuvres like the seed paper's section 5: 10 s, initial speed 60-95 km/h, the pedal ramping from 0
or 100 % to a final 0-100 % over 0.5-10 s. Engine torque is pedal-weighted between the motoring
and full-load curves with a short lag; the sensors add noise.
"""

from __future__ import annotations

import numpy as np

from vlsd.truck import REFERENCE_TRUCK

FEATURES = ["speed_mps", "accel_mps2", "engine_speed_rpm", "engine_torque_nm", "pedal_pct"]
FEATURE_UNITS = ["m/s", "m/s^2", "rpm", "N*m", "%"]

# The reference truck in 6th gear, simplified: one driveline efficiency, a constant rolling
# resistance (VECTO's load-dependent coefficient at about 8.5 t) and air at 1.2 kg/m3 (ISO 2533
# standard atmosphere at sea level: 1.225).
_TRUCK = REFERENCE_TRUCK
GEAR_RATIO = _TRUCK.total_ratio(6)
WHEEL_RADIUS_M = _TRUCK.wheel_radius_m
DRIVELINE_EFFICIENCY = 0.95
CDA_M2 = _TRUCK.cda_m2
AIR_DENSITY_KG_M3 = 1.2
ROLLING_RESISTANCE = 0.0074
G_MPS2 = _TRUCK.gravity_mps2
ENGINE_INERTIA_KG_M2 = _TRUCK.engine_inertia_kgm2
WHEEL_INERTIA_KG_M2 = _TRUCK.wheel_count * _TRUCK.wheel_inertia_kgm2
ROTATING_MASS_KG = (
    ENGINE_INERTIA_KG_M2 * (GEAR_RATIO / WHEEL_RADIUS_M) ** 2
    + WHEEL_INERTIA_KG_M2 / WHEEL_RADIUS_M**2
)
RPM_POINTS = np.array(_TRUCK.engine_rpm)
FULL_LOAD_NM = np.array(_TRUCK.full_load_torque_nm)
MOTORING_NM = np.array(_TRUCK.motoring_torque_nm)
TORQUE_LAG_S = _TRUCK.torque_lag_s


def engine_rpm(speed_mps: np.ndarray) -> np.ndarray:
    result: np.ndarray = speed_mps / WHEEL_RADIUS_M * GEAR_RATIO * 60.0 / (2.0 * np.pi)
    return result


def make_windows(
    n: int,
    window_len: int = 100,
    sample_rate_hz: float = 10.0,
    mass_range_kg: tuple[float, float] = (6800.0, 10800.0),
    seed: int = 0,
    masses_kg: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """SYNTHETIC windows (n, window_len, 5) in FEATURES order and their masses (n,) in kg."""
    rng = np.random.default_rng(seed)
    if masses_kg is None:
        mass = rng.uniform(mass_range_kg[0], mass_range_kg[1], n)
    else:
        mass = np.asarray(masses_kg, dtype=np.float64)
        if mass.shape != (n,):
            raise ValueError(f"Expected masses_kg of shape ({n},), but got {mass.shape}.")
    substeps = 10
    dt_s = 1.0 / (sample_rate_hz * substeps)
    speed = rng.uniform(60.0, 95.0, n) / 3.6
    pedal_start = rng.choice([0.0, 100.0], n)
    pedal_end = rng.integers(0, 11, n) * 10.0
    ramp_s = rng.choice([0.5, 1.0, 2.0, 5.0, 10.0], n)
    rpm = engine_rpm(speed)
    torque = np.interp(rpm, RPM_POINTS, MOTORING_NM) + pedal_start / 100.0 * (
        np.interp(rpm, RPM_POINTS, FULL_LOAD_NM) - np.interp(rpm, RPM_POINTS, MOTORING_NM)
    )
    out = np.empty((n, window_len, 5))
    for step in range(window_len * substeps):
        t_s = step * dt_s
        pedal = pedal_start + (pedal_end - pedal_start) * np.clip(t_s / ramp_s, 0.0, 1.0)
        rpm = engine_rpm(speed)
        drag_nm = np.interp(rpm, RPM_POINTS, MOTORING_NM)
        full_nm = np.interp(rpm, RPM_POINTS, FULL_LOAD_NM)
        demand_nm = drag_nm + pedal / 100.0 * (full_nm - drag_nm)
        torque += (demand_nm - torque) * dt_s / TORQUE_LAG_S
        force_n = (
            DRIVELINE_EFFICIENCY * GEAR_RATIO * torque / WHEEL_RADIUS_M
            - 0.5 * AIR_DENSITY_KG_M3 * CDA_M2 * speed**2
            - ROLLING_RESISTANCE * mass * G_MPS2
        )
        accel = force_n / (mass + ROTATING_MASS_KG)
        if step % substeps == 0:
            out[:, step // substeps] = np.stack([speed, accel, rpm, torque, pedal], axis=1)
        speed = speed + accel * dt_s
    # Sensor noise: wheel speed, accelerometer, engine speed, ECU torque estimate (a few %).
    out[:, :, 0] += rng.normal(0.0, 0.03, (n, window_len))
    out[:, :, 1] += rng.normal(0.0, 0.03, (n, window_len))
    out[:, :, 2] += rng.normal(0.0, 2.0, (n, window_len))
    out[:, :, 3] *= 1.0 + rng.normal(0.0, 0.01, (n, window_len))
    return out, mass


def toy_metadata(window_len: int = 100, sample_rate_hz: float = 10.0) -> dict[str, object]:
    """The caller's part of the model metadata for the SYNTHETIC set."""
    return {
        "features": list(FEATURES),
        "feature_units": list(FEATURE_UNITS),
        "sample_rate_hz": sample_rate_hz,
        "window_len": window_len,
        "gate": {"synthetic": True},
        "mass_range_kg": [6800.0, 10800.0],
        "truck": {"name": "VECTO Class 2 rigid (synthetic toy set)"},
        "dataset_sha256": "synthetic",
        "train_command": "vlsd.train.toy (synthetic)",
    }
