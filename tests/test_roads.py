"""Roads and wind in the simulator: profiles, gusts, the physics, the sensors and the CLI."""

from __future__ import annotations

import csv
import math
import random
import statistics
from pathlib import Path

import pytest

from vlsd.cli import main
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.ecu import Ecus, SensorConfig
from vlsd.sim.road import (
    MAX_GRADE_PCT,
    PASS_LEAD_M,
    PASS_RAMP_M,
    ConstantGrade,
    MountainPass,
    parse_road,
    read_profile,
)
from vlsd.sim.scenario import TRUTH_COLUMNS, ManoeuvreRun, RunSpec
from vlsd.sim.truck import CLUTCH_FELT_S, Truck
from vlsd.sim.wind import GustyWind, parse_wind
from vlsd.truck import REFERENCE_TRUCK

P = REFERENCE_TRUCK
G = P.gravity_mps2
DT = 0.01


# -- physics on a road


def coast_decel(mass_kg: float, v: float, theta: float, head_wind: float) -> float:
    """Deceleration rolling in neutral: aero, rolling (cos), grade (sin) and the axle's drag."""
    aero = 0.5 * P.air_density_kgpm3 * P.cda_m2 * (v + head_wind) * abs(v + head_wind)
    roll = P.rolling_resistance_coefficient(mass_kg) * mass_kg * G * math.cos(theta)
    grade = mass_kg * G * math.sin(theta)
    axle = P.axle_loss(0.0) * P.final_drive / P.wheel_radius_m
    return (aero + roll + grade + axle) / (mass_kg + P.rotating_mass_kg(None))


@pytest.mark.parametrize("grade_pct", [-4.0, 2.0, 5.0])
def test_force_balance_on_a_constant_grade(grade_pct: float) -> None:
    v = 60.0 / 3.6
    road = parse_road(f"grade:{grade_pct}")
    truck = Truck(P, 9500.0, grade=road, auto_shift=False)
    s = truck.reset(v, gear=6, neutral=True)
    s = truck.step(DT, 0.0, 0.0)
    theta = math.atan(grade_pct / 100.0)
    assert s.grade_rad == theta
    assert s.accel_mps2 == pytest.approx(-coast_decel(9500.0, v, theta, 0.0), rel=1e-9)


def test_energy_on_a_constant_grade_is_weight_times_height() -> None:
    theta = math.atan(0.03)
    truck = Truck(P, 10000.0, grade=ConstantGrade(3.0), auto_shift=False)
    flat = Truck(P, 10000.0, auto_shift=False)
    truck.reset(70.0 / 3.6, gear=6, pedal=1.0)
    flat.reset(70.0 / 3.6, gear=6, pedal=1.0)
    for _ in range(3000):
        s = truck.step(DT, 1.0, 0.0)
        on_flat = flat.step(DT, 1.0, 0.0)
    height_m = s.distance_m * math.sin(theta)
    assert s.grade_j == pytest.approx(10000.0 * G * height_m, rel=1e-9)
    assert on_flat.grade_j == 0.0
    # The climb's work is missing from the kinetic energy (and a little from the other losses).
    gap = 0.5 * 10000.0 * (on_flat.speed_mps**2 - s.speed_mps**2)
    assert 0.2 * s.grade_j < gap < s.grade_j


def test_gusts_drive_the_aerodynamic_force() -> None:
    wind = GustyWind(4.0, 2.0, seed=3)
    v = 70.0 / 3.6
    truck = Truck(P, 8000.0, wind=wind, auto_shift=False)
    s = truck.reset(v, gear=6, neutral=True)
    for _ in range(500):
        before = truck.state.speed_mps
        t = truck.state.t_s
        s = truck.step(DT, 0.0, 0.0)
        assert s.wind_mps == wind(t)
        assert s.accel_mps2 == pytest.approx(-coast_decel(8000.0, before, 0.0, wind(t)), rel=1e-9)
    assert len({round(truck.state.wind_mps, 6), round(wind(0.0), 6)}) == 2  # it did vary


# -- generated roads and gusts: shapes and seeds


def test_hills_follow_their_amplitude_and_wavelength_and_the_seed_places_them() -> None:
    a, b, c = (parse_road("hills:1.5:800", seed) for seed in (1, 1, 2))
    xs = [10.0 * k for k in range(400)]
    grades = [100.0 * math.tan(a(x)) for x in xs]
    assert grades == [100.0 * math.tan(b(x)) for x in xs]
    assert grades != [100.0 * math.tan(c(x)) for x in xs]
    assert max(grades) == pytest.approx(1.5, abs=1e-3)
    assert min(grades) == pytest.approx(-1.5, abs=1e-3)
    assert [a(x) for x in xs[:50]] == pytest.approx([a(x + 800.0) for x in xs[:50]], abs=1e-12)


def test_a_pass_climbs_then_descends_smoothly() -> None:
    road = MountainPass(5.0, 3000.0)
    pct = [road.grade_pct_at(float(x)) for x in range(0, 8000, 5)]
    assert road.grade_pct_at(PASS_LEAD_M) == 0.0 and road.grade_pct_at(7000.0) == 0.0
    assert max(pct) == pytest.approx(5.0) and min(pct) == pytest.approx(-5.0)
    steepest = 5.0 * math.pi / (2.0 * PASS_RAMP_M)  # %/m, the cosine ramp's middle
    assert max(abs(b - a) for a, b in zip(pct, pct[1:], strict=False)) <= 5.0 * steepest
    climb = [g for x, g in zip(range(0, 8000, 5), pct, strict=True) if x < 3500]
    assert min(climb) >= 0.0


def test_gusts_are_seeded_and_have_the_stated_statistics() -> None:
    times = [0.1 * k for k in range(60_000)]  # 6,000 s
    a = GustyWind(3.0, 1.5, tau_s=2.0, seed=7)
    values = [a(t) for t in times]
    same, other = GustyWind(3.0, 1.5, tau_s=2.0, seed=7), GustyWind(3.0, 1.5, tau_s=2.0, seed=8)
    assert values == [same(t) for t in times]
    assert values[:100] != [other(t) for t in times[:100]]
    mean = statistics.fmean(values)
    u = [x - mean for x in values]
    assert mean == pytest.approx(3.0, abs=0.15)
    assert math.sqrt(statistics.fmean(x * x for x in u)) == pytest.approx(1.5, rel=0.08)
    lag = 20  # one time constant
    r = sum(p * q for p, q in zip(u, u[lag:], strict=False)) / sum(p * p for p in u)
    assert r == pytest.approx(math.exp(-1.0), abs=0.06)


def test_gusts_do_not_depend_on_how_they_are_sampled() -> None:
    coarse = GustyWind(0.0, 2.0, seed=1)
    fine = GustyWind(0.0, 2.0, seed=1)
    fine_values = {round(0.01 * k, 2): fine(0.01 * k) for k in range(5000)}
    for t in (3.0, 17.3, 49.99):
        assert coarse(t) == pytest.approx(fine_values[t], abs=1e-12)


# -- the accelerometer senses specific force


def quiet_ecus() -> Ecus:
    sensors = SensorConfig(vdc2_noise_mps2=0.0, accs_noise_mps2=0.0, accel_bias_sigma_mps2=0.0)
    return Ecus(P, sensors, random.Random(0))


@pytest.mark.parametrize("grade_pct", [-5.0, 3.0])
def test_accelerometer_senses_acceleration_plus_gravity_along_the_road(grade_pct: float) -> None:
    ecus = quiet_ecus()
    truck = Truck(P, 9000.0, grade=ConstantGrade(grade_pct), auto_shift=False)
    truck.reset(60.0 / 3.6, gear=6, pedal=0.6)
    for _ in range(200):
        s = truck.step(DT, 0.6, 0.0)
        sensed = ecus.vdc2(s)["accel_mps2"]
        assert sensed == pytest.approx(s.accel_mps2 + G * math.sin(s.grade_rad), abs=1e-12)
        assert ecus.accs(s)["accel_mps2"] == sensed
    assert s.accel_mps2 != pytest.approx(sensed, abs=0.1)  # the speed's derivative does not


def test_the_accelerometer_feels_the_clutch_close_while_the_driveline_reads_open() -> None:
    """Moving off: the clutch closes in one step and the speed steps; the accelerometer feels
    that step over CLUTCH_FELT_S, and meanwhile CCVS1's clutch switch and ETC1 report the
    driveline open, so no gate takes a sample the engine's torque does not explain."""
    ecus = quiet_ecus()
    truck = Truck(P, 9000.0)
    truck.reset(0.0)
    settling: list[tuple[int, float]] = []
    for k in range(400):
        s = truck.step(DT, 1.0, 0.0)
        sensed = ecus.vdc2(s)["accel_mps2"]
        assert sensed == pytest.approx(s.felt_accel_mps2 + G * math.sin(s.grade_rad), abs=1e-12)
        if s.clutch_settling:
            settling.append((k, sensed - s.accel_mps2))
            assert ecus.ccvs1(s, False)["clutch_switch"] == 1.0  # reported open
            assert ecus.etc1(s)["driveline_engaged"] == 0.0
    first = [felt for k, felt in settling if k - settling[0][0] < 30]  # the moving off's step
    assert len(first) == pytest.approx(CLUTCH_FELT_S / DT, abs=1)
    assert min(first) > 0.0  # the engine's flywheel pushes the truck on


def test_standing_on_a_hill_the_accelerometer_reads_the_grade() -> None:
    ecus = quiet_ecus()
    truck = Truck(P, 9000.0, grade=ConstantGrade(5.0))
    truck.reset(0.0)
    for _ in range(100):
        s = truck.step(DT, 0.0, 1.0)
    assert s.speed_mps == 0.0 and s.accel_mps2 == 0.0
    assert ecus.vdc2(s)["accel_mps2"] == pytest.approx(G * math.sin(math.atan(0.05)), abs=1e-12)


# -- road files


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_grade_file_is_linear_between_rows(tmp_path: Path) -> None:
    road = read_profile(write(tmp_path / "r.csv", "distance_m,grade_pct\n0,0\n1000,4\n2000,-2\n"))
    assert 100.0 * math.tan(road(500.0)) == pytest.approx(2.0)
    assert 100.0 * math.tan(road(1500.0)) == pytest.approx(1.0)
    assert 100.0 * math.tan(road(5000.0)) == pytest.approx(-2.0)  # held beyond the end


def test_altitude_file_gives_the_grade_of_each_segment(tmp_path: Path) -> None:
    text = "distance_m,altitude_m\n0,100\n1000,120\n2000,120\n3000,90\n"
    road = read_profile(write(tmp_path / "alt.csv", text))
    assert 100.0 * math.tan(road(500.0)) == pytest.approx(2.0)
    assert 100.0 * math.tan(road(1500.0)) == pytest.approx(0.0)
    assert 100.0 * math.tan(road(2500.0)) == pytest.approx(-3.0)
    assert road is not None and parse_road(str(tmp_path / "alt.csv"))(2500.0) == road(2500.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("distance_m,grade_pct\n0,1\n100,x\n", "line 3"),
        ("distance_m,grade_pct\n0,1\n100\n", "line 3"),
        ("distance_m,grade_pct\n0,1\n100,1,5\n", "line 3"),
        ("distance_m,grade_pct\n0,1\n100,2\n100,3\n", "line 4"),
        ("distance_m,grade_pct\n0,1\n100,nan\n", "line 3"),
        ("distance_m,grade_pct\n0,1\n100,45\n", f"within +-{MAX_GRADE_PCT:g} %"),
        ("distance_m,altitude_m\n0,0\n10,5\n", f"within +-{MAX_GRADE_PCT:g} %"),
        ("distance_m,altitude_m\n0,0\n", "at least 2"),
        ("distance,grade\n0,1\n", "header"),
        ("", "header"),
        ("distance_m,grade_pct\n", "at least one row"),
    ],
)
def test_bad_road_files_are_refused(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match="^Expected") as info:
        read_profile(write(tmp_path / "bad.csv", text))
    assert message in str(info.value) and "\n" not in str(info.value)


# -- specs


@pytest.mark.parametrize(
    "spec", ["grade", "grade:x", "grade:50", "hills:1.5", "hills:0:800", "hills:2:10", "pass:0",
             "pass:12", "bumpy", "flat:2", "hills:1:800:3"]
)  # fmt: skip
def test_bad_road_specs_are_refused(spec: str) -> None:
    with pytest.raises(ValueError, match="^Expected .* but got"):
        parse_road(spec)


@pytest.mark.parametrize(
    "spec", ["head", "head:-3", "tail:50", "gusts:5", "gusts:5:-1", "gusts:5:2:0", "breeze:3"]
)
def test_bad_wind_specs_are_refused(spec: str) -> None:
    with pytest.raises(ValueError, match="^Expected .* but got"):
        parse_wind(spec)


def test_wind_specs() -> None:
    assert parse_wind("calm") == 0.0
    assert parse_wind("head:5") == 5.0
    assert parse_wind("tail:3") == -3.0
    gusts = parse_wind("gusts:5:2", seed=4)
    assert isinstance(gusts, GustyWind) and gusts.tau_s == 2.0 and gusts.sigma_mps == 2.0
    assert parse_road("flat") is None


# -- the CLI and the truth CSV


def truth(path: Path) -> list[dict[str, str]]:
    with open(path.with_name(path.stem + ".truth.csv"), newline="") as f:
        return list(csv.DictReader(f))


def simulate(path: Path, *extra: str) -> int:
    args = ["simulate", "manoeuvre", "--mass-kg", "9000", "--seed", "2", "-o", str(path)]
    return main([*args, *extra])


def test_road_and_wind_flags_equal_the_older_flags(tmp_path: Path) -> None:
    assert simulate(tmp_path / "a.log", "--road", "grade:2", "--wind", "head:5") == 0
    assert simulate(tmp_path / "b.log", "--grade-pct", "2", "--wind-mps", "5") == 0
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    rows = truth(tmp_path / "a.log")
    assert [float(r["grade_pct"]) for r in rows] == pytest.approx([2.0] * len(rows))
    assert {float(r["wind_mps"]) for r in rows} == {5.0}


def test_truth_appends_grade_and_wind_columns(tmp_path: Path) -> None:
    assert simulate(tmp_path / "flat.log") == 0
    with open(tmp_path / "flat.truth.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header == list(TRUTH_COLUMNS)
    assert header.index("window") == 13 and header[-2:] == ["grade_pct", "wind_mps"]
    rows = truth(tmp_path / "flat.log")
    assert {(r["grade_pct"], r["wind_mps"]) for r in rows} == {("0.0", "0.0")}


def test_hills_and_gusts_from_the_cli_reach_the_truth(tmp_path: Path) -> None:
    log = tmp_path / "hills.log"
    assert simulate(log, "--road", "hills:3:200", "--wind", "gusts:4:1.5:1") == 0
    rows = truth(log)
    grades = [float(r["grade_pct"]) for r in rows]
    winds = [float(r["wind_mps"]) for r in rows]
    assert max(grades) > 1.0 and min(grades) < -1.0  # 11 s at ~80 km/h: over a hill or more
    assert all(abs(g) <= 3.0 + 1e-9 for g in grades)
    assert len(set(winds)) > 50 and 1.0 < statistics.fmean(winds) < 7.0
    for r in rows:
        assert float(r["grade_rad"]) == pytest.approx(math.atan(float(r["grade_pct"]) / 100.0))
    again = tmp_path / "again.log"
    assert simulate(again, "--road", "hills:3:200", "--wind", "gusts:4:1.5:1") == 0
    assert log.read_bytes() == again.read_bytes()


def test_road_file_from_the_cli(tmp_path: Path) -> None:
    road = write(tmp_path / "road.csv", "distance_m,grade_pct\n0,0\n100,4\n")
    assert simulate(tmp_path / "r.log", "--road", str(road)) == 0
    grades = [float(r["grade_pct"]) for r in truth(tmp_path / "r.log")]
    assert grades[0] == 0.0 and grades[-1] == pytest.approx(4.0)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--road", "hills:2"], "--road: Expected a road"),
        (["--road", "nosuch.csv"], "--road: Expected a readable road profile CSV"),
        (["--road", "grade:2", "--grade-pct", "1"], "--road: expected either --road"),
        (["--wind", "gale:9"], "--wind: Expected a wind"),
        (["--wind", "head:5", "--wind-mps", "2"], "--wind: expected either --wind"),
        (["--wind-mps", "50"], "Expected a wind speed within"),
    ],
)
def test_bad_road_and_wind_flags_one_line_error_no_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    assert simulate(tmp_path / "x.log", *extra) != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_manoeuvre_run_on_a_road_carries_it_in_its_state() -> None:
    spec = RunSpec(mass_kg=9000.0, seed=1, grade=parse_road("pass:4:1000"), wind_mps=-2.0)
    run = ManoeuvreRun(spec, Manoeuvre(80.0, 1.0, 1.0, 1.0), lead_in_s=40.0)
    for _ in run.frames():
        pass
    assert max(row[-2] for row in run.truth) == pytest.approx(4.0)  # type: ignore[type-var]
    assert {row[-1] for row in run.truth} == {-2.0}
