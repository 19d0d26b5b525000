"""An ensemble as one model file (vlsd.model.ensemble, `vlsd ensemble`): its mass is the mean of
its members' masses, on raw windows and through `vlsd replay`; members that would read other
windows are refused in one line."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import TOP_GEAR_NORMALISATION, write_tiny_model

from vlsd.cli import main
from vlsd.model import LstmModel, load_model, save_model, weight_shapes
from vlsd.model.ensemble import merge
from vlsd.pipeline import PipelineConfig
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import write_log
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

BASE = load_model(str(write_tiny_model(Path(tempfile.mkdtemp()) / "base.npz")))


def member(seed: int, hidden: tuple[int, ...], shift: float, **overrides: Any) -> LstmModel:
    """Random weights of `hidden` cells; the normalisation's ranges moved by `shift` of their
    span (each member scaled its own way, as networks trained on other datasets are)."""
    rng = np.random.default_rng(seed)
    n = BASE.n_features
    weights = {
        name: rng.uniform(-0.5, 0.5, shape).astype(np.float32)
        for name, shape in weight_shapes(n, list(hidden)).items()
    }
    norm = dict(BASE.metadata["normalisation"])
    span = np.subtract(norm["feature_max"], norm["feature_min"])
    norm["feature_min"] = list(np.add(norm["feature_min"], shift * span))
    norm["feature_max"] = list(np.add(norm["feature_max"], 2 * shift * span))
    norm["target_min_kg"] += 1000 * shift
    norm["target_max_kg"] += 3000 * shift
    metadata = {
        **BASE.metadata,
        "architecture": {**BASE.metadata["architecture"], "hidden_sizes": list(hidden)},
        "normalisation": norm,
        "training": {"seed": seed, "best_epoch": 3, "best_val_rmse_kg": 100.0 + seed, "wall_s": 2},
        **overrides,
    }
    return LstmModel(weights, metadata)


def windows(n: int, seed: int = 0) -> np.ndarray:
    lo, hi = BASE.feature_min, BASE.feature_max
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, BASE.window_len, len(lo)))


@pytest.mark.parametrize(
    "shapes",
    [[(8,), (8,)], [(8, 6), (5, 7), (4, 4)], [(16, 16), (16, 16), (16, 16), (16, 16)]],
)
def test_the_merged_network_gives_the_mean_of_its_members(
    shapes: list[tuple[int, ...]], tmp_path: Path
) -> None:
    models = [member(i, s, shift=0.1 * i) for i, s in enumerate(shapes)]
    weights, metadata = merge(models, names=[f"m{i}" for i in range(len(models))])
    assert metadata["architecture"]["hidden_sizes"] == [
        sum(s[layer] for s in shapes) for layer in range(len(shapes[0]))
    ]
    save_model(str(tmp_path / "e.npz"), weights, metadata)
    merged = load_model(str(tmp_path / "e.npz"))
    x = windows(40)
    each = np.array([m.predict(x) for m in models])
    assert np.ptp(each, axis=0).min() > 1.0  # the members disagree: the mean is not any one
    np.testing.assert_allclose(merged.predict(x), each.mean(axis=0), rtol=0, atol=1e-6)
    one = merged.predict_one(x[7])  # one window alone, as the daemon runs it
    assert one == pytest.approx(each[:, 7].mean(), abs=1e-6)
    told = merged.metadata["ensemble"]["members"]
    assert [m["file"] for m in told] == [f"m{i}" for i in range(len(models))]
    assert [m["seed"] for m in told] == list(range(len(models)))
    assert merged.metadata["training"] == {"members": len(models), "wall_s": 2 * len(models)}


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"window_len": 50}, "window_len"),
        ({"mass_range_kg": [6800.0, 9800.0]}, "mass_range_kg"),
        ({"truck_profile": {"name": "class5-tractor", "digest": "0"}}, "truck_profile"),
    ],
)
def test_members_that_read_other_windows_are_refused(overrides: dict[str, Any], key: str) -> None:
    good = member(0, (8,), 0.0)
    other = member(1, (8,), 0.0, **overrides)
    with pytest.raises(ValueError, match=f"share '{key}'"):
        merge([good, other])
    with pytest.raises(ValueError, match="at least two"):
        merge([good])
    with pytest.raises(ValueError, match="2 layers in every network"):
        merge([member(0, (8, 8), 0.0), member(1, (8,), 0.0)])


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 31 s drive in top gear (21 windows) and two random networks of other sizes."""
    folder = tmp_path_factory.mktemp("ensemble")
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3), Manoeuvre(62.0, 0.7, 0.7, 1.0, 30.0))
    write_log(folder / "drive.log", list(run.frames()))
    out = {"log": folder / "drive.log"}
    for name, hidden in (("a", (8,)), ("b", (12,))):
        out[name] = write_tiny_model(
            folder / f"{name}.npz", PipelineConfig(), hidden, normalisation=TOP_GEAR_NORMALISATION
        )
    return out


def window_masses(capsys: pytest.CaptureFixture[str], log: Path, model: Path) -> list[float]:
    assert main(["replay", str(log), "--json", "--model", str(model)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    return [w["window_mass_kg"] for w in lines[:-1]]


def test_vlsd_ensemble_writes_a_model_that_replays_as_the_mean_of_its_members(
    drive: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "ab.npz"
    assert main(["ensemble", str(drive["a"]), str(drive["b"]), "-o", str(out)]) == 0
    assert "2 networks as one of 20 cells" in capsys.readouterr().err
    a, b = (window_masses(capsys, drive["log"], drive[k]) for k in ("a", "b"))
    both = window_masses(capsys, drive["log"], out)
    assert len(both) == len(a) == 21 and a != b
    # the replay gives masses to 0.1 kg: the mean of two rounded values is within 0.1 of it
    np.testing.assert_allclose(both, (np.array(a) + np.array(b)) / 2, rtol=0, atol=0.1 + 1e-9)
    assert np.ptp(np.subtract(a, b)) > 1.0  # the members disagree window by window
    assert load_model(str(out)).metadata["command"].startswith("vlsd ensemble ")


def test_a_bad_ensemble_is_refused_in_one_line(
    drive: dict[str, Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "x.npz"
    assert main(["ensemble", str(drive["a"]), "-o", str(out)]) == 64
    assert "expected at least two models" in capsys.readouterr().err
    assert main(["ensemble", "N3", "N4", "-o", str(out)]) == 65  # the shipped files
    err = capsys.readouterr().err
    assert "share 'mass_range_kg'" in err and len(err.strip().splitlines()) == 1
    assert main(["ensemble", str(drive["a"]), str(tmp_path / "absent.npz"), "-o", str(out)]) == 65
    assert "no such file" in capsys.readouterr().err
    assert not out.exists()  # nothing written
