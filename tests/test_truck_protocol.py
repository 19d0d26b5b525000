"""The paper's protocol for any truck profile: the training grid, the test masses, `vlsd train`
and `vlsd evaluate --truck`, `vlsd simulate fleet --truck` and the torque gain error option."""

from __future__ import annotations

import csv
import json
import re
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from vlsd.cli import main
from vlsd.config import parse_config
from vlsd.dataset import DatasetSpec, build, range_masses
from vlsd.evaluate import TEST_MASSES
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import parse_id
from vlsd.logs import read_log
from vlsd.model.file import read_metadata
from vlsd.models import available, default_for, shipped
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.sim.ecu import SensorConfig
from vlsd.truck.profile import ProfileError, load_profile, profile_path

TRACTOR = load_profile("class5-tractor")
RIGID = load_profile("class2-rigid")
CODEC = Codec()


def vlsd(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vlsd", *argv], capture_output=True, text=True, timeout=600
    )


def test_the_protocol_ranges_and_test_masses_come_from_the_profile() -> None:
    # class 2: the paper's R_i = [6.8, 6.8 + i] t and 21 masses at 200 kg, as before profiles
    assert RIGID.protocol_ranges() == (1.0, 2.0, 3.0, 4.0)
    assert RIGID.test_masses() == TEST_MASSES
    # the tractor: nested as the paper's, R_i = curb + [0, 6 i] t, up to 39.7 t of its 40 t
    assert TRACTOR.protocol_ranges() == (6.0, 12.0, 18.0, 24.0)
    masses = TRACTOR.test_masses()
    assert len(masses) == 21 and masses[0] == TRACTOR.params.curb_mass_kg == 15_729
    assert masses[-1] == 39_729 and set(np.diff(masses).round(6)) == {1200.0}
    assert masses[-1] <= TRACTOR.params.max_laden_mass_kg


def test_the_tractor_gates_its_top_two_gears_and_the_rigid_truck_its_top_gear() -> None:
    assert TRACTOR.gated_gears == TRACTOR.gears == (11, 12)
    assert RIGID.gated_gears == () and RIGID.gears == (6,)
    # the class-2 gate is the paper's, recorded as before (the shipped N4's metadata)
    shipped_gate = read_metadata(str(shipped()))["gate"]
    assert PipelineConfig().gate_settings() == shipped_gate and "gears" not in shipped_gate
    tractor = PipelineConfig(top_gear=12, gears=TRACTOR.gated_gears)
    assert tractor.gate_settings()["gears"] == [11, 12]
    assert PipelineConfig.for_model({**tractor.spec()}).gated_gears == (11, 12)
    # the daemon takes them with the profile's top gear; a top gear of its own gates it alone
    truck = {"profile": "class5-tractor"}
    assert parse_config({"truck": truck}).pipeline_config().gated_gears == (11, 12)
    alone = parse_config({"truck": {**truck, "top_gear": 11}}).pipeline_config()
    assert alone.gated_gears == (11,)
    assert parse_config({}).pipeline_config().gated_gears == (6,)


@pytest.mark.parametrize(
    ("value", "shown"),
    [([12, 11], "[12, 11]"), ([10, 11], "[10, 11]"), ([11, 13], "[11, 13]"), ("12", "'12'")],
)
def test_gated_gears_must_rise_to_the_top_gear(tmp_path: Path, value: object, shown: str) -> None:
    doc = yaml.safe_load(profile_path("class5-tractor").read_text())
    doc["gearbox"]["gated_gears"] = value
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ProfileError) as err:
        load_profile(str(path))
    assert str(err.value) == (
        f"truck profile {path}: gearbox.gated_gears: expected a rising list of gears 1..12 "
        f"ending at top_gear 12, but got {shown}"
    )


def tractor_grid(gears: tuple[int, ...] = ()) -> DatasetSpec:
    """Every 40th manoeuvre of the tractor's grid at its lightest and heaviest R4 masses."""
    return DatasetSpec(
        range_t=24,
        masses=2,
        manoeuvre_stride=40,
        sensors=SensorConfig(gearbox=TRACTOR.gearbox),
        params=TRACTOR.params,
        gears=gears,
    )


def test_the_tractor_grid_has_its_masses_and_is_driven_in_its_gated_gears() -> None:
    spec = tractor_grid(gears=TRACTOR.gated_gears)
    assert {m for m, *_ in spec.runs()} == {15_729.0, 39_729.0}
    assert range_masses(24, curb_kg=15_729)[1] == 15_729 + 3_000
    gears = PipelineConfig(top_gear=12, gears=TRACTOR.gated_gears)
    ds = build(spec, gears, workers=1, cache=False, progress=False)
    assert set(ds.y.tolist()) == {15_729.0, 39_729.0} and len(ds.x) >= 10
    # windows in both gears, told apart by engine over wheel speed (12th: 51, 11th: 66 rpm/(m/s))
    ratio = ds.x[:, :, 2].mean(axis=1) / ds.x[:, :, 0].mean(axis=1)
    in_11th = np.abs(ratio - TRACTOR.params.engine_rpm_at(1.0, 11)) < 3.0
    in_12th = np.abs(ratio - TRACTOR.params.engine_rpm_at(1.0, 12)) < 3.0
    assert in_11th.any() and in_12th.any() and (in_11th | in_12th).all()
    # the top gear alone takes the 12th-gear runs only
    top = build(spec, PipelineConfig(top_gear=12), workers=1, cache=False, progress=False)
    assert len(top.x) == in_12th.sum() and top.rejections["not_top_gear"] > 0
    # the paper's grid in the top gear alone, as before gated gears
    spec = tractor_grid()
    assert {spec.gear(k) for k in range(len(spec.runs()))} == {12}
    ds = build(spec, PipelineConfig(top_gear=12), workers=1, cache=False, progress=False)
    assert set(ds.y.tolist()) == {15_729.0, 39_729.0} and len(ds.x) >= 10
    # the class-2 truck's gate (6th gear) takes none of the tractor's driving
    sixth = build(spec, PipelineConfig(top_gear=6), workers=1, cache=False, progress=False)
    assert len(sixth.x) == 0 and sixth.rejections["not_top_gear"] > 0
    # a different truck, a different cache entry
    assert ds.digest != build(
        DatasetSpec(range_t=24, masses=2, manoeuvre_stride=40), PipelineConfig(top_gear=12),
        workers=1, cache=False, progress=False,
    ).digest  # fmt: skip


def test_the_shipped_tractor_models_are_the_nested_protocol() -> None:
    """N1-N4 over R_i = curb + [0, 6 i] t, each for the tractor's profile and gated gears; the
    last one the default where no model is given."""
    shipped_models = available("class5-tractor")
    assert list(shipped_models) == ["tractor/N1", "tractor/N2", "tractor/N3", "tractor/N4"]
    curb = TRACTOR.params.curb_mass_kg
    ranges = TRACTOR.protocol_ranges()
    for (name, path), range_t in zip(shipped_models.items(), ranges, strict=True):
        meta = read_metadata(str(path))
        assert meta["mass_range_kg"] == [curb, curb + 1000.0 * range_t], name
        assert meta["truck_profile"] == TRACTOR.metadata()
        assert meta["gate"] == PipelineConfig(top_gear=12, gears=(11, 12)).gate_settings()
    assert default_for("class5-tractor") == shipped_models["tractor/N4"]


@pytest.fixture(scope="module")
def tractor_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    path = tmp_path_factory.mktemp("tractor") / "T.npz"
    done = vlsd(
        "train", "--truck", "class5-tractor", "--range-t", "6", "--stride", "110",
        "--epochs", "2", "--workers", "1", "--no-progress", "-o", str(path),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return path


def test_a_tractor_model_records_its_profile_range_and_gate(tractor_model: Path) -> None:
    meta = read_metadata(str(tractor_model))
    assert meta["truck_profile"] == TRACTOR.metadata()
    assert meta["mass_range_kg"] == [15_729.0, 21_729.0]
    assert meta["gate"]["top_gear"] == 12 and meta["gate"]["gears"] == [11, 12]
    assert meta["truck"]["curb_mass_kg"] == 15_729 and meta["truck"]["reference_torque_nm"] == 2134


def test_evaluate_runs_the_tractor_model_on_the_tractor_and_refuses_it_elsewhere(
    tractor_model: Path, tmp_path: Path
) -> None:
    out = tmp_path / "eval"
    done = vlsd(
        "evaluate", str(tractor_model), "--truck", "class5-tractor", "--conditions", "flat",
        "--mass-step-kg", "30000", "--no-rls", "--workers", "1", "-o", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads((out / "evaluation.json").read_text())
    runs = result["conditions"]["flat"]["published"]["T"]["runs"]
    assert set(runs) == {"15729"}  # a step past the 24 t protocol load: the curb mass only
    # T3 (1,540-1,550 s) in the tractor's 12th gear; its AMT upshifts to 12th only above
    # ~70 km/h, after T1 and T2 (docs/trucks.md)
    assert result["table"]["T"]["T3"]["masses"] == 1
    refused = vlsd("evaluate", str(tractor_model), "-o", str(out))  # class2-rigid
    assert refused.returncode == 65 and refused.stderr.count("\n") == 1
    assert "class2-rigid" in refused.stderr and "Traceback" not in refused.stderr


def test_simulate_fleet_drives_the_profile_truck(tmp_path: Path) -> None:
    assert main(["simulate", "fleet", "--truck", "class5-tractor", "--trucks", "1",
                 "--days", "1", "-o", str(tmp_path)]) == 0  # fmt: skip
    with open(tmp_path / "masses.csv") as f:
        rows = list(csv.DictReader(f))
    plated = 15_729 + 24_000 * 4 / 5  # within the tractor's protocol range, overload too
    assert {float(r["max_laden_mass_kg"]) for r in rows} == {plated}
    assert float(rows[0]["mass_kg"]) == plated + 500  # truck 0 overloaded
    assert all(15_729 < float(r["mass_kg"]) <= plated + 500 for r in rows)
    pipe = Pipeline(PipelineConfig(top_gear=12))
    for msg in read_log(tmp_path / "truck000-day01.log"):
        pipe.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    assert pipe.stats().samples_accepted > 100  # driven in the tractor's 12th gear
    assert pipe.reference_torque() == TRACTOR.params.reference_torque_nm


def eec1_torques(path: Path) -> list[float]:
    group = CODEC.group("EEC1")
    out = []
    for msg in read_log(path):
        if parse_id(msg.arbitration_id).pgn == group.pgn:
            value = CODEC.decode_payload(group, bytes(msg.data))["actual_torque_pct"]
            out.append(float("nan") if value is None else value)
    return out


def test_the_torque_error_option_scales_the_reported_torque_only(tmp_path: Path) -> None:
    logs = {}
    for pct in ("0", "5"):
        logs[pct] = tmp_path / f"gain{pct}.log"
        argv = ["simulate", "manoeuvre", "--mass-kg", "9000", "--seed", "2",
                "--torque-error-pct", pct, "-o", str(logs[pct])]  # fmt: skip
        assert main(argv) == 0
    plain, high = eec1_torques(logs["0"]), eec1_torques(logs["5"])
    ratios = [h / p for p, h in zip(plain, high, strict=True) if p >= 40.0]
    assert len(ratios) > 50 and statistics.median(ratios) == pytest.approx(1.05, abs=0.01)
    truth = [p.with_name(p.stem + ".truth.csv").read_text() for p in logs.values()]
    assert truth[0] == truth[1]  # the truck drove the same: only its report changed
    done = vlsd("simulate", "cycle", "--mass-kg", "9000", "--torque-error-pct", "60", "-o",
                str(tmp_path / "x.log"))  # fmt: skip
    assert done.returncode == 64 and "--torque-error-pct: expected -50..50 %, but got 60" in (
        done.stderr
    )


def test_the_demo_drives_the_tractor_with_its_shipped_model(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """One and a half minutes of the tailored WLTC (1,500-1,590 s: the tractor reaches 12th gear
    by 1,540 s), at the default speed factor, onto a virtual bus."""
    import functools

    import vlsd.demo
    from vlsd.sim.cycle import SpeedTrace, tailored_wltc
    from vlsd.sim.scenario import CycleRun

    cycle = tailored_wltc()
    part = (cycle.t_s >= 1500.0) & (cycle.t_s <= 1590.0)
    trace = SpeedTrace(cycle.t_s[part] - 1500.0, cycle.speed_mps[part])
    monkeypatch.setattr(vlsd.demo, "CycleRun", functools.partial(CycleRun, trace=trace))
    assert main(["demo", "--truck", "class5-tractor", "--mass-kg", "27000", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "truck: 27000 kg" in out and "top gear (12th)" in out
    # its 12th-gear windows reached the tractor's network (and the trip fit, which reads the
    # lower gears too, may already be sure)
    counts = re.findall(r"(?:converging|converged) \((\d+) windows?\)", out)
    assert counts and int(counts[-1]) > 0
