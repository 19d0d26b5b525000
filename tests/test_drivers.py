"""The paper's manoeuvre grid and the speed-trace follower on the tailored WLTC."""

from __future__ import annotations

import numpy as np
import pytest

from vlsd.sim.cycle import TEST_SEGMENT_S, TEST_WINDOWS, tailored_wltc
from vlsd.sim.drivers import Manoeuvre, SpeedTraceFollower, training_grid
from vlsd.sim.truck import Truck
from vlsd.truck import REFERENCE_TRUCK

DT = 0.01


def test_training_grid_is_the_papers_440_manoeuvres() -> None:
    grid = training_grid()
    assert len(grid) == 440
    keys = {(m.initial_speed_kmh, m.initial_pedal, m.final_pedal, m.ramp_s) for m in grid}
    assert len(keys) == 440
    assert {m.initial_speed_kmh for m in grid} == {60.0, 70.0, 80.0, 90.0}
    assert {m.initial_pedal for m in grid} == {0.0, 1.0}
    assert sorted({m.final_pedal for m in grid}) == [k / 10 for k in range(11)]
    assert {m.ramp_s for m in grid} == {0.5, 1.0, 2.0, 5.0, 10.0}
    assert all(m.duration_s == 10.0 for m in grid)
    assert len({m.name for m in grid}) == 440
    # The documented order: speed, initial pedal, final pedal, ramp.
    assert grid[0] == Manoeuvre(60.0, 0.0, 0.0, 0.5)
    assert grid[1] == Manoeuvre(60.0, 0.0, 0.0, 1.0)
    assert grid[5] == Manoeuvre(60.0, 0.0, 0.1, 0.5)
    assert grid[55] == Manoeuvre(60.0, 1.0, 0.0, 0.5)
    assert grid[-1] == Manoeuvre(90.0, 1.0, 1.0, 10.0)


def test_manoeuvre_pedal_ramps_then_holds() -> None:
    m = Manoeuvre(60.0, 0.0, 1.0, 0.5)
    assert m.pedal(0.0) == 0.0
    assert m.pedal(0.25) == pytest.approx(0.5)
    assert m.pedal(0.5) == 1.0 and m.pedal(9.9) == 1.0
    down = Manoeuvre(80.0, 1.0, 0.3, 10.0)
    assert down.pedal(5.0) == pytest.approx(0.65)
    assert down.pedal(-1.0) == 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"initial_pedal": 1.5},
        {"final_pedal": -0.1},
        {"ramp_s": 0.0},
        {"duration_s": -1.0},
        {"initial_speed_kmh": -5.0},
    ],
)
def test_manoeuvre_refuses_bad_values(kwargs: dict[str, float]) -> None:
    values = {"initial_speed_kmh": 60.0, "initial_pedal": 0.0, "final_pedal": 1.0, "ramp_s": 1.0}
    values.update(kwargs)
    with pytest.raises(ValueError, match="Expected"):
        Manoeuvre(**values)


def test_manoeuvre_in_top_gear_runs_in_the_papers_speed_range() -> None:
    # The hardest case for the speed range: 60 km/h, pedal released for 10 s, heaviest truck.
    truck = Truck(REFERENCE_TRUCK, 10800.0, auto_shift=False)
    m = Manoeuvre(60.0, 1.0, 0.0, 0.5)
    truck.reset(m.initial_speed_kmh / 3.6, gear=6, pedal=m.initial_pedal)
    for k in range(1, 1001):
        s = truck.step(DT, m.pedal(k * DT), 0.0)
        assert s.gear == 6 and s.clutch_engaged
    assert 50.0 < s.speed_mps * 3.6 < 60.0


def follow(mass_kg: float) -> dict[str, np.ndarray]:
    trace = tailored_wltc()
    truck = Truck(REFERENCE_TRUCK, mass_kg)
    driver = SpeedTraceFollower(trace.t_s, trace.speed_mps, REFERENCE_TRUCK)
    s = truck.reset(float(trace.speed_mps[0]))
    steps = round(float(trace.t_s[-1]) / DT)
    rows = []
    for k in range(1, steps + 1):
        pedal, brake = driver((k - 1) * DT, s)
        s = truck.step(DT, pedal, brake)
        rows.append((s.t_s, s.speed_mps, driver.speed_at(s.t_s), s.gear, s.clutch_engaged, brake))
    a = np.array(rows, dtype=float)
    names = ("t_s", "speed_mps", "ref_mps", "gear", "locked", "brake")
    return {n: a[:, i] for i, n in enumerate(names)}


@pytest.fixture(scope="module")
def light_run() -> dict[str, np.ndarray]:
    return follow(6800.0)


def test_follower_tracks_the_tailored_cycle(light_run: dict[str, np.ndarray]) -> None:
    err_kmh = np.abs(light_run["speed_mps"] - light_run["ref_mps"]) * 3.6
    assert np.sqrt(np.mean(err_kmh**2)) < 1.2
    assert np.percentile(err_kmh, 95) < 2.5  # the rest: 2-s shifts without traction
    assert light_run["speed_mps"][-1] == 0.0


def test_follower_is_in_top_gear_without_brakes_for_t1_to_t5(
    light_run: dict[str, np.ndarray],
) -> None:
    t = light_run["t_s"]
    segment = (t >= TEST_SEGMENT_S[0]) & (t < TEST_SEGMENT_S[1])
    assert np.all(light_run["gear"][segment] == 6) and np.all(light_run["locked"][segment] == 1)
    err_kmh = np.abs(light_run["speed_mps"] - light_run["ref_mps"]) * 3.6
    assert err_kmh[segment].max() < 1.0
    for w in TEST_WINDOWS:
        inside = (t >= w.start_s) & (t < w.end_s)
        braked = bool((light_run["brake"][inside] > 0.0).any())
        # The engine brake suffices until T6's firm deceleration.
        assert braked == (w.name == "T6"), w.name


def test_follower_holds_the_brake_while_the_trace_stands() -> None:
    t = np.array([0.0, 10.0, 20.0, 30.0])
    v = np.array([0.0, 0.0, 5.0, 5.0]) / 3.6
    driver = SpeedTraceFollower(t, v, REFERENCE_TRUCK)
    truck = Truck(REFERENCE_TRUCK, 8000.0)
    s = truck.reset(0.0)
    for k in range(0, 3000):
        pedal, brake = driver(k * DT, s)
        if k * DT < 8.5:  # standing, with a second of preview before the trace moves off
            assert pedal == 0.0 and brake > 0.0
        s = truck.step(DT, pedal, brake)
        if k * DT < 9.0:
            assert s.speed_mps == 0.0
    assert s.speed_mps * 3.6 == pytest.approx(5.0, abs=0.5)


def test_follower_refuses_mismatched_arrays() -> None:
    with pytest.raises(ValueError, match="Expected t_s and speed_mps"):
        SpeedTraceFollower(np.arange(3.0), np.zeros(4), REFERENCE_TRUCK)
    with pytest.raises(ValueError, match="strictly increasing"):
        SpeedTraceFollower(np.array([0.0, 0.0]), np.zeros(2), REFERENCE_TRUCK)
