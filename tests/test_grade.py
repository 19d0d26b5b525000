"""The grade input: the accelerometer averaged over each sample period, its offset estimated on
the road, and the sixth column a network trained on roads reads."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from support import write_tiny_model
from test_pipeline import CRUISE, traffic

from vlsd import models
from vlsd.aggregate import ON_GRADE, ActivationRule
from vlsd.bulk.replay import BulkSession, difference, replay_bulk
from vlsd.config import DaemonConfig
from vlsd.dataset import road_and_wind_spec
from vlsd.errors import DataError
from vlsd.model import LstmModel, load_model
from vlsd.pipeline import FEATURES, Pipeline, PipelineConfig
from vlsd.pipeline import grade as grade_module
from vlsd.pipeline.grade import GRADE_FEATURE, AccelOffset
from vlsd.pipeline.signals import MeanSignal
from vlsd.replay import run_replay
from vlsd.session import Session, check_model
from vlsd.sim.cycle import SpeedTrace
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import to_message, write_log
from vlsd.sim.scenario import CycleRun, ManoeuvreRun

G_MPS2 = 9.81


def test_mean_signal_is_the_mean_of_its_sources_values_over_the_span() -> None:
    s = MeanSignal(None, 0.1)
    for k, v in enumerate([0.1, 0.2, 0.3, 0.6]):
        assert s.offer(1.0 + 0.04 * k, 0x0B, v, 0.15) == 1
    # at 1.12 s the span (1.02, 1.12] holds 0.2, 0.3 and 0.6
    assert s.value == pytest.approx((0.2 + 0.3 + 0.6) / 3)
    assert s.offer(1.125, 0x0C, 5.0, 0.15) == -1  # another sender, while the lock is fresh
    assert s.offer(1.13, 0x0B, None, 0.15) == 0  # "not available" leaves the mean alone
    assert s.value == pytest.approx((0.2 + 0.3 + 0.6) / 3)
    s.forget()
    assert s.offer(1.15, 0x0C, 1.0, 0.15) == 1  # afresh after forget: nothing of before
    assert s.value == 1.0


def drive(offset: float, grade: float = 0.0, hills_pct: float = 1.5, km: float = 20.0):
    """Ticks of a truck over rolling hills (+-hills_pct every 1,000 m, plus a constant grade %)
    at a speed that swings by 3 m/s every minute: (t, speed, accelerometer), the accelerometer
    noisy and the speed 0.15 s late."""
    rng = np.random.default_rng(3)
    dt = 0.1
    t = np.arange(0.0, km * 1000.0 / 20.0, dt)
    v = 20.0 + 3.0 * np.sin(2 * math.pi * t / 60.0)
    a = 3.0 * 2 * math.pi / 60.0 * np.cos(2 * math.pi * t / 60.0)
    x = np.cumsum(v) * dt
    theta = np.arctan(hills_pct / 100.0 * np.sin(2 * math.pi * x / 1000.0) + grade / 100.0)
    s = a + G_MPS2 * np.sin(theta) + offset + rng.normal(0.0, 0.05, len(t))
    late_v = np.interp(t - 0.15, t, v)
    return zip(t.tolist(), late_v.tolist(), s.tolist(), strict=True)


def test_offset_is_the_distance_weighted_mean_over_hills() -> None:
    est = AccelOffset(0.1)
    values = []
    for t, v, s in drive(offset=0.03):
        est.tick(t, v, s)
        values.append((est.distance_m, est.value()))
    assert all(math.isnan(value) for d, value in values if d < 5000.0)  # not known yet
    assert est.distance_m == pytest.approx(20000.0, rel=0.01)
    assert est.value() == pytest.approx(0.03, abs=0.002)
    uncounted = AccelOffset(0.1)  # the ticks without a fresh speed or accelerometer
    for t, v, s in drive(offset=0.03, km=6.0):
        uncounted.tick(t, math.nan if t < 60 else v, math.nan if 100 <= t < 160 else s)
    assert uncounted.distance_m == pytest.approx(6000.0 - 120 * 20.0, rel=0.05)


def test_hills_that_end_higher_do_not_read_as_offset() -> None:
    """A trip over +-3 % hills that ends near a crest, about 5 m above its start: the end
    point H(x) / x reads g * that height / 10.3 km as offset (5.8 mm/s^2 here); H's slope
    against x does not (-0.9)."""
    est = AccelOffset(0.1)
    sv = kinetic = distance = 0.0
    v_prev = math.nan
    for t, v, s in drive(offset=0.03, hills_pct=3.0, km=10.25):
        est.tick(t, v, s)
        if v_prev == v_prev:
            kinetic += 0.5 * (v * v - v_prev * v_prev)
        sv, distance, v_prev = sv + s * v * 0.1, distance + v * 0.1, v
    end_point = (sv - kinetic) / distance
    assert end_point - 0.03 > 0.003  # the height gained, read as offset
    assert est.value() == pytest.approx(0.03, abs=0.0015)


def test_the_grade_rule_takes_off_a_known_offset() -> None:
    """A window on the flat whose accelerometer reads 0.08 m/s2 high looks like a 0.8 % grade:
    refused for it while the offset is not known, taken once it is; a real 1 % grade is still
    refused (down it, for the acceleration the force balance sees)."""
    rule = ActivationRule()
    t = np.arange(100) * 0.1
    accel = 0.2
    x = np.zeros((100, len(FEATURES)))
    x[:, FEATURES.index("speed_mps")] = 20.0 + accel * t
    x[:, FEATURES.index("accel_mps2")] = accel
    x[:, FEATURES.index("pedal_pct")] = 60.0

    def sensed(grade_pct: float) -> np.ndarray:
        g = 9.80665 * math.sin(math.atan(grade_pct / 100.0))
        return np.column_stack([np.full(100, accel), np.full(100, accel + g + 0.08)])

    assert rule.accepts(x, sensed(0.0)) == ON_GRADE
    assert rule.accepts(x, sensed(0.0), offset_mps2=0.08) is None
    assert rule.accepts(x, sensed(1.0), offset_mps2=0.08) == ON_GRADE
    # down a 1 % grade the force balance sees 0.2 - 0.098 m/s2: too little to tell the mass by
    assert rule.accepts(x, sensed(-1.0), offset_mps2=0.08) == "accel_low"


def test_the_rule_judges_the_force_balance_acceleration_once_the_offset_is_known() -> None:
    """With the offset known, the rule also judges what the accelerometer senses less it,
    a + g sin(theta): a pull down a hill (the wheel speed rising at 0.2 m/s2, the grade doing
    most of it) tells no mass and is refused, also by a model that reads the grade (no grade
    refused); a slow pull up one is still refused for its wheel speed. Without the offset, the
    wheel speed's slope alone is judged, as before."""
    reads_grade = ActivationRule(max_grade_pct=math.inf)
    t = np.arange(100) * 0.1

    def pull(accel: float, grade_pct: float) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros((100, len(FEATURES)))
        x[:, FEATURES.index("speed_mps")] = 20.0 + accel * t
        x[:, FEATURES.index("accel_mps2")] = accel
        x[:, FEATURES.index("pedal_pct")] = 40.0
        g = 9.80665 * math.sin(math.atan(grade_pct / 100.0))
        return x, np.column_stack([np.full(100, accel), np.full(100, accel + g + 0.03)])

    down = pull(0.2, -2.0)  # sensed less offset: 0.2 - 0.196 = 0.004 m/s2
    assert reads_grade.accepts(*down, offset_mps2=0.03) == "accel_low"
    assert reads_grade.accepts(*down) is None  # offset unknown: the wheel slope, 0.2
    assert ActivationRule().accepts(*down) == ON_GRADE  # (a flat network's: on a grade)
    up = pull(0.05, 2.0)  # 0.05 + 0.196
    assert reads_grade.accepts(*up, offset_mps2=0.03) == "accel_low"
    assert reads_grade.accepts(*up) == "accel_low"
    assert reads_grade.accepts(*pull(0.2, 2.0), offset_mps2=0.03) is None
    assert ActivationRule().accepts(*pull(0.2, 2.0), offset_mps2=0.03) == ON_GRADE
    flat = pull(0.16, 0.0)  # on the flat the same either way
    assert reads_grade.accepts(*flat, offset_mps2=0.03) is None
    assert reads_grade.accepts(*flat) is None
    slow = pull(0.12, 0.0)
    assert reads_grade.accepts(*slow, offset_mps2=0.03) == "accel_low"


def test_a_constant_grade_reads_as_offset_and_a_large_one_is_not_taken() -> None:
    """The limit the module states: a trip on one grade cannot tell it from the mounting."""
    for grade, known in ((0.8, True), (2.0, False)):
        est = AccelOffset(0.1)
        for t, v, s in drive(offset=0.0, grade=grade, hills_pct=0.0):
            est.tick(t, v, s)
        if known:
            assert est.value() == pytest.approx(G_MPS2 * math.sin(math.atan(0.008)), abs=0.002)
        else:  # 0.196 m/s^2: beyond MAX_OFFSET_MPS2
            assert math.isnan(est.value())


def test_grade_input_is_a_sixth_column_once_the_offset_is_known(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(grade_module, "MAX_OFFSET_MPS2", 0.2)
    hill: dict = {**CRUISE, "VDC2": {"accel_mps2": 0.1}}  # cruising, the accelerometer 0.1
    frames = list(traffic(30.0, lambda t: hill))
    for min_m, known in ((100.0, True), (5000.0, False)):
        config = PipelineConfig(grade_input=True, grade_min_distance_m=min_m)
        p = Pipeline(config)
        windows = [w for f in frames for w in p.feed(*f)]
        assert windows and all(w.x.shape == (100, len(FEATURES) + 1) for w in windows)
        grade = windows[-1].x[:, -1]
        if known:  # steady on one grade: all of it reads as offset (the test above)
            assert np.all(np.isfinite(grade)) and np.abs(grade).max() < 1e-9
        else:
            assert np.all(np.isnan(grade))
    assert PipelineConfig(grade_input=True).spec()["features"] == [*FEATURES, GRADE_FEATURE]


def test_a_grade_model_needs_a_pipeline_that_gives_the_grade(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="accel_source wheel with grade_input"):
        PipelineConfig(grade_input=True, accel_source="vdc2")
    config = PipelineConfig(grade_input=True)
    model = load_model(str(write_tiny_model(tmp_path / "grade.npz", config)))
    check_model(model, config.spec())
    assert PipelineConfig.for_model(model.metadata).grade_input
    with pytest.raises(DataError, match="expected features") as info:
        check_model(model, PipelineConfig().spec())
    assert "\n" not in str(info.value)


def test_the_shipped_grade_model_by_name(tmp_path: Path) -> None:
    """`--model N4g` and the daemon's `model: N4g` find the shipped file; a path is a path."""
    path = models.resolve("N4g")
    assert path == models.shipped(models.GRADE) and path.is_file()
    model = load_model(str(path))
    assert model.metadata["features"] == [*FEATURES, GRADE_FEATURE]
    assert model.metadata["dataset"]["conditions"] == "roads"
    assert models.resolve(str(tmp_path / "N4g")) == tmp_path / "N4g"
    assert DaemonConfig(model="N4g").model_path() == path


def test_the_offset_is_carried_into_a_later_trip() -> None:
    """The daemon's state file keeps it: a later trip knows it from its first tick."""
    est = AccelOffset(0.1)
    for t, v, s in drive(offset=0.03):
        est.tick(t, v, s)
    carried = est.carried()
    assert carried["distance_m"] == pytest.approx(est.distance_m)
    later = AccelOffset(0.1)
    assert math.isnan(later.value())
    later.restore(carried)
    assert later.value() == pytest.approx(est.value(), abs=1e-12)  # before any tick
    for t, v, s in drive(offset=0.03, km=6.0):
        later.tick(t, v, s)
    assert later.distance_m == pytest.approx(26000.0, rel=0.01)
    assert later.value() == pytest.approx(0.03, abs=0.002)
    climb = AccelOffset(0.1)  # a trip up a long 2 % grade: it reads as offset, but
    climb.restore({"offset_mps2": 0.03, "distance_m": 20000.0})
    for t, v, s in drive(offset=0.03, grade=2.0, hills_pct=0.0, km=6.0):
        climb.tick(t, v, s)
    assert climb.value() == 0.03  # the trip's grade column keeps the offset carried in
    grade_force = G_MPS2 * math.sin(math.atan(0.02))  # the next trip's is the distance's mean
    want = (0.03 * 20000.0 + (0.03 + grade_force) * 6000.0) / 26000.0
    assert climb.carried()["offset_mps2"] == pytest.approx(want, abs=0.003)
    far = AccelOffset(0.1)
    far.restore({"offset_mps2": 0.01, "distance_m": 1e9})  # capped: a remount is relearned
    assert far.distance_m == grade_module.MAX_CARRIED_M and far.value() == pytest.approx(0.01)
    for bad in ({"offset_mps2": math.nan, "distance_m": 1.0}, {"offset_mps2": "0.1"}, {}):
        with pytest.raises(ValueError, match="Expected offset_mps2") as info:
            far.restore(bad)  # type: ignore[arg-type]
        assert "\n" not in str(info.value)
    assert far.value() == pytest.approx(0.01)  # a refused one changes nothing


def hill_frames(grade_pct: float = 2.0, mass_kg: float = 8000.0):
    """A pull on a constant grade, VDC2 on the bus, and the accelerometer's true offset."""
    spec = road_and_wind_spec(mass_kg, 3, f"grade:{grade_pct:g}", "calm")
    run = ManoeuvreRun(spec, Manoeuvre(66.0, 0.3, 0.9, 1.0, 40.0))
    return list(run.frames()), run.ecus.accel_bias


def paired_sessions(tmp_path: Path, session_type: type[Session] = Session):
    """N4 with a (random-weight) grade model, and each alone, all knowing the offset."""
    flat = load_model(str(models.shipped()))
    config = PipelineConfig.for_model(flat.metadata)
    graded = replace(config, grade_input=True)
    path = write_tiny_model(tmp_path / "grade.npz", graded, **{"gate": flat.metadata["gate"]})
    return (  # the grade model loaded twice: the pair's calls counted apart (count_windows)
        session_type(flat, config, grade_model=load_model(str(path))),
        Session(flat, config),
        Session(load_model(str(path)), graded),
    )


def count_windows(model: LstmModel) -> list[int]:
    """The number of windows of each of `model`'s calls from now on."""
    calls: list[int] = []
    predict = model.predict

    def counted(windows: np.ndarray) -> np.ndarray:
        calls.append(len(windows))
        return predict(windows)

    model.predict = counted  # type: ignore[method-assign]
    return calls


def test_a_grade_model_paired_with_n4_takes_its_windows_on_grades(tmp_path: Path) -> None:
    frames, bias = hill_frames()
    pair, flat, grade = paired_sessions(tmp_path)
    for s in (pair, grade):
        s.restore_offset({"offset_mps2": bias, "distance_m": 50_000.0})
    assert pair.grade_model is not None
    asked = count_windows(pair.grade_model)
    got = {}
    for f in frames:
        msg = to_message(f)
        for name, s in (("pair", pair), ("flat", flat), ("grade", grade)):
            for w, _ in s.feed(msg):
                got.setdefault(name, []).append(w)
    assert [w.t_end_s for w in got["pair"]] == [w.t_end_s for w in got["flat"]]
    # N4's verdicts as the pair's rule gives them, the offset known (ActivationRule.accepts)
    pipeline = Pipeline(pair.config)
    assert pipeline.accel_offset is not None
    pipeline.accel_offset.restore({"offset_mps2": bias, "distance_m": 50_000.0})
    windows = [w for f in frames for w in pipeline.feed(*f)]
    verdicts = [ActivationRule().accepts(w.x, w.aux, 0.1, w.offset_mps2) for w in windows]
    assert len(verdicts) == len(got["pair"])
    on_grade = [k for k, v in enumerate(verdicts) if v == ON_GRADE]
    assert on_grade and pair.stats().grade_windows == len(on_grade)
    assert flat.stats().grade_windows == 0
    assert asked == [1] * len(on_grade)  # the grade model ran on those windows alone
    for k, w in enumerate(got["pair"]):
        if k in on_grade:  # the grade model's mass, used
            assert w.reason is None and w.mass_kg == got["grade"][k].mass_kg
        else:  # N4's mass, and the rule's verdict
            assert (w.reason, w.mass_kg) == (verdicts[k], got["flat"][k].mass_kg)


def test_without_a_known_offset_the_pair_is_n4(tmp_path: Path) -> None:
    frames, _ = hill_frames()
    pair, flat, _ = paired_sessions(tmp_path)
    for f in frames:
        pair.feed(to_message(f)), flat.feed(to_message(f))
    assert pair.stats().grade_windows == 0
    assert pair.stats().activation_rejections == flat.stats().activation_rejections
    assert pair.stats().activation_rejections[ON_GRADE] > 0
    assert pair.carried_offset()["distance_m"] > 0 and flat.carried_offset() is None


def test_a_pair_needs_a_model_trained_on_flat_roads_and_a_grade_model(tmp_path: Path) -> None:
    flat = load_model(str(models.shipped()))
    config = PipelineConfig.for_model(flat.metadata)
    roads = load_model(str(models.shipped(models.GRADE)))
    with pytest.raises(DataError, match="grade model: expected features") as info:
        Session(flat, config, grade_model=flat)
    assert "\n" not in str(info.value)
    with pytest.raises(DataError, match="paired with a model trained on flat roads"):
        Session(roads, PipelineConfig.for_model(roads.metadata), grade_model=roads)


def test_the_bulk_path_gives_a_pair_the_same_windows(tmp_path: Path) -> None:
    frames, bias = hill_frames()
    log = tmp_path / "hill.log"
    write_log(log, frames)
    stream = paired_sessions(tmp_path)[0]
    bulk = cast(BulkSession, paired_sessions(tmp_path, BulkSession)[0])
    for s in (stream, bulk):
        s.restore_offset({"offset_mps2": bias, "distance_m": 50_000.0})
    assert bulk.grade_model is not None
    asked = count_windows(bulk.grade_model)
    a, b = run_replay(log, stream), replay_bulk(log, bulk)
    assert stream.stats().grade_windows > 0
    assert sum(asked) == stream.stats().grade_windows  # in batches, the windows on grades alone
    assert difference(b.windows, a.windows) is None, difference(b.windows, a.windows)
    assert difference(bulk.stats(), stream.stats()) is None
    assert bulk.carried_offset() == stream.carried_offset()


@pytest.fixture(scope="module")
def hills_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 min of pulls between 64 and 90 km/h on rolling hills (+-1.5 % every 800 m), 9 t."""
    points = [(0.0, 0.0), (40.0, 80.0)]
    for k in range(40, 560, 75):
        points += [(k + 25.0, 90.0), (k + 45.0, 64.0), (k + 75.0, 90.0)]
    t = np.arange(0.0, 600.0)
    v = np.interp(t, [p[0] for p in points], [p[1] / 3.6 for p in points])
    run = CycleRun(road_and_wind_spec(9000.0, 3, "hills:1.5:800", "calm"), SpeedTrace(t, v))
    log = tmp_path_factory.mktemp("hills") / "hills.log"
    write_log(log, list(run.frames()))
    return log


def replay_summary(log: Path, *extra: str) -> dict[str, Any]:
    """`vlsd replay LOG --json`'s summary line."""
    out = subprocess.run(
        [sys.executable, "-m", "vlsd", "replay", str(log), "--json", *extra],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    summary: dict[str, Any] = json.loads(out[-1])
    return summary


def test_replay_with_n4g_for_the_windows_on_hills(hills_log: Path) -> None:
    """`vlsd replay --grade-model N4g` on the hills: after 5 km the offset is known and N4g
    takes the windows N4 refuses on the hills, and the published mass stays right. With the
    offset known, the pair's rule also judges the acceleration the force balance sees (a + g
    sin(theta)): pulls down the hills, which the wheel speed alone passes, are refused; no
    other refusal moves."""
    alone, pair = replay_summary(hills_log), replay_summary(hills_log, "--grade-model", "N4g")
    assert alone["grade_windows"] == 0 and pair["grade_windows"] > 20
    assert pair["windows_accepted"] == alone["windows_accepted"]
    moved = ("on_grade", "accel_low")
    refused = {r: alone["activation_rejections"].pop(r) for r in moved}
    judged = {r: pair["activation_rejections"].pop(r) for r in moved}
    assert pair["activation_rejections"] == alone["activation_rejections"]
    assert judged["accel_low"] > refused["accel_low"]
    assert alone["windows_used"] + sum(refused.values()) == pair["windows_used"] + sum(
        judged.values()
    )
    assert pair["mass_kg"] == pytest.approx(9000.0, rel=0.02)


@pytest.mark.parametrize("reader", ["bulk", "stream"])
def test_fleet_replay_pairs_as_replay_does(hills_log: Path, tmp_path: Path, reader: str) -> None:
    """`vlsd fleet replay --grade-model N4g`: the trip's mass and windows are `vlsd replay
    --grade-model N4g`'s, N4g's windows among them."""
    pq = pytest.importorskip("pyarrow.parquet")
    from vlsd.cli import main

    pair = replay_summary(hills_log, "--grade-model", "N4g")
    out = tmp_path / "trips.parquet"
    args = ["fleet", "replay", str(hills_log), "-o", str(out), "--reader", reader]
    assert main([*args, "--grade-model", "N4g", "--no-progress"]) == 0
    (row,) = pq.read_table(out).to_pylist()
    assert row["status"] == "ok" and row["mass_kg"] == pair["mass_kg"]
    assert row["windows_used"] == pair["windows_used"] > replay_summary(hills_log)["windows_used"]


def test_fleet_replay_refuses_a_grade_model_that_does_not_read_the_grade(
    hills_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("pyarrow")
    from vlsd.cli import main

    out = tmp_path / "trips.parquet"
    code = main(["fleet", "replay", str(hills_log), "-o", str(out), "--grade-model", "N4"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and not out.exists()
    assert "grade model" in err and "expected features" in err and "\n" not in err, err
