"""Calibration from a truck's own trips (vlsd.calibration, `vlsd calibrate`, truck.calibration):
the fit finds a known torque gain, improves the published estimate of another trip, refuses too
little or inconsistent data in one line, and the daemon loads and writes it."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from vlsd import models
from vlsd.aggregate import AggregateConfig
from vlsd.calibration import (
    Calibration,
    EmptyTripWatch,
    collect,
    fit,
    load_calibration,
    save_calibration,
)
from vlsd.cli import main
from vlsd.config import parse_config
from vlsd.errors import ConfigError
from vlsd.model import load_model
from vlsd.pipeline.config import PipelineConfig
from vlsd.session import Session
from vlsd.sim.cycle import SpeedTrace
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import to_message, write_log
from vlsd.sim.scenario import TRUTH_COLUMNS, CycleRun, ManoeuvreRun, RunSpec
from vlsd.truck import REFERENCE_TRUCK

GAIN = 1.05  # the simulated engine's torque estimate reads 5 % high: a truck not its profile
MASSES = (6800.0, 8800.0, 10800.0)


def _trip(path: Path, mass_kg: float, seed: int, speed_kmh: float = 60.0, s: float = 30.0) -> Path:
    """A full-pedal pull of `s` seconds in top gear (gated, under pedal) by a truck with GAIN."""
    manoeuvre = Manoeuvre(speed_kmh, 0.4, 1.0, 3.0, duration_s=s)
    run = ManoeuvreRun(RunSpec(mass_kg=mass_kg, seed=seed), manoeuvre)
    run.ecus.torque_gain = GAIN
    write_log(path, run.frames(), run.truth, TRUTH_COLUMNS)
    return path


@pytest.fixture(scope="module")
def model():
    return load_model(str(models.shipped()))


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """Three calibration trips at three masses and a fourth at another mass."""
    d = tmp_path_factory.mktemp("trips")
    out = {f"trip{k}": _trip(d / f"trip{k}.log", m, k) for k, m in enumerate(MASSES, 1)}
    out["test"] = _trip(d / "test.log", 9800.0, 9)
    (d / "masses.csv").write_text(
        "log,mass_kg\n" + "".join(f"trip{k}.log,{m:.0f}\n" for k, m in enumerate(MASSES, 1))
    )
    out["masses"] = d / "masses.csv"
    return out


def test_gain_fit_recovers_a_known_torque_gain(logs, model) -> None:
    config = PipelineConfig.for_model(model.metadata)
    trips = [collect(logs[f"trip{k}"], m, model, config, None) for k, m in enumerate(MASSES, 1)]
    result = fit(trips, model, "gain")
    assert result.calibration.torque_gain == pytest.approx(1 / GAIN, abs=0.01)
    assert result.standard_errors[0] < 0.01
    assert result.rms_after_pct < result.rms_before_pct / 5


def _final_error(capsys, log: Path, mass_kg: float, *extra: str) -> float:
    import json

    assert main(["replay", str(log), "--json", "--published-from", "network", *extra]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    return 100.0 * (summary["mass_kg"] - mass_kg) / mass_kg


def test_calibrate_on_three_trips_then_replay_a_fourth(tmp_path, logs, capsys) -> None:
    cal = tmp_path / "truck.cal.yaml"
    trips = [str(logs[f"trip{k}"]) for k in (1, 2, 3)]
    assert main(["calibrate", *trips, "--masses", str(logs["masses"]), "-o", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "torque_gain = " in out and "+- " in out and "(standard error)" in out
    assert all(Path(t).name in out for t in trips)  # each log's error before and after
    fitted = load_calibration(cal)
    assert (
        fitted.model["name"] == models.shipped().name
        and fitted.truck_profile["name"] == "class2-rigid"
    )
    before = _final_error(capsys, logs["test"], 9800.0)
    after = _final_error(capsys, logs["test"], 9800.0, "--calibration", str(cal))
    assert abs(before) > 3.0
    assert abs(after) < 1.0


def test_refuses_too_little_or_inconsistent_data(tmp_path, logs, capsys) -> None:
    out = str(tmp_path / "c.yaml")
    one_mass = [str(logs["trip1"])]
    # Two parameters from trips at one mass: refused; the gain alone is what they allow.
    assert main(["calibrate", "--empty", *one_mass, "--fit", "input", "-o", out]) == 65
    err = capsys.readouterr().err.strip()
    assert "needs trips at different masses" in err and "\n" not in err
    # A log with no gated driving (below the gate's 60 km/h).
    slow = _trip(tmp_path / "slow.log", 8000.0, 3, speed_kmh=40.0, s=12.0)
    assert main(["calibrate", "--empty", str(slow), "-o", out]) == 65
    err = capsys.readouterr().err.strip()
    assert "expected at least 3 distinct used windows" in err and "slow.log" in err
    # One trip's mass wrong by a third: it cannot be fitted with the others.
    wrong = tmp_path / "wrong.csv"
    rows = [(logs["trip1"], 9000), (logs["trip2"], MASSES[1]), (logs["trip3"], MASSES[2])]
    wrong.write_text("".join(f"{p},{m}\n" for p, m in rows))
    assert main(["calibrate", "--masses", str(wrong), "-o", out]) == 65
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: calibrate: ") and "\n" not in err
    assert not Path(out).exists()


def test_calibration_file_checks(tmp_path, logs, capsys) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("torque_gain: 2.0\n")
    with pytest.raises(ConfigError, match=r"torque_gain: expected a number 0\.8\.\.1\.25"):
        load_calibration(path)
    path.write_text("torque_gian: 1.0\n")
    with pytest.raises(ConfigError, match="torque_gian: expected one of"):
        load_calibration(path)
    # Fitted for another model file: refused in one line, exit 65 like every model mismatch.
    save_calibration(path, Calibration(torque_gain=0.95, model={"name": "N4.npz", "digest": "0"}))
    assert main(["replay", str(logs["test"]), "--calibration", str(path)]) == 65
    err = capsys.readouterr().err
    assert "expected a calibration fitted for model N4.npz" in err and err.count("\n") == 1


def test_daemon_config_key(tmp_path) -> None:
    cal = tmp_path / "truck.cal.yaml"
    with pytest.raises(ConfigError, match="truck.calibration: .*no such file"):
        parse_config({"truck": {"calibration": str(cal)}})
    with pytest.raises(ConfigError, match="truck.calibrate_when_empty: expected truck.calib"):
        parse_config({"truck": {"calibrate_when_empty": True}})
    # The daemon writes it: a missing file is fine then.
    assert parse_config({"truck": {"calibration": str(cal), "calibrate_when_empty": True}})
    cal.write_text("torque_gain: 0.0\n")
    with pytest.raises(ConfigError, match=r"^config: truck.calibration: calibration .*torque"):
        parse_config({"truck": {"calibration": str(cal)}})
    save_calibration(cal, Calibration(torque_gain=0.97))
    config = parse_config({"truck": {"calibration": str(cal)}, "state_file": None})
    from vlsd.daemon import Daemon

    session = Daemon(config)._load()
    assert session.calibration is not None and session.calibration.torque_gain == 0.97
    # Self-calibration: the daemon's session records its windows for the watch, same values.
    config = parse_config(
        {"truck": {"calibration": str(cal), "calibrate_when_empty": True}, "state_file": None}
    )
    daemon = Daemon(config)
    session = daemon._load()
    assert daemon._empty_watch is not None and daemon._empty_watch.marker == tmp_path / "empty"
    assert session.calibration is not None and session.calibration.torque_gain == 0.97


def test_daemon_calibrates_itself_on_the_empty_trip_after_a_stop(tmp_path, model, caplog) -> None:
    """Marker `empty` beside truck.calibration: the trip after the next loading stop, at curb
    mass, gives the torque gain; the file is written, applied and the marker removed."""
    points = [(0, 0), (16, 0), (38, 60), (78, 90), (98, 62), (133, 90)]  # s, km/h
    t = np.arange(0.0, 134.0)
    v = np.interp(t, [p[0] for p in points], [p[1] / 3.6 for p in points])
    run = CycleRun(RunSpec(mass_kg=REFERENCE_TRUCK.curb_mass_kg, seed=5), SpeedTrace(t, v))
    run.ecus.torque_gain = GAIN
    aggregate = AggregateConfig(loading_stop_s=4.0)  # the stop: parked at the start
    session = Session(model, PipelineConfig.for_model(model.metadata), aggregate)
    cal = tmp_path / "truck.cal.yaml"
    (tmp_path / "empty").touch()
    watch = EmptyTripWatch(
        cal, REFERENCE_TRUCK.curb_mass_kg, {"name": "N4.npz", "digest": "d"}, {}, 4.0
    )
    watch.install(session)
    with caplog.at_level(logging.INFO, logger="vlsd.calibration"):
        for frame in run.frames():
            records = session.feed(to_message(frame))
            if records:
                watch.after_windows(session, records)
    assert watch.fitted is not None, caplog.text
    assert load_calibration(cal).torque_gain == pytest.approx(1 / GAIN, abs=0.01)
    assert session.calibration is not None
    assert session.calibration.torque_gain == pytest.approx(1 / GAIN, abs=0.01)
    assert not (tmp_path / "empty").exists()
    assert "self-calibration on the empty trip" in caplog.text
