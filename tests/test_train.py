"""Training: it learns on a tiny SYNTHETIC set, keeps the best epoch, and is seeded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlsd.model import load_model
from vlsd.train import TrainConfig, TrainResult, toy, train

WINDOW_LEN = 20  # 2 s at 10 Hz: enough to see the truck respond, short enough to train in seconds


@pytest.fixture(scope="module")
def tiny_set() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    x_train, y_train = toy.make_windows(320, window_len=WINDOW_LEN, seed=11)
    x_val, y_val = toy.make_windows(64, window_len=WINDOW_LEN, seed=12)
    return x_train, y_train, x_val, y_val


@pytest.fixture(scope="module")
def trained(tiny_set: tuple[np.ndarray, ...]) -> TrainResult:
    x_train, y_train, x_val, y_val = tiny_set
    config = TrainConfig(epochs=40, batch_size=16, dropout=0.0, seed=3)
    return train(
        x_train, y_train, x_val, y_val, config, toy.toy_metadata(WINDOW_LEN), progress=False
    )


def test_learns_light_from_heavy(trained: TrainResult, tiny_set: tuple[np.ndarray, ...]) -> None:
    result = trained
    val = result.history["val_loss"]
    assert min(val) < 0.6 * val[0]  # the loss falls
    assert result.history["train_loss"][-1] < result.history["train_loss"][0]
    # The same manoeuvres driven light and heavy: the heavy truck must come out heavier.
    light_kg, heavy_kg = 7000.0, 10600.0
    masses = np.array([light_kg] * 40 + [heavy_kg] * 40)
    x, _ = toy.make_windows(80, window_len=WINDOW_LEN, seed=99, masses_kg=masses)
    predicted = result.model().predict(x)
    assert np.median(predicted[40:]) - np.median(predicted[:40]) > 2000.0


def test_best_validation_weights_are_kept(
    trained: TrainResult, tiny_set: tuple[np.ndarray, ...], tmp_path: Path
) -> None:
    result = trained
    _, y_train, x_val, y_val = tiny_set
    val = result.history["val_loss"]
    assert len(val) == len(result.history["train_loss"]) == 40  # one entry per epoch, no patience
    assert result.best_epoch == int(np.argmin(val)) + 1
    meta = result.metadata
    assert meta["normalisation"]["target_min_kg"] == y_train.min()
    assert meta["training"]["best_epoch"] == result.best_epoch
    assert meta["training"]["seed"] == 3
    path = str(tmp_path / "tiny.npz")
    result.save(path)
    model = load_model(path, expect={"features": toy.FEATURES, "window_len": WINDOW_LEN})
    # The saved model reproduces the best epoch's validation loss through the numpy runtime.
    span_kg = y_train.max() - y_train.min()
    rmse = np.sqrt(np.mean((model.predict(x_val) - y_val) ** 2)) / span_kg
    assert rmse == pytest.approx(min(val), rel=1e-4)


def test_seeded_runs_are_identical(tiny_set: tuple[np.ndarray, ...]) -> None:
    x_train, y_train, x_val, y_val = (a[:64] for a in tiny_set)
    x_train, x_val = x_train[:, :10], x_val[:, :10]
    meta = toy.toy_metadata(window_len=10)

    def run(seed: int) -> TrainResult:
        config = TrainConfig(epochs=2, batch_size=16, seed=seed)
        return train(x_train, y_train, x_val, y_val, config, meta, progress=False)

    first, second, other = run(0), run(0), run(1)
    assert first.history["val_loss"] == second.history["val_loss"]
    for name, array in first.weights.items():
        assert np.array_equal(array, second.weights[name])
    assert not np.array_equal(first.weights["lstm1.weight_ih"], other.weights["lstm1.weight_ih"])


def test_patience_stops_early(tiny_set: tuple[np.ndarray, ...]) -> None:
    x_train, y_train, x_val, y_val = (a[:32] for a in tiny_set)
    config = TrainConfig(epochs=50, batch_size=16, lr=0.0, patience=2)  # lr 0: never improves
    result = train(
        x_train, y_train, x_val, y_val, config, toy.toy_metadata(WINDOW_LEN), progress=False
    )
    assert len(result.history["val_loss"]) == 3
    assert result.metadata["training"]["epochs_run"] == 3


def test_bad_inputs_refused(tiny_set: tuple[np.ndarray, ...]) -> None:
    x_train, y_train, x_val, y_val = tiny_set
    config = TrainConfig(epochs=1, batch_size=16)
    with pytest.raises(ValueError, match=r"Expected x_train of shape \(N, 100, 5\)"):
        train(x_train, y_train, x_val, y_val, config, toy.toy_metadata(100), progress=False)
    meta = toy.toy_metadata(WINDOW_LEN)
    with pytest.raises(ValueError, match="y_val"):
        train(x_train, y_train, x_val, y_val[:-1], config, meta, progress=False)
    del meta["sample_rate_hz"]
    with pytest.raises(ValueError, match="missing"):
        train(x_train, y_train, x_val, y_val, config, meta, progress=False)


def test_lr_drop_schedule(tiny_set: tuple[np.ndarray, ...]) -> None:
    x_train, y_train, x_val, y_val = (a[:32] for a in tiny_set)
    meta = toy.toy_metadata(WINDOW_LEN)
    config = TrainConfig(epochs=3, batch_size=16, dropout=0.0, lr_drop_every=1, lr_drop_factor=0.0)
    val = train(x_train, y_train, x_val, y_val, config, meta, progress=False).history["val_loss"]
    assert val[0] == val[1] == val[2]  # lr 0 from epoch 2 on: the weights of epoch 1 stay
    config = TrainConfig(epochs=3, batch_size=16, dropout=0.0, lr_drop_every=2, lr_drop_factor=0.0)
    val = train(x_train, y_train, x_val, y_val, config, meta, progress=False).history["val_loss"]
    assert val[0] != val[1] == val[2]  # epochs 1-2 learn, epoch 3 does not
