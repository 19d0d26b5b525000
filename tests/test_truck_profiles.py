"""Truck profiles (issue 10): the shipped ones, their checks, the model/profile check, and the
tractor-semitrailer driven by the simulator, gated in its top gear and published as CVW."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from support import write_tiny_model

from vlsd.config import parse_config
from vlsd.daemon import Daemon
from vlsd.errors import ConfigError, DataError
from vlsd.j1939.codec import Codec
from vlsd.model.file import read_metadata
from vlsd.models import shipped
from vlsd.pipeline import Pipeline, PipelineConfig, Window
from vlsd.publish import cvw_payload
from vlsd.sim.cycle import SpeedTrace
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import write_log
from vlsd.sim.scenario import TRUTH_COLUMNS, CycleRun, ManoeuvreRun, RunSpec
from vlsd.tripfit import TripFit, TripFitConfig
from vlsd.truck import REFERENCE_TRUCK
from vlsd.truck.profile import (
    ProfileError,
    check_model_profile,
    load_profile,
    parse_profile,
    profile_path,
)

TRACTOR = load_profile("class5-tractor")
RIGID = load_profile("class2-rigid")


def shipped_document(name: str) -> dict[str, object]:
    doc = yaml.safe_load(profile_path(name).read_text())
    assert isinstance(doc, dict)
    return doc


def test_the_default_profile_is_the_reference_truck() -> None:
    # Every field equal (and of the same type), so the simulator's bytes cannot change.
    assert RIGID.params == REFERENCE_TRUCK
    for field in REFERENCE_TRUCK.__dataclass_fields__:
        assert type(getattr(RIGID.params, field)) is type(getattr(REFERENCE_TRUCK, field))
    assert (RIGID.combination, RIGID.gearbox) == ("rigid", "manual")


def test_the_tractor_profile_is_a_12_speed_semitrailer_combination() -> None:
    p = TRACTOR.params
    assert (TRACTOR.combination, TRACTOR.gearbox) == ("tractor-semitrailer", "automated")
    assert len(p.gear_ratios) == 12 and p.top_gear == 12 and p.gear_ratios[-1] == 1.0
    assert 14_000 <= p.curb_mass_kg < 16_000 and p.max_laden_mass_kg == 40_000
    # The semitrailer's axles carry weight: more tyres roll, so the combined coefficient
    # differs from the tractor's two axles alone.
    solo = replace(p, trailer_axle_share=0.0, tyres_trailer=0)
    assert p.rolling_resistance_coefficient(30_000) != solo.rolling_resistance_coefficient(30_000)
    assert TRACTOR.digest != RIGID.digest


def test_every_shipped_value_names_its_source() -> None:
    # Each value carries a comment (its source, or "assumed" / "derived"), on its line or on
    # the line above (a curve's, a section's).
    for name in ("class2-rigid", "class5-tractor"):
        previous = ""
        for line in profile_path(name).read_text().splitlines():
            text = line.strip()
            if text and not text.startswith("#") and not text.endswith(":"):
                assert "#" in text or "#" in previous, f"{name}: {text}"
            previous = text or previous


def mutate(doc: dict[str, object], path: str, value: object) -> dict[str, object]:
    """A copy of `doc` with the dotted key `path` set to `value` (None: removed)."""
    out = json.loads(json.dumps(doc))
    *sections, key = path.split(".")
    node = out
    for s in sections:
        node = node[s]
    if value is None:
        del node[key]
    else:
        node[key] = value
    return out


@pytest.mark.parametrize(
    ("path", "value", "words"),
    [
        ("masses.curb_mass_t", 6.8, ["masses.curb_mass_t", "unknown key"]),  # a wrong unit
        ("masses.curb_mass_kg", None, ["masses.curb_mass_kg", "missing"]),
        ("masses.curb_mass_kg", "6800 kg", ["masses.curb_mass_kg", "'6800 kg'"]),
        ("masses.curb_mass_kg", 13_000, ["curb_mass_kg < max_laden_mass_kg"]),
        ("engine.speed_rpm", [600, 800, 800] + [1000] * 9, ["engine.speed_rpm", "rising"]),
        ("engine.motoring_torque_nm", [-35, -30] + [-40] * 10, ["motoring", "non-rising"]),
        ("engine.full_load_torque_nm", [478, 666], ["full_load_torque_nm", "list of 12"]),
        ("engine.idle_rpm", 300, ["engine.idle_rpm", "600..2600"]),
        ("gearbox.ratios", [6.7, 3.8, 3.8, 1.48, 1.0, 0.73], ["gearbox.ratios", "falling"]),
        ("gearbox.top_gear", 7, ["gearbox.top_gear", "1..6", "7"]),
        ("gearbox.kind", "cvt", ["gearbox.kind", "manual, automated"]),
        ("axle.loss_input_torque_nm", [10, 1990, 4919], ["axle.loss_input_torque_nm", "0 Nm"]),
        ("wheels.radius_m", 0, ["wheels.radius_m", "in (0.1, 2]"]),
        ("wheels.front_axle_share", 1.0, ["axle shares"]),
        ("combination", "tractor-semitrailer", ["wheels.trailer_tyres", "semitrailer"]),
        ("body", None, ["body", "missing"]),
        ("name", "Class 2", ["name", "lower-case"]),
        ("masses.protocol_load_kg", 40_000, ["masses.protocol_load_kg", "(0, 33200]"]),
    ],
)
def test_a_bad_profile_is_refused_in_one_line_naming_file_and_key(
    tmp_path: Path, path: str, value: object, words: list[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(mutate(shipped_document("class2-rigid"), path, value)))
    with pytest.raises(ProfileError) as err:
        load_profile(str(bad))
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"truck profile {bad}: ")
    for word in words:
        assert word in text
    assert err.value.exit_code == 78


def test_a_profile_that_is_no_file_or_no_yaml_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="shipped profile .* or a profile file"):
        load_profile(str(tmp_path / "none.yaml"))
    twice = tmp_path / "twice.yaml"
    twice.write_text("name: a\nname: b\n")
    with pytest.raises(ProfileError, match="name: expected each key once"):
        load_profile(str(twice))


def test_a_profile_file_gives_its_truck(tmp_path: Path) -> None:
    doc = mutate(shipped_document("class2-rigid"), "axle.final_drive_ratio", 3.9)
    doc = mutate(doc, "name", "my-rigid")
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(doc))
    mine = load_profile(str(path))
    assert mine.name == "my-rigid" and mine.params.final_drive == 3.9
    assert mine.params.gear_ratios == REFERENCE_TRUCK.gear_ratios
    assert parse_profile(doc).digest == mine.digest != RIGID.digest


# -- models and profiles ----------------------------------------------------------------------


def test_a_shipped_model_without_the_key_is_taken_for_the_class2_profile() -> None:
    metadata = read_metadata(shipped())
    assert "truck_profile" not in metadata
    check_model_profile(metadata, RIGID)  # accepted
    with pytest.raises(DataError) as err:
        check_model_profile(metadata, TRACTOR, "model N4.npz")
    text = str(err.value)
    assert err.value.exit_code == 65 and "\n" not in text
    assert "class5-tractor" in text and "'class2-rigid'" in text


def test_a_model_is_refused_with_another_profile_unless_made_for_the_class() -> None:
    made = {"truck_profile": TRACTOR.metadata()}
    check_model_profile(made, TRACTOR)
    with pytest.raises(DataError, match="made for truck profile class2-rigid"):
        check_model_profile(made, RIGID)
    # Same name, other parameters: another truck.
    other = {"truck_profile": {"name": "class5-tractor", "digest": "0" * 16}}
    with pytest.raises(DataError, match="0000000000000000"):
        check_model_profile(other, TRACTOR)
    for_class = {"truck_profile": {"class": TRACTOR.vehicle_class}}
    check_model_profile(for_class, TRACTOR)
    with pytest.raises(DataError, match="trucks of class vecto-class-2-rigid"):
        check_model_profile(for_class, RIGID)


def test_the_config_takes_the_profile_and_its_defaults() -> None:
    truck = parse_config({"truck": {"profile": "class5-tractor"}}).truck
    assert (truck.profile, truck.top_gear, truck.curb_mass_kg) == ("class5-tractor", 12, 15729.0)
    given = parse_config({"truck": {"profile": "class5-tractor", "top_gear": 11}}).truck
    assert given.top_gear == 11
    assert parse_config({}).truck.top_gear == REFERENCE_TRUCK.top_gear
    with pytest.raises(ConfigError, match=r"^config: truck.profile: expected a shipped profile"):
        parse_config({"truck": {"profile": "class9"}})


def test_cvw_of_a_tractor_semitrailer_carries_the_combination_only() -> None:
    codec = Codec.default()
    cvw = codec.group("CVW")
    rigid = codec.decode_payload(cvw, cvw_payload(9000.0))
    combination = codec.decode_payload(cvw, cvw_payload(30000.0, semitrailer=True))
    assert rigid["powered_vehicle_weight_kg"] == rigid["gross_combination_weight_kg"] == 9000.0
    assert combination["gross_combination_weight_kg"] == 30000.0
    assert combination["powered_vehicle_weight_kg"] is None  # "not available"


# -- the simulator and the gate ---------------------------------------------------------------


def test_both_profiles_simulate_and_the_default_makes_the_same_bytes() -> None:
    m = Manoeuvre(80.0, 0.0, 1.0, 1.0)
    default = list(ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3), m).frames())
    rigid = list(ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3, params=RIGID.params), m).frames())
    assert rigid == default
    tractor = ManoeuvreRun(RunSpec(mass_kg=30000.0, seed=3, params=TRACTOR.params), m)
    frames = list(tractor.frames())
    gears = {row[TRUTH_COLUMNS.index("gear")] for row in tractor.truth}
    assert gears == {12} and len(frames) > 1000
    speed = [row[TRUTH_COLUMNS.index("speed_mps")] for row in tractor.truth]
    assert speed[-1] > speed[0]  # full pedal pulls 30 t in 12th


def tractor_drive(tmp_path: Path) -> Path:
    """A 30 t tractor-semitrailer accelerating from 60 to 85 km/h and cruising: its log."""
    t = np.arange(0.0, 121.0)
    v_kmh = np.minimum(60.0 + t * 25.0 / 50.0, 85.0)
    run = CycleRun(
        RunSpec(
            mass_kg=30000.0,
            seed=5,
            params=TRACTOR.params,
            sensors=SensorConfig(gearbox=TRACTOR.gearbox),
        ),
        SpeedTrace(t, v_kmh / 3.6),
    )
    path = tmp_path / "tractor.log"
    write_log(path, run.frames(), run.truth, TRUTH_COLUMNS)
    gears = [row[TRUTH_COLUMNS.index("gear")] for row in run.truth]
    assert gears[0] < 12 and gears[-1] == 12  # it shifts up through the AMT's gears
    return path


def vlsd(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vlsd", *argv], capture_output=True, text=True, timeout=300
    )


def gated_windows(log: Path, config: PipelineConfig) -> tuple[list[Window], Pipeline]:
    from vlsd.logs import read_log

    pipe = Pipeline(config)
    windows = []
    for msg in read_log(log):
        if msg.is_extended_id and not msg.is_error_frame:
            windows += pipe.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    return windows, pipe


def test_the_tractor_is_gated_in_its_gated_gears_and_replayed_with_its_model(
    tmp_path: Path,
) -> None:
    log = tractor_drive(tmp_path)
    accepted = {}
    for gears in ((12,), (11, 12), (6,)):
        _, pipe = gated_windows(log, PipelineConfig(top_gear=gears[-1], gears=gears))
        stats = pipe.stats()
        accepted[gears] = stats.samples_accepted
        assert stats.rejections["clutch_open"] > 0  # AMT shifts: ETC1/ETC2, no clutch switch
    assert accepted[(6,)] == 0 and 300 < accepted[(12,)] < accepted[(11, 12)]

    model = write_tiny_model(
        tmp_path / "tractor.npz",
        PipelineConfig(top_gear=12),
        truck_profile=TRACTOR.metadata(),
    )
    done = vlsd("replay", str(log), "--truck", "class5-tractor", "--model", str(model), "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.splitlines()[-1])
    assert summary["summary"] and summary["samples_accepted"] > 300
    # without --model: the model vlsd ships for the tractor (the class-2 one would be refused)
    done = vlsd("replay", str(log), "--truck", "class5-tractor", "--json")
    assert done.returncode == 0, done.stderr
    windows = [json.loads(line) for line in done.stdout.splitlines()[:-1]]
    masses = [w["window_mass_kg"] for w in windows if w.get("window_mass_kg") is not None]
    assert masses and all(abs(m - 30000.0) < 3000.0 for m in masses)
    summary = json.loads(done.stdout.splitlines()[-1])  # its gate: 11th and 12th (in words)
    assert "not in gears 11, 12 in " in summary["reason_text"]
    refused = vlsd("replay", str(log), "--model", str(model))  # --truck class2-rigid
    assert refused.returncode == 65 and "Traceback" not in refused.stderr
    assert refused.stderr.count("\n") == 1 and "class2-rigid" in refused.stderr


def test_the_trip_fit_takes_each_seconds_gear_from_engine_over_wheel_speed(
    tmp_path: Path,
) -> None:
    """Gated in 11th and 12th, the fit reads each second's gear from the ratio (of all the
    gears) and its wheel force from that gear's; a fit of the top gear alone leaves the 11th's
    seconds out rather than taking them at the top gear's ratio (28 % low)."""
    windows, _ = gated_windows(tractor_drive(tmp_path), PipelineConfig(top_gear=12, gears=(11, 12)))
    top_only = TripFitConfig(max_rotating_share=0.0)
    fits = {
        "both": TripFit(TRACTOR.params, gears=(11, 12)),
        "top": TripFit(TRACTOR.params, top_only),
    }
    assert fits["both"].gears == (7, 8, 9, 10, 11, 12)  # rotating parts within 20 % of curb
    assert fits["top"].gears == (12,)
    last = -1.0
    for w in windows:
        for i, row in enumerate(np.hstack([w.x, w.aux]).tolist()):
            t = w.t_end_s - 0.1 * (len(w.x) - 1 - i)
            if t > last + 0.05:  # overlapping windows: each sample once
                for fit in fits.values():
                    fit.add_sample(t, tuple(row))
        last = w.t_end_s
    both, top = fits["both"].estimate(), fits["top"].estimate()
    assert both is not None and top is not None
    assert abs(both.mass_kg - 30000.0) < 0.05 * 30000.0
    assert top.seconds < both.seconds


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        # the tractor's loads end at its 40 t maximum: 24.271 t above its curb mass
        (("train", "--truck", "class5-tractor", "--range-t", "25", "-o", "x.npz"), "24.271"),
        (("train", "--truck", "nonesuch", "-o", "x.npz"), "nonesuch"),
        # a class-2 model for the tractor's test cycles
        (("evaluate", "--truck", "class5-tractor", str(shipped("N1"))), "class5-tractor"),
        (
            ("simulate", "cycle", "--truck", "nonesuch", "--mass-kg", "9000", "-o", "x.log"),
            "nonesuch",
        ),
    ],
)
def test_commands_say_in_one_line_what_they_cannot_do_for_a_truck(
    argv: tuple[str, ...], named: str
) -> None:
    done = vlsd(*argv)
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode in (64, 65, 78) and len(errors) == 1 and "Traceback" not in done.stderr
    assert named in errors[0]


def test_the_daemon_takes_the_model_shipped_for_its_truck_profile() -> None:
    cfg = parse_config(
        {
            "bus": {"interface": "virtual", "channel": f"profiles-{uuid.uuid4().hex[:8]}"},
            "truck": {"profile": "class5-tractor"},
            "state_file": None,
        }
    )
    assert cfg.model_path() == shipped("tractor/N4")
    daemon = Daemon(cfg)
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    try:
        assert daemon.ready.wait(10.0)
    finally:
        daemon.request_stop()
        thread.join(5.0)
    assert not thread.is_alive() and daemon.session is not None
    assert daemon.session.model.metadata["truck_profile"] == TRACTOR.metadata()


@pytest.mark.parametrize("case", ["class-2 model", "profile file without a shipped model"])
def test_the_daemon_refuses_a_model_made_for_another_truck(tmp_path: Path, case: str) -> None:
    if case == "class-2 model":
        truck, model, named = (
            "class5-tractor",
            f"model: {shipped()}\n",
            "truck profile class5-tractor",
        )
    else:  # the tractor's parameters under another name: vlsd ships no model for it
        doc = shipped_document("class5-tractor") | {"name": "my-tractor"}
        (tmp_path / "mine.yaml").write_text(yaml.safe_dump(doc))
        truck, model, named = str(tmp_path / "mine.yaml"), "", "ships none for it"
    config = tmp_path / "vlsd.yaml"
    config.write_text(
        f"bus: {{interface: virtual, channel: profiles}}\ntruck: {{profile: {truck}}}\n"
        f"state_file: null\n{model}"
    )
    done = vlsd("run", "--config", str(config))
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode == 65 and "Traceback" not in done.stderr
    assert len(errors) == 1 and named in errors[0]
