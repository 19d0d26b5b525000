"""`vlsd evaluate`, `vlsd demo` and `vlsd train` end to end through `vlsd.cli.main`, each at the
smallest scale its options allow: checked against the simulated truth, not against their output."""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import numpy as np
import pytest

import vlsd.demo
from vlsd import models
from vlsd.cli import main
from vlsd.model import load_model
from vlsd.pipeline import PipelineConfig
from vlsd.sim.cycle import SpeedTrace, tailored_wltc
from vlsd.sim.scenario import CycleRun

TOLERANCE_PCT = 2.5


def test_evaluate_one_mass_against_its_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The shipped N4 on the tailored WLTC at the curb mass only (a mass step past the 4 t
    range leaves one mass), on the flat road only, without the RLS baseline."""
    args = [str(models.shipped()), "--mass-step-kg", "5000", "--no-rls", "--workers", "1"]
    args += ["--conditions", "flat"]
    args += ["--conditions", "flat"]  # the paper's road (tests/test_evaluate_conditions: others)
    assert main(["evaluate", *args, "-o", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "evaluation.json").read_text())
    truth_kg = 6800.0
    estimates = result["estimates"]["N4"]
    assert sorted(estimates) == [f"6800/T{k}" for k in range(1, 7)]
    for name, row in result["table"]["N4"].items():
        error_pct = 100.0 * (estimates[f"6800/{name}"] - truth_kg) / truth_kg
        assert (row["masses"], row["missing"]) == (1, 0)
        assert row["max_abs_error_pct"] == pytest.approx(abs(error_pct), abs=0.01)
        if name in ("T1", "T2", "T3"):  # the accelerations the gate passes
            assert abs(error_pct) <= TOLERANCE_PCT, name
    # T6 brakes firmly: judged as in the paper, and marked as refused by the daemon's gate
    assert result["gate"] == {"6800/T6": ["braking"]}
    assert result["table"]["N4"]["T6"]["gate_would_refuse"] == 1
    # The daemon's published estimate over the whole cycle, from its first value on
    published = result["conditions"]["flat"]["published"]["N4"]
    assert (published["masses"], published["never"]) == (1, 0)
    assert published["worst_pct"] <= TOLERANCE_PCT
    final_kg = published["runs"]["6800"]["final_kg"]
    assert abs(final_kg - truth_kg) <= TOLERANCE_PCT / 100 * truth_kg
    assert "| N4 |" in capsys.readouterr().out
    assert (tmp_path / "evaluation.md").read_text().count("| N4 |") == 1
    assert (tmp_path / "evaluation.png").stat().st_size > 1000


def test_demo_on_a_minute_of_the_cycle_publishes_the_truth(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The demo's truck drives one minute of the tailored WLTC (1500-1560 s: T1-T3's pulls in
    top gear) instead of all of it, at the default speed factor, onto a virtual bus."""
    cycle = tailored_wltc()
    minute = (cycle.t_s >= 1500.0) & (cycle.t_s <= 1560.0)
    trace = SpeedTrace(cycle.t_s[minute] - 1500.0, cycle.speed_mps[minute])
    monkeypatch.setattr(vlsd.demo, "CycleRun", functools.partial(CycleRun, trace=trace))
    assert main(["demo", "--mass-kg", "9000", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "tailored WLTC (60 s)" in out  # the short drive, not the whole cycle
    final = re.search(r"^final: (\d+) kg for a 9000 kg truck \(([-+][0-9.]+) %\), converged$",
                      out, re.MULTILINE)  # fmt: skip
    assert final, out
    assert abs(int(final[1]) - 9000) <= TOLERANCE_PCT / 100 * 9000


def test_train_a_tiny_grid_and_the_file_reproduces_its_validation_rmse(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """R1 (6.8-7.8 t), every 110th manoeuvre (4 per mass), 2 epochs."""
    pytest.importorskip("torch")
    from vlsd.dataset import DatasetSpec, build

    monkeypatch.setenv("VLSD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "r1.npz"
    args = ["--range-t", "1", "--stride", "110", "--epochs", "2", "--workers", "1"]
    assert main(["train", *args, "--threads", "1", "--no-progress", "-o", str(out)]) == 0
    config = PipelineConfig(accel_source="wheel")  # the command's default
    model = load_model(str(out), expect=config.spec())  # fits the pipeline it was trained behind
    meta = model.metadata
    assert meta["mass_range_kg"] == [6800.0, 7800.0]
    assert meta["training"]["epochs_run"] == 2
    # The same grid again (from the cache the command filled): its validation windows through
    # the saved file give the RMSE the command reported.
    _, _, x_val, y_val = build(DatasetSpec(range_t=1.0, manoeuvre_stride=110), config).split()
    assert meta["dataset"]["windows_val"] == len(y_val) > 0
    rmse_kg = float(np.sqrt(np.mean((model.predict(x_val) - y_val) ** 2)))
    assert rmse_kg == pytest.approx(meta["training"]["best_val_rmse_kg"], rel=1e-3)
