"""`vlsd replay`: the --json contract, the text report, real captures, plot, bus playback."""

from __future__ import annotations

import importlib.resources
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from support import REAL_LOGS_DIR, TOP_GEAR_NORMALISATION, write_tiny_model

from vlsd.calibration import Calibration, save_calibration
from vlsd.cli import main
from vlsd.model import load_model, save_model
from vlsd.pipeline import PipelineConfig
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import write_log
from vlsd.sim.scenario import TRUTH_COLUMNS, ManoeuvreRun, RunSpec

REAL = REAL_LOGS_DIR
WHEEL = PipelineConfig(accel_source="wheel")
REAL_LOGS = [
    "css-j1939-stationary-186s.log",
    "css-j1939-stationary-186s.MF4",
]


def tiny_model(path: Path) -> Path:
    """Random weights, metadata fitting the default pipeline (the real N4 may not exist yet)."""
    return write_tiny_model(path, normalisation=TOP_GEAR_NORMALISATION)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 31 s drive in top gear (21 windows) as candump -L and BLF, with its truth; a model."""
    folder = tmp_path_factory.mktemp("replay")
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3), Manoeuvre(62.0, 0.7, 0.7, 1.0, 30.0))
    frames = list(run.frames())
    out = {"log": folder / "drive.log", "blf": folder / "drive.blf"}
    write_log(out["log"], frames, run.truth, TRUTH_COLUMNS)
    write_log(out["blf"], frames)
    out["model"] = tiny_model(folder / "tiny.npz")
    return out


def replay(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(["replay", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def json_lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines()]


def test_json_contract_from_the_command_line(files: dict[str, Path]) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "vlsd", "replay", str(files["log"]), "--json"]
        + ["--model", str(files["model"]), "--published-from", "network"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)
    windows, summary = lines[:-1], lines[-1]
    assert len(windows) == 21
    for line in windows:
        assert "t_s" in line and "mass_kg" in line and "summary" not in line
    # windows end 1 s apart; the third distinct one (4 s apart: at 0, 4, 8 s) converges
    assert [w["mass_kg"] is None for w in windows] == [True] * 8 + [False] * 13
    assert windows[-1]["state"] == "converged"
    frames = len(files["log"].read_text().splitlines())
    assert summary["summary"] is True
    assert summary["frames"] == frames
    assert summary["windows_accepted"] == 21 and summary["windows_used"] == 21
    assert isinstance(summary["rejections"], dict)
    assert isinstance(summary["activation_rejections"], dict)
    assert summary["mass_kg"] == windows[-1]["mass_kg"]
    assert summary["reason"].startswith("estimate converged")


def test_every_format_replays_the_same(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    _, log_out, _ = replay(capsys, str(files["log"]), "--json", "--model", str(files["model"]))
    _, blf_out, _ = replay(capsys, str(files["blf"]), "--json", "--model", str(files["model"]))
    log_lines, blf_lines = json_lines(log_out), json_lines(blf_out)
    assert log_lines[:-1] == blf_lines[:-1]
    assert (log_lines[-1]["format"], blf_lines[-1]["format"]) == ("candump-l", ".blf")
    assert log_lines[-1]["mass_kg"] == blf_lines[-1]["mass_kg"]


def test_text_report(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = replay(
        capsys, str(files["log"]), "--model", str(files["model"]), "--published-from", "network"
    )
    assert code == 0
    lines = out.splitlines()
    assert sum(" window " in line for line in lines) == 21
    assert "windows: 21 accepted, 21 used" in out
    assert lines[-1].startswith("estimate converged")
    frames = len(files["log"].read_text().splitlines())
    assert re.fullmatch(rf"replayed {frames} frames in [0-9.]+ s \([0-9,]+ frames/s\)\n", err)


@pytest.mark.parametrize("name", REAL_LOGS)
def test_real_captures_explain_why_there_is_no_estimate(
    name: str, files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    path = REAL / name
    if not path.exists():
        pytest.skip("real capture not available")
    code, out, _ = replay(capsys, str(path), "--json", "--model", str(files["model"]))
    assert code == 0
    summary = json_lines(out)[-1]
    assert summary["summary"] is True and summary["mass_kg"] is None
    assert summary["frames"] > 1000 and summary["windows_accepted"] == 0
    top = max(summary["rejections"], key=summary["rejections"].get)
    assert summary["reason"].startswith("no estimate: no 10 s window passed the gate")
    assert top in summary["reason"]


def test_real_capture_options_reach_the_pipeline(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Without VDC2 and EC1 (the 401 s capture), acceleration from wheel speed and a given
    reference torque take the gate to its next reason: the gear fields (raw 0)."""
    path = REAL / "css-j1939-stationary-401s.log"
    if not path.exists():
        pytest.skip("real capture not available")
    vdc2 = load_model(str(tiny_model(tmp_path / "vdc2.npz")))
    wheel = tmp_path / "wheel.npz"
    save_model(str(wheel), vdc2.weights, {**vdc2.metadata, **WHEEL.spec()})
    args = [str(path), "--json", "--model", str(wheel), "--accel-source", "wheel"]
    code, out, _ = replay(capsys, *args, "--reference-torque-nm", "2000")
    assert code == 0
    summary = json_lines(out)[-1]
    assert summary["reference_torque_source"] == "config"
    # The reason names the three commonest rejections with their shares of all rejected samples.
    rejections = summary["rejections"]
    total = sum(rejections.values())
    top = sorted(rejections, key=lambda k: (-rejections[k], k))[:3]
    shares = [100 * rejections[k] / total for k in top]
    shown = [
        f"{k} {'<1' if share < 0.5 else round(share)} %"
        for k, share in zip(top, shares, strict=True)
    ]
    assert top[0] == "not_top_gear" and shares[0] > 90
    assert summary["reason"].endswith("; samples refused for " + ", ".join(shown))
    code, out, _ = replay(capsys, str(path), "--json", "--model", str(wheel))
    assert code == 0 and json_lines(out)[-1]["summary"]  # settings follow the model by default
    args = [
        str(path),
        "--model",
        str(wheel),
        "--accel-source",
        "vdc2",
    ]  # vdc2 pipeline, wheel model
    code, _, err = replay(capsys, *args)
    assert code == 65 and "gate" in err and len(err.strip().splitlines()) == 1


def test_errors_are_one_line(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, _, err = replay(capsys, str(files["log"]), "--model", str(tmp_path / "none.npz"))
    assert code == 65 and err.startswith("error: model") and "no such file" in err
    assert len(err.strip().splitlines()) == 1
    (tmp_path / "x.pcap").write_bytes(b"\xd4\xc3\xb2\xa1" + bytes(20))  # a pcap, not a CAN log
    code, _, err = replay(capsys, str(tmp_path / "x.pcap"), "--model", str(files["model"]))
    assert code == 65 and "expected a CAN log" in err
    code, _, err = replay(capsys, str(files["log"]), "--send", "--model", str(files["model"]))
    assert code == 64 and "-i INTERFACE" in err


def test_default_model_is_the_shipped_n4(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert importlib.resources.files("vlsd").joinpath("models", "N4.npz").is_file()
    code, out, _ = replay(capsys, str(files["log"]), "--json")  # the contract: no --model
    summary = json_lines(out)[-1]
    assert code == 0 and summary["summary"] is True and summary["windows_accepted"] == 21


def test_the_daemons_aggregation_section_applies_and_flags_go_over_it(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Replayed with the daemon's configuration, a log publishes what the daemon would: its
    activation rule and publishing rule apply; --published-from and --max-grade-pct win."""
    config = tmp_path / "vlsd.yaml"
    config.write_text("aggregation:\n  published_from: network\n")
    log = str(files["log"])
    summary = json_lines(replay(capsys, log, "--json", "--config", str(config))[1])[-1]
    assert summary["state"] == "converged" and summary["reason"].endswith("by the network")
    default = json_lines(replay(capsys, log, "--json")[1])[-1]
    assert "by the network" not in default["reason"]  # this drive: the fused rule's own
    over = [log, "--json", "--config", str(config), "--published-from", "fit"]
    flag = json_lines(replay(capsys, *over)[1])[-1]
    assert "by the network" not in flag["reason"]
    config.write_text(
        "aggregation:\n  published_from: network\n  activation:\n    min_mean_pedal_pct: 100\n"
    )
    refused = json_lines(replay(capsys, log, "--json", "--config", str(config))[1])[-1]
    assert refused["windows_used"] == 0 and refused["activation_rejections"] == {"pedal_low": 21}
    config.write_text("aggregation:\n  activation:\n    max_grade_pct: 0.5\n")
    code, _, err = replay(capsys, log, "--config", str(config), "--max-grade-pct", "-1")
    assert code == 64 and "max_grade_pct" in err and len(err.strip().splitlines()) == 1


def test_the_daemons_model_profile_and_grade_model_apply_and_flags_go_over_them(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """`--config` names the model the daemon would load (and its grade model, its truck
    profile, its calibration): the log is replayed with them, each flag over the file's."""
    log, tiny = str(files["log"]), str(files["model"])

    def masses(*args: str) -> list[float]:
        code, out, err = replay(capsys, log, "--json", *args)
        assert code == 0, err
        return [w["window_mass_kg"] for w in json_lines(out)[:-1]]

    config = tmp_path / "vlsd.yaml"
    config.write_text(f"model: {tiny}\n")
    shipped, explicit = masses(), masses("--model", tiny)
    assert explicit != shipped
    assert masses("--config", str(config)) == explicit  # the config's model
    assert masses("--config", str(config), "--model", "N4") == shipped  # the flag over it
    # the grade model and the calibration named in the file are the ones read
    cal = tmp_path / "truck.cal.yaml"  # fitted for another N4: refused when applied
    save_calibration(cal, Calibration(torque_gain=0.95, model={"name": "N4.npz", "digest": "0"}))
    for text, named in (
        (f"grade_model: {tmp_path / 'absent.npz'}\n", "absent.npz"),
        (f"truck:\n  calibration: {cal}\n", "expected a calibration fitted for model N4.npz"),
    ):
        config.write_text(text)
        code, _, err = replay(capsys, log, "--config", str(config))
        assert code == 65 and named in err and len(err.strip().splitlines()) == 1, err
    # a calibration the daemon is still to write (calibrate_when_empty): none yet
    missing = tmp_path / "to-be-written.cal.yaml"
    config.write_text(f"truck:\n  calibration: {missing}\n  calibrate_when_empty: true\n")
    assert masses("--config", str(config)) == shipped
    # the truck profile: its own shipped model
    config.write_text("truck:\n  profile: class5-tractor\n")
    tractor = masses("--truck", "class5-tractor")
    assert tractor != shipped and masses("--config", str(config)) == tractor
    assert masses("--config", str(config), "--truck", "class2-rigid") == shipped


def test_default_model_missing_says_what_to_do(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import vlsd.models

    monkeypatch.setattr(vlsd.models, "DEFAULT", "absent")
    code, _, err = replay(capsys, str(files["log"]))
    assert code == 65 and "absent.npz" in err and "--model" in err


def test_plot_with_truth(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    png = tmp_path / "replay.png"
    code, _, _ = replay(
        capsys, str(files["log"]), "--json", "--model", str(files["model"]), "--plot", str(png)
    )
    assert code == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


def test_send_plays_the_log_onto_a_bus(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    lines = files["log"].read_text().splitlines()[:400]  # about 0.25 s of traffic
    short = tmp_path / "short.log"
    short.write_text("\n".join(lines) + "\n")
    channel = f"vlsd-replay-test-{id(tmp_path)}"
    with can.Bus(interface="virtual", channel=channel, ignore_config=True) as listener:
        code, out, _ = replay(
            capsys,
            str(short),
            "--json",
            "--model",
            str(files["model"]),
            "--send",
            "-i",
            "virtual",
            "-c",
            channel,
        )
        got = []
        while (msg := listener.recv(timeout=0.2)) is not None:
            got.append(msg)
    assert code == 0
    assert json_lines(out)[-1]["frames"] == 400
    assert len(got) == 400
    first = lines[0].split()[2]
    assert f"{got[0].arbitration_id:08X}#{bytes(got[0].data).hex().upper()}" == first
