"""The truck's physics against the paper's equations (1)-(5), solved here independently."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlsd.sim.truck import Truck
from vlsd.truck import REFERENCE_TRUCK, TruckParams

P = REFERENCE_TRUCK
G = 9.81
DT = 0.01
WHEELS_J = 6 * 6.5
ENGINE_J = P.engine_inertia_kgm2 + P.gearbox_inertia_kgm2


def mu(mass_kg: float) -> float:
    """VECTO's rolling-resistance formula for the reference tyres (40 % on the front axle)."""
    w = mass_kg * G
    front = 0.4 * 0.0065 * (0.4 * w / (2 * 20850.0)) ** -0.1
    rear = 0.6 * 0.0075 * (0.6 * w / (4 * 20850.0)) ** -0.1
    return front + rear


def resistance(mass_kg: float, v: float) -> float:
    return 0.5 * 1.188 * 4.83 * v * v + mu(mass_kg) * mass_kg * G


def axle_loss(t_in: float) -> float:
    return float(np.interp(abs(t_in), [0.0, 1990.0, 4919.0], [38.0, 75.8, 134.0]))


def drive_force(gear: int, v: float, fuel: float) -> float:
    """Eq (5) with the driveline losses: wheel force with the clutch closed."""
    ratio = P.gear_ratios[gear - 1]
    w = v / 0.421 * ratio * 4.18
    rpm = w * 60.0 / (2.0 * math.pi)
    full = float(np.interp(rpm, P.engine_rpm, P.full_load_torque_nm))
    mot = float(np.interp(rpm, P.engine_rpm, P.motoring_torque_nm))
    t_clutch = mot + fuel * (full - mot) - 3500.0 / w
    eta = P.gear_efficiency[gear - 1]
    t_prop = t_clutch * ratio * (eta if t_clutch > 0 else 1.0 / eta)
    return (t_prop - axle_loss(t_prop)) * 4.18 / 0.421


def m_eff(mass_kg: float, gear: int | None) -> float:
    if gear is None:
        return mass_kg + WHEELS_J / 0.421**2
    total = P.gear_ratios[gear - 1] * 4.18
    return mass_kg + (ENGINE_J * total**2 + WHEELS_J) / 0.421**2


def balance(truck: Truck, e0: float) -> tuple[float, float]:
    """(books - (kinetic + rotational energy change), engine work) since `e0`."""
    s = truck.state
    books = (
        s.engine_work_j
        - s.aux_j
        - s.driveline_loss_j
        - s.clutch_loss_j
        - s.brake_j
        - s.aero_j
        - s.roll_j
        - s.grade_j
    )
    stored = truck.kinetic_energy_j() + truck.rotational_energy_j() - e0
    return books - stored, s.engine_work_j


def test_rolling_resistance_is_vectos_formula_for_the_reference_tyres() -> None:
    assert P.rolling_resistance_coefficient(6800.0) == pytest.approx(0.0076, abs=5e-5)
    assert P.rolling_resistance_coefficient(10800.0) == pytest.approx(0.0072, abs=5e-5)
    assert P.rolling_resistance_coefficient(8000.0) == pytest.approx(mu(8000.0), rel=1e-12)


def test_rotating_mass_in_top_gear_is_about_04_t() -> None:
    assert P.rotating_mass_kg(6) == pytest.approx(m_eff(0.0, 6), rel=1e-12)
    assert 380.0 < P.rotating_mass_kg(6) < 450.0
    assert P.rotating_mass_kg(1) > 10_000.0  # first gear: the engine's inertia dominates


@pytest.mark.parametrize("speed_kmh", [30.0, 60.0, 90.0])
@pytest.mark.parametrize("mass_kg", [6800.0, 10800.0])
def test_coast_down_in_neutral(speed_kmh: float, mass_kg: float) -> None:
    v = speed_kmh / 3.6
    truck = Truck(P, mass_kg, auto_shift=False)
    truck.reset(v, gear=6, neutral=True)
    f_axle = 38.0 * 4.18 / 0.421  # the axle's drag at no load still turns with the wheels
    expected = -(resistance(mass_kg, v) + f_axle) / m_eff(mass_kg, None)
    s = truck.step(DT, 0.0, 0.0)
    assert not s.clutch_engaged
    assert s.accel_mps2 == pytest.approx(expected, rel=1e-9)
    for _ in range(99):
        s = truck.step(DT, 0.0, 0.0)
    # Over 1 s the deceleration changes a little with speed: compare with the mean speed's.
    v_mid = 0.5 * (v + s.speed_mps)
    expected_mid = -(resistance(mass_kg, v_mid) + f_axle) / m_eff(mass_kg, None)
    assert (s.speed_mps - v) / 1.0 == pytest.approx(expected_mid, rel=2e-3)
    assert not s.clutch_engaged and s.engine_speed_rpm == pytest.approx(600.0, abs=5.0)


def terminal_speed(gear: int, mass_kg: float) -> float:
    """Speed where full load in `gear` just balances the resistance (bisection)."""
    lo, hi = 5.0, 2650.0 / 60.0 * 2.0 * math.pi * 0.421 / (P.gear_ratios[gear - 1] * 4.18)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if drive_force(gear, mid, 1.0) > resistance(mass_kg, mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_full_load_terminal_speed_in_fourth_gear() -> None:
    v_term = terminal_speed(4, 6800.0)
    assert 2400.0 < P.engine_rpm_at(v_term, 4) < 2600.0  # on the full-load curve's steep end
    truck = Truck(P, 6800.0, auto_shift=False)
    truck.reset(v_term - 2.0, gear=4, pedal=1.0)
    for _ in range(6000):
        s = truck.step(DT, 1.0, 0.0)
    assert s.gear == 4 and s.clutch_engaged
    assert s.speed_mps == pytest.approx(v_term, abs=0.01)
    assert abs(s.accel_mps2) < 1e-4


def test_speed_limiter_binds_in_top_gear() -> None:
    assert terminal_speed(6, 10800.0) * 3.6 > 100.0  # the engine could go faster
    for mass_kg in (6800.0, 10800.0):
        truck = Truck(P, mass_kg, auto_shift=False)
        truck.reset(85.0 / 3.6, gear=6, pedal=1.0)
        for _ in range(6000):
            s = truck.step(DT, 1.0, 0.0)
        assert 89.0 < s.speed_mps * 3.6 <= 90.0
        assert abs(s.accel_mps2) < 1e-3


def test_heavier_truck_accelerates_less_by_the_predicted_ratio() -> None:
    v, fuel = 70.0 / 3.6, 0.8
    accel = {}
    for mass_kg in (6800.0, 10800.0):
        truck = Truck(P, mass_kg, auto_shift=False)
        accel[mass_kg] = truck.reset(v, gear=6, pedal=fuel).accel_mps2
        f = drive_force(6, v, fuel)
        assert accel[mass_kg] == pytest.approx(
            (f - resistance(mass_kg, v)) / m_eff(mass_kg, 6), rel=1e-9
        )
    f = drive_force(6, v, fuel)
    predicted = ((f - resistance(10800.0, v)) / (f - resistance(6800.0, v))) * (
        m_eff(6800.0, 6) / m_eff(10800.0, 6)
    )
    assert accel[10800.0] / accel[6800.0] == pytest.approx(predicted, rel=1e-9)
    # Without the rotating-mass equivalent the ratio would be measurably different.
    naive = ((f - resistance(10800.0, v)) / (f - resistance(6800.0, v))) * (6800.0 / 10800.0)
    assert abs(naive / predicted - 1.0) > 0.01


def test_torque_semantics_follow_j1939() -> None:
    truck = Truck(P, 8000.0, auto_shift=False)
    s = truck.reset(70.0 / 3.6, gear=6, pedal=0.0)
    mot = float(np.interp(s.engine_speed_rpm, P.engine_rpm, P.motoring_torque_nm))
    assert s.indicated_torque_nm == 0.0  # fuel cut
    assert s.friction_torque_nm == pytest.approx(-mot) and s.friction_torque_nm > 0.0
    assert s.net_torque_nm == pytest.approx(mot)
    # Pedal 0 -> 1: the fuelled torque follows with a first-order lag of 0.15 s.
    nets = []
    for _ in range(100):
        s = truck.step(DT, 1.0, 0.0)
        nets.append(s)
        assert s.net_torque_nm == pytest.approx(s.indicated_torque_nm - s.friction_torque_nm)
    at_lag = nets[14]  # after 0.15 s
    full = float(np.interp(at_lag.engine_speed_rpm, P.engine_rpm, P.full_load_torque_nm))
    share = at_lag.indicated_torque_nm / (full + at_lag.friction_torque_nm)
    assert 1.0 - math.exp(-1.0) - 0.05 < share < 1.0 - math.exp(-1.0) + 0.05
    assert nets[-1].net_torque_nm == pytest.approx(
        float(np.interp(nets[-1].engine_speed_rpm, P.engine_rpm, P.full_load_torque_nm)),
        rel=1e-2,
    )


def test_engine_brake_decelerates_in_gear() -> None:
    truck = Truck(P, 6800.0, auto_shift=False)
    v = 80.0 / 3.6
    s = truck.reset(v, gear=6, pedal=0.0)
    assert s.accel_mps2 == pytest.approx(
        (drive_force(6, v, 0.0) - resistance(6800.0, v)) / m_eff(6800.0, 6), rel=1e-9
    )
    coast = Truck(P, 6800.0, auto_shift=False)
    assert s.accel_mps2 < coast.reset(v, gear=6, neutral=True).accel_mps2 < 0.0


def run_mixed(truck: Truck) -> None:
    """Move off, accelerate through the gears, cruise, brake to a stop, stand."""
    for k in range(9000):
        t = k * DT
        if t < 50.0:
            pedal, brake = 1.0 if t < 35.0 else 0.4, 0.0
        elif t < 60.0:
            pedal, brake = 0.0, 0.0
        else:
            pedal, brake = 0.0, 0.5
        truck.step(DT, pedal, brake)


def test_energy_books_balance_over_a_run() -> None:
    truck = Truck(P, 9000.0)
    truck.reset(0.0)
    e0 = truck.kinetic_energy_j() + truck.rotational_energy_j()
    run_mixed(truck)
    s = truck.state
    assert s.speed_mps == 0.0 and s.distance_m > 500.0
    assert s.gear == 1 and s.brake_j > 0 and s.clutch_loss_j > 0 and s.driveline_loss_j > 0
    residual, work = balance(truck, e0)
    assert abs(residual) < 1e-6 * work


def test_the_felt_acceleration_integrates_to_the_speed() -> None:
    """The clutch closes in one step and the speed steps with it; what the accelerometer feels
    (felt_accel_mps2) carries each step over CLUTCH_FELT_S, so over a run from a standstill to
    a standstill it integrates to no change of speed, and weighted by the speed to no change
    of kinetic energy (vlsd.pipeline.grade weighs it so). The step's own acceleration does not."""
    truck = Truck(P, 9000.0)
    truck.reset(0.0)
    felt, own, felt_v, own_v = [], [], [], []
    for k in range(9000):
        s = truck.step(DT, 1.0 if k * DT < 35.0 else 0.0, 0.0 if k * DT < 60.0 else 0.5)
        # while a step is felt the clutch is still settling (its controllers report it open)
        assert s.clutch_settling == (s.felt_accel_mps2 != s.accel_mps2)
        felt.append(s.felt_accel_mps2 * DT)
        own.append(s.accel_mps2 * DT)
        felt_v.append(s.felt_accel_mps2 * s.speed_mps * DT)
        own_v.append(s.accel_mps2 * s.speed_mps * DT)
    assert truck.state.speed_mps == 0.0
    steps = sum(felt) - sum(own)  # the clutch's speed steps: the moving off and every upshift
    assert steps > 0.5
    assert abs(sum(felt)) < 1e-9
    assert abs(sum(felt_v)) < 0.15 * abs(sum(own_v))  # (m/s)^2: about 1 against 10


def test_energy_books_balance_with_grade_and_wind() -> None:
    truck = Truck(P, 11000.0, grade=lambda x: 0.02 * math.sin(x / 300.0), wind_mps=4.0)
    truck.reset(50.0 / 3.6)
    e0 = truck.kinetic_energy_j() + truck.rotational_energy_j()
    run_mixed(truck)
    residual, work = balance(truck, e0)
    assert truck.state.grade_j != 0.0
    assert abs(residual) < 1e-6 * work


def test_gears_shift_up_with_the_clutch_open_and_no_traction() -> None:
    truck = Truck(P, 8000.0)
    s = truck.reset(0.0)
    gears, shifting_accels = set(), []
    for _ in range(6000):
        s = truck.step(DT, 1.0, 0.0)
        gears.add(s.gear)
        if s.shifting:
            assert not s.clutch_engaged
            shifting_accels.append(s.accel_mps2)
    assert gears == {1, 2, 3, 4, 5, 6}
    assert shifting_accels and max(shifting_accels) < 0.0  # coasting while the clutch is open
    assert s.gear == 6 and 89.0 < s.speed_mps * 3.6 <= 90.0


def test_held_gear_stays_in_top_gear() -> None:
    truck = Truck(P, 10800.0, auto_shift=False)
    truck.reset(60.0 / 3.6, gear=6, pedal=0.0)
    for _ in range(1000):
        s = truck.step(DT, 0.0, 0.0)
        assert s.gear == 6 and s.clutch_engaged and not s.shifting


def test_truck_stops_and_stays_stopped() -> None:
    truck = Truck(P, 7000.0)
    truck.reset(20.0 / 3.6)
    speeds = [truck.step(DT, 0.0, 1.0).speed_mps for _ in range(1500)]
    assert min(speeds) == 0.0 and speeds[-1] == 0.0
    stop = speeds.index(0.0)
    assert all(v == 0.0 for v in speeds[stop:])


def test_full_service_brake_is_06_g() -> None:
    v = 50.0 / 3.6
    truck = Truck(P, 7000.0, auto_shift=False)
    s = truck.reset(v, gear=6, neutral=True)
    s = truck.step(DT, 0.0, 1.0)
    f_axle = 38.0 * 4.18 / 0.421
    brake = 0.6 * 9.81 * 7000.0
    assert s.accel_mps2 == pytest.approx(
        -(brake + resistance(7000.0, v) + f_axle) / m_eff(7000.0, None), rel=1e-9
    )


def test_grade_slows_the_truck_by_its_weight_component() -> None:
    theta = 0.03
    flat = Truck(P, 9000.0, auto_shift=False).reset(70 / 3.6, gear=6, pedal=0.5)
    hill = Truck(P, 9000.0, grade=lambda x: theta, auto_shift=False)
    s = hill.reset(70 / 3.6, gear=6, pedal=0.5)
    roll = mu(9000.0) * 9000.0 * G
    expected = (9000.0 * G * math.sin(theta) + roll * (math.cos(theta) - 1.0)) / m_eff(9000.0, 6)
    assert flat.accel_mps2 - s.accel_mps2 == pytest.approx(expected, rel=1e-9)
    assert s.grade_rad == theta


def test_headwind_adds_drag() -> None:
    v = 70 / 3.6
    calm = Truck(P, 9000.0, auto_shift=False).reset(v, gear=6, pedal=0.5)
    windy = Truck(P, 9000.0, wind_mps=5.0, auto_shift=False).reset(v, gear=6, pedal=0.5)
    extra = 0.5 * 1.188 * 4.83 * ((v + 5.0) ** 2 - v**2)
    assert calm.accel_mps2 - windy.accel_mps2 == pytest.approx(extra / m_eff(9000.0, 6))


@pytest.mark.parametrize("mass_kg", [0.0, 6000.0, 40001.0, float("nan")])
def test_implausible_mass_is_refused(mass_kg: float) -> None:
    with pytest.raises(ValueError, match="Expected a mass between 6800 and 40000 kg, but got"):
        Truck(P, mass_kg)


def test_bad_inputs_are_refused() -> None:
    truck = Truck(P, 8000.0)
    with pytest.raises(ValueError, match="Expected a pedal"):
        truck.step(DT, 1.2, 0.0)
    with pytest.raises(ValueError, match="Expected a brake"):
        truck.step(DT, 0.0, -0.1)
    with pytest.raises(ValueError, match="Expected a time step"):
        truck.step(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="Expected a gear"):
        truck.reset(10.0, gear=7)
    with pytest.raises(ValueError, match="Expected full-load and motoring curves"):
        TruckParams(full_load_torque_nm=(1.0, 2.0))
