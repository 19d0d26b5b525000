"""Simulation and training sweeps on Ray (the local engine) give what a serial run gives: the same
dataset arrays, the same weights for the same seed; the sweep writes its networks, its summary
and the network picked on the held-out cycles."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from test_fleet import ray_session  # noqa: F401  (one local Ray for the module)

from vlsd.cli import main
from vlsd.dataset import DatasetSpec, build
from vlsd.fleet.engine import map_tasks
from vlsd.model import load_model
from vlsd.pipeline import FEATURES, PipelineConfig
from vlsd.train import TrainConfig, train
from vlsd.train.sweep import (
    Member,
    heldout_masses,
    heldout_set,
    heldout_trace,
    train_members,
)

SPEC = DatasetSpec(range_t=4, masses=2, manoeuvre_stride=40)  # 2 masses x 11 runs
CONFIG = PipelineConfig(accel_source="wheel")
on_ray = partial(map_tasks, workers=2)


@pytest.fixture(scope="module")
def serial_dataset():  # type: ignore[no-untyped-def]
    return build(SPEC, CONFIG, workers=1, cache=False, progress=False)


def test_dataset_built_on_ray_equals_the_serial_build(ray_session, serial_dataset) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    a = serial_dataset
    b = build(SPEC, CONFIG, cache=False, progress=False, map_runs=on_ray)
    assert a.digest == b.digest and len(a.x) >= 10
    for name in ("x", "y", "run", "validation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.rejections == b.rejections


def test_networks_trained_as_ray_tasks_equal_serial_training(ray_session, serial_dataset) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    metadata = {**CONFIG.spec(), "feature_units": [f.rsplit("_", 1)[-1] for f in FEATURES]}
    base = TrainConfig(epochs=2, batch_size=16, dropout=0.0, threads=1)
    grid = [Member(f"s{s}", TrainConfig(**{**base.__dict__, "seed": s})) for s in (0, 1)]
    on_tasks = train_members(serial_dataset, metadata, grid, on_ray)
    xt, yt, xv, yv = serial_dataset.split()
    for member, result in zip(grid, on_tasks, strict=True):
        here = train(xt, yt, xv, yv, member.config, metadata, progress=False)
        assert here.weights.keys() == result.weights.keys()
        for key, w in here.weights.items():
            np.testing.assert_array_equal(w, result.weights[key])
        assert here.history["val_loss"] == result.history["val_loss"]
    heads = [r.weights["head.weight"] for r in on_tasks]
    assert not np.array_equal(heads[0], heads[1])  # the seeds differ


def test_heldout_cycles_are_seeded_drives_in_the_gates_speeds() -> None:
    trace = heldout_trace(3)
    again = heldout_trace(3)
    np.testing.assert_array_equal(trace.speed_mps, again.speed_mps)
    assert not np.array_equal(trace.speed_mps, heldout_trace(4).speed_mps)
    kmh = trace.speed_mps * 3.6
    assert len(kmh) == 401 and kmh.min() >= 60.0 and kmh.max() <= 90.0
    accel = np.diff(trace.speed_mps)  # 1 Hz
    assert accel.max() > 0.05 and accel.min() < -0.05 and np.abs(accel).max() <= 0.5 + 1e-9
    masses = heldout_masses(SPEC, 4)
    assert masses == [7300.0, 8300.0, 9300.0, 10300.0]  # the middle of each quarter of R4


def test_heldout_windows_of_a_network_reading_the_grade_are_those_where_it_is_known() -> None:
    """Its grade is NaN until the accelerometer's offset is known (5 km): those windows are left
    out, the later ones judged."""
    serial = partial(map_tasks, workers=1)
    x, y = heldout_set(SPEC, CONFIG, 1, serial)
    xg, yg = heldout_set(SPEC, replace(CONFIG, grade_input=True), 1, serial)
    assert np.all(np.isfinite(xg)) and xg.shape[2] == x.shape[2] + 1
    assert 0 < len(xg) < len(x) and set(yg) == set(y)
    np.testing.assert_array_equal(xg[:, :, :-1], x[len(x) - len(xg) :])  # the last ones


def test_a_sweep_on_ray_writes_its_networks_summary_and_pick(
    ray_session,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("VLSD_CACHE", str(tmp_path / "cache"))
    common = ["train", "--range-t", "1", "--stride", "110", "--epochs", "1", "--threads", "1"]
    common += ["--batch-size", "16", "--no-progress"]
    single = tmp_path / "single.npz"
    assert main([*common, "--workers", "1", "-o", str(single)]) == 0
    out = tmp_path / "picked.npz"
    args = ["--seeds", "0,1", "--workers", "2", "--heldout-cycles", "1", "--test-step-kg", "1000"]
    assert main([*common, *args, "-o", str(out), "--sweep-dir", str(tmp_path / "sw")]) == 0
    summary = json.loads((tmp_path / "sw" / "summary.json").read_text())
    names = [r["name"] for r in summary["members"]]
    assert names == ["seed0-h16x16-lr0.0025", "seed1-h16x16-lr0.0025"]
    heldout = {r["name"]: r["heldout"]["rmse_kg"] for r in summary["members"]}
    assert summary["picked"] == min(heldout, key=heldout.__getitem__)
    assert summary["heldout_windows"] > 0
    for row in summary["members"]:  # the test cycle at curb + 0 and + 1,000 kg: reported
        assert list(row["test"]) == ["T1", "T2", "T3", "T4", "T5", "T6"]
        assert row["test_t13_worst_pct"] == max(row["test"][w] for w in ("T1", "T2", "T3"))
    picked = load_model(str(out))
    assert picked.metadata["sweep"]["picked"] == summary["picked"]
    member = load_model(str(tmp_path / "sw" / f"{summary['picked']}.npz"))
    for key, w in member.weights.items():
        np.testing.assert_array_equal(w, picked.weights[key])
    seed0 = load_model(str(tmp_path / "sw" / "seed0-h16x16-lr0.0025.npz"))  # = vlsd train --seed 0
    for key, w in load_model(str(single)).weights.items():
        np.testing.assert_array_equal(w, seed0.weights[key])
    assert "| **" + summary["picked"] in (tmp_path / "sw" / "summary.md").read_text()


def test_a_sweep_picking_the_ensemble_writes_every_member_as_one_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("VLSD_CACHE", str(tmp_path / "cache"))
    argv = ["train", "--range-t", "1", "--stride", "110", "--epochs", "1", "--threads", "1"]
    argv += ["--batch-size", "16", "--no-progress", "--workers", "1", "--seeds", "0,1,2"]
    argv += ["--pick", "ensemble", "--heldout-cycles", "1", "--test-step-kg", "0"]
    assert main([*argv, "-o", str(tmp_path / "e.npz"), "--sweep-dir", str(tmp_path / "sw")]) == 0
    summary = json.loads((tmp_path / "sw" / "summary.json").read_text())
    assert summary["picked"] == summary["picked_by"] == "ensemble"
    rows = {r["name"]: r for r in summary["members"]}
    assert list(rows)[-1] == "ensemble" and len(rows) == 4
    ensemble = load_model(str(tmp_path / "e.npz"))
    assert ensemble.hidden_sizes == [48, 48]
    members = [load_model(str(tmp_path / "sw" / f"{n}.npz")) for n in list(rows)[:3]]
    x = np.stack([m.feature_min + 0.5 * (m.feature_max - m.feature_min) for m in members[:1]])
    x = np.repeat(x[:, None], ensemble.window_len, axis=1)
    mean = np.mean([m.predict(x) for m in members], axis=0)
    np.testing.assert_allclose(ensemble.predict(x), mean, rtol=0, atol=1e-6)
    # its validation RMSE is measured, not any member's
    val = ensemble.metadata["training"]["best_val_rmse_kg"]
    assert rows["ensemble"]["val_rmse_kg"] == round(val, 1)
    assert all(rows[n]["val_rmse_kg"] != rows["ensemble"]["val_rmse_kg"] for n in list(rows)[:3])
    assert rows["ensemble"]["heldout"]["rmse_kg"] > 0
    assert summary["steadiness"]["val_rmse_kg"]["max"] == max(
        rows[n]["val_rmse_kg"] for n in list(rows)[:3]
    )


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seeds", "0,a"], "expected comma-separated integers"),
        (["--hidden", "16x0"], "expected comma-separated layer sizes"),
        (["--seeds", "0,1", "--heldout-cycles", "-1"], "expected a count >= 0"),
    ],
)
def test_a_bad_sweep_is_refused_in_one_line(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--range-t", "1", "--stride", "110", "--epochs", "1", "--no-progress"]
    argv += ["--workers", "1", *extra, "-o", str(tmp_path / "m.npz")]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refuses a bad list
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert code != 0 and message in err and "Traceback" not in err


def test_without_ray_a_sweep_on_workers_is_refused_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    monkeypatch.setenv("VLSD_CACHE", str(tmp_path / "cache"))
    argv = ["train", "--range-t", "1", "--stride", "110", "--epochs", "1", "--no-progress"]
    argv += ["--seeds", "0,1", "--workers", "2", "-o", str(tmp_path / "m.npz")]
    assert main(argv) != 0
    assert "pip install 'vlsd[fleet]'" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()  # nothing simulated
