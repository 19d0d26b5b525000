"""The model file and the numpy runtime: shapes, equality with torch, refusal of bad files."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from numpy.lib import format as npy_format

from vlsd.errors import DataError, VlsdError
from vlsd.model import (
    FORMAT_VERSION,
    LstmModel,
    load_model,
    parameter_count,
    read_metadata,
    save_model,
    weight_shapes,
)
from vlsd.train.net import MassNet, to_numpy_weights, trainable_parameter_count

FEATURES = ["speed_mps", "accel_mps2", "engine_speed_rpm", "engine_torque_nm", "pedal_pct"]
UNITS = ["m/s", "m/s^2", "rpm", "N*m", "%"]


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Tiny torch calls run faster on one thread, far faster on a busy machine."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def make_metadata(
    window_len: int = 100, hidden_sizes: list[int] | None = None, n_features: int = 5
) -> dict[str, Any]:
    rng = np.random.default_rng(7)
    low = rng.normal(0.0, 10.0, n_features)
    return {
        "architecture": {
            "kind": "lstm",
            "n_features": n_features,
            "hidden_sizes": hidden_sizes or [16, 16],
        },
        "features": FEATURES[:n_features] + [f"f{i}" for i in range(5, n_features)],
        "feature_units": UNITS[:n_features] + ["1"] * max(0, n_features - 5),
        "normalisation": {
            "kind": "minmax",
            "feature_min": low.tolist(),
            "feature_max": (low + rng.uniform(1.0, 50.0, n_features)).tolist(),
            "target_min_kg": 6800.0,
            "target_max_kg": 10800.0,
        },
        "sample_rate_hz": 10.0,
        "window_len": window_len,
        "gate": {"min_speed_mps": 16.7, "gear": 6},
        "mass_range_kg": [6800.0, 10800.0],
        "truck": {"name": "test"},
    }


def random_weights(
    n_features: int = 5, hidden_sizes: list[int] | None = None, seed: int = 0
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = weight_shapes(n_features, hidden_sizes or [16, 16])
    return {
        name: rng.uniform(-0.5, 0.5, shape).astype(np.float32) for name, shape in shapes.items()
    }


def test_shapes_and_parameter_count() -> None:
    shapes = weight_shapes(5, [16, 16])
    assert shapes["lstm1.weight_ih"] == (64, 5)
    assert shapes["lstm1.weight_hh"] == (64, 16)
    assert shapes["lstm2.weight_ih"] == (64, 16)
    assert shapes["head.weight"] == (1, 16)
    # 4*16*(5+16+1) + 4*16*(16+16+1) + 16 + 1: the paper's "more than 3000 parameters"
    assert parameter_count(5, [16, 16]) == 3537
    net = MassNet(5, (16, 16), dropout=0.5)
    assert trainable_parameter_count(net) == 3537 + 2 * 64  # torch keeps two bias vectors
    model = LstmModel(random_weights(), make_metadata())
    assert model.parameter_count == 3537


@pytest.mark.parametrize(
    ("hidden_sizes", "window_len", "n"),
    [([16, 16], 1, 1), ([16, 16], 7, 3), ([16, 16], 100, 17), ([8], 13, 2), ([4, 6, 5], 9, 4)],
)
def test_numpy_equals_torch(hidden_sizes: list[int], window_len: int, n: int) -> None:
    torch.manual_seed(window_len + n)
    net = MassNet(5, tuple(hidden_sizes), dropout=0.5).eval()
    with torch.no_grad():  # larger than the default init, so the gates leave their linear range
        for param in net.parameters():
            param.uniform_(-0.6, 0.6)
    meta = make_metadata(window_len, hidden_sizes)
    model = LstmModel(to_numpy_weights(net), meta)
    norm = meta["normalisation"]
    low, high = np.array(norm["feature_min"]), np.array(norm["feature_max"])
    rng = np.random.default_rng(n)
    x = rng.uniform(low - 0.2 * (high - low), high + 0.2 * (high - low), (n, window_len, 5))

    mass_kg = model.predict(x)
    with torch.no_grad():
        y_norm = net(torch.from_numpy(((x - low) / (high - low)).astype(np.float32))).numpy()
    span_kg = norm["target_max_kg"] - norm["target_min_kg"]
    expected_kg = norm["target_min_kg"] + y_norm.astype(np.float64) * span_kg
    assert mass_kg.shape == (n,)
    assert np.max(np.abs(mass_kg - expected_kg)) / span_kg < 1e-5
    assert np.ptp(mass_kg) > 1.0 or n == 1  # the windows are told apart: the test can fail
    assert model.predict_one(x[0]) == pytest.approx(mass_kg[0], abs=1e-9)


def test_a_window_alone_and_in_a_batch_agree() -> None:
    """The shipped model's gates run in float32 from a float64 product: each window's mass is the
    same alone and among others, in batches of every size the bulk path makes (the streaming and
    bulk replays publish equal masses, rounded to 0.1 kg), and within float32's rounding of the
    float64 arithmetic."""
    from vlsd import models

    model = load_model(str(models.shipped()))
    rng = np.random.default_rng(4)
    low, high = model.feature_min, model.feature_max
    x = rng.uniform(low, high, (70, model.window_len, model.n_features))
    alone = np.array([model.predict_one(w) for w in x])
    for size in (2, 3, 16, 64, 70):
        batched = np.concatenate([model.predict(x[k : k + size]) for k in range(0, 70, size)])
        assert np.max(np.abs(batched - alone)) < 1e-6, size
    # the same recurrence in float64 throughout, written out plainly
    ref = _float64_masses(model, x)
    assert np.max(np.abs(alone - ref)) < 0.05  # kg (measured 0.0023): float32 over 100 steps
    assert np.ptp(alone) > 100.0  # the windows are told apart: the test can fail


def _float64_masses(model: LstmModel, x: np.ndarray) -> np.ndarray:
    """The seed paper's cell layer by layer in float64 (no fusing, no folding)."""
    w = model.weights
    span = np.where(model.feature_max > model.feature_min, model.feature_max - model.feature_min, 1)
    seq = (x - model.feature_min) / span
    for layer, hidden in enumerate(model.hidden_sizes, start=1):
        w_ih, w_hh, b = (w[f"lstm{layer}.{k}"] for k in ("weight_ih", "weight_hh", "bias"))
        h = np.zeros((len(x), hidden))
        c = np.zeros((len(x), hidden))
        out = []
        for t in range(seq.shape[1]):
            z = seq[:, t] @ w_ih.T + h @ w_hh.T + b
            i, f, g, o = np.split(z, 4, axis=1)
            c = c / (1 + np.exp(-f)) + np.tanh(g) / (1 + np.exp(-i))
            h = np.tanh(c) / (1 + np.exp(-o))
            out.append(h)
        seq = np.stack(out, axis=1)
    y = seq[:, -1] @ w["head.weight"][0] + w["head.bias"][0]
    return model.target_min_kg + y * (model.target_max_kg - model.target_min_kg)


def test_saturated_gates_equal_torch_without_overflow_warnings() -> None:
    """Weights so large that the gates' pre-activations pass +-709, where exp(-z) overflows: the
    sigmoids must come out 0 or 1 as torch's do, with no warning leaking out of the runtime."""
    torch.manual_seed(3)
    net = MassNet(5, (16, 16), dropout=0.5).eval()
    with torch.no_grad():
        for param in net.parameters():
            param.uniform_(-300.0, 300.0)
        net.head.weight.uniform_(-0.05, 0.05)  # keep the output inside the target range
    meta = make_metadata(20, [16, 16])
    model = LstmModel(to_numpy_weights(net), meta)
    norm = meta["normalisation"]
    low, high = np.array(norm["feature_min"]), np.array(norm["feature_max"])
    x = np.random.default_rng(3).uniform(low, high, (6, 20, 5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mass_kg = model.predict(x)
    with torch.no_grad():
        y_norm = net(torch.from_numpy(((x - low) / (high - low)).astype(np.float32))).numpy()
    span_kg = norm["target_max_kg"] - norm["target_min_kg"]
    expected_kg = norm["target_min_kg"] + y_norm.astype(np.float64) * span_kg
    assert np.all(np.isfinite(mass_kg))
    assert np.max(np.abs(mass_kg - expected_kg)) / span_kg < 1e-5


def test_predict_refuses_bad_windows() -> None:
    model = LstmModel(random_weights(), make_metadata(window_len=10))
    with pytest.raises(ValueError, match=r"Expected windows of shape \(N, 10, 5\), but got"):
        model.predict(np.zeros((2, 11, 5)))
    with pytest.raises(ValueError, match="Expected windows"):
        model.predict(np.zeros((10, 5)))
    bad = np.zeros((1, 10, 5))
    bad[0, 3, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        model.predict(bad)


def test_round_trip(tmp_path: Path) -> None:
    path = str(tmp_path / "N4.npz")
    weights, meta = random_weights(), make_metadata(window_len=20)
    save_model(path, weights, meta)
    assert sorted(os.listdir(tmp_path)) == ["N4.npz"]  # no temp file left behind
    assert os.stat(path).st_mode & 0o777 == 0o644
    with np.load(path, allow_pickle=False) as raw:  # plain arrays only
        assert "__metadata__" in raw.files
    model = load_model(path, expect={"features": FEATURES, "window_len": 20, "sample_rate_hz": 10})
    assert model.metadata["format_version"] == FORMAT_VERSION
    assert model.metadata["gate"] == meta["gate"]
    for name, array in weights.items():
        assert np.array_equal(model.weights[name], array)
    x = np.random.default_rng(1).normal(size=(3, 20, 5)) * 10
    np.testing.assert_array_equal(model.predict(x), LstmModel(weights, meta).predict(x))
    assert read_metadata(path)["truck"] == {"name": "test"}


def test_mismatch_refused_with_one_line(tmp_path: Path) -> None:
    path = str(tmp_path / "m.npz")
    save_model(path, random_weights(), make_metadata(window_len=100))
    with pytest.raises(DataError) as info:
        load_model(path, expect={"sample_rate_hz": 10, "window_len": 50})
    message = str(info.value)
    assert "\n" not in message
    assert path in message and "window_len" in message and "100" in message and "50" in message
    with pytest.raises(DataError, match="gate"):
        load_model(path, expect={"gate": {"min_speed_mps": 16.7, "gear": 5}})
    with pytest.raises(DataError, match="no 'dataset_sha256'"):
        load_model(path, expect={"dataset_sha256": "abc"})
    assert info.value.exit_code == 65


def write_raw(path: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    text = json.dumps(meta).encode()
    np.savez(path, allow_pickle=True, __metadata__=np.frombuffer(text, dtype=np.uint8), **arrays)


def good_meta() -> dict[str, Any]:
    return {**make_metadata(window_len=10), "format": "vlsd-lstm", "format_version": FORMAT_VERSION}


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("missing", "no such file"),
        ("truncated", "not a vlsd model file"),
        ("garbage", "not a vlsd model file"),
        ("npy", "not a vlsd model file .expected an .npz archive, but got a bare array"),
        ("directory", "is a directory"),
        ("huge_shape", r"head.bias: expected 8 data bytes for its declared shape \(10000000000,\)"),
        ("zip_bomb", "expected at most 4194304 bytes uncompressed"),
        ("big_file", "expected at most 4194304 bytes, but got 104857600"),
        ("odd_member", "unexpected archive member '../evil.npy'"),
        ("version", "format_version 1, but the file has 2"),
        ("no_features", "'features', but it is missing"),
        ("missing_weight", "'lstm2.bias', but it is missing"),
        ("wrong_shape", r"'lstm1.weight_hh' of shape \(64, 16\), but got \(64, 15\)"),
        ("pickle", "head.bias: expected a numeric dtype, but got object"),
        ("bad_json", "not valid JSON"),
    ],
)
def test_bad_files_refused(tmp_path: Path, damage: str, message: str) -> None:
    path = str(tmp_path / "bad.npz")
    weights, meta = random_weights(), good_meta()
    if damage == "truncated":
        save_model(path, weights, meta)
        data = Path(path).read_bytes()
        Path(path).write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        Path(path).write_bytes(os.urandom(2000))
    elif damage == "directory":
        os.mkdir(path)
    elif damage == "huge_shape":  # a header declaring 40 GB over 8 bytes of data
        header = io.BytesIO()
        npy_format.write_array_header_1_0(
            header, {"descr": "<f4", "fortran_order": False, "shape": (10**10,)}
        )
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("head.bias.npy", header.getvalue() + bytes(8))
    elif damage == "zip_bomb":  # 5 MB of zeros deflate to about 5 kB
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("head.bias.npy", bytes(5 * 1024 * 1024))
    elif damage == "big_file":  # sparse: no disk written
        with open(path, "wb") as out:
            out.write(b"PK\x03\x04")
            out.truncate(100 * 1024 * 1024)
    elif damage == "odd_member":
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("../evil.npy", b"")
    elif damage == "npy":
        with open(path, "wb") as out:
            np.save(out, np.zeros(3))
    elif damage == "version":
        write_raw(path, weights, {**meta, "format_version": 2})
    elif damage == "no_features":
        write_raw(path, weights, {k: v for k, v in meta.items() if k != "features"})
    elif damage == "missing_weight":
        write_raw(path, {k: v for k, v in weights.items() if k != "lstm2.bias"}, meta)
    elif damage == "wrong_shape":
        write_raw(path, {**weights, "lstm1.weight_hh": np.zeros((64, 15), np.float32)}, meta)
    elif damage == "pickle":  # an object array needs pickle to load: must be refused
        write_raw(path, {**weights, "head.bias": np.array([{"x": 1}], dtype=object)}, meta)
    elif damage == "bad_json":
        np.savez(
            path,
            allow_pickle=True,
            __metadata__=np.frombuffer(b"{not json", dtype=np.uint8),
            **weights,
        )
    with pytest.raises(DataError, match=message) as info:
        load_model(path)
    assert "\n" not in str(info.value) and path in str(info.value)
    assert "allow_pickle" not in str(info.value)


def test_save_refuses_bad_input_and_writes_nothing(tmp_path: Path) -> None:
    path = str(tmp_path / "x.npz")
    bad = {**random_weights(), "head.weight": np.zeros((1, 15), np.float32)}
    with pytest.raises(ValueError, match="head.weight"):
        save_model(path, bad, make_metadata())
    with pytest.raises(ValueError, match="JSON"):
        save_model(path, random_weights(), {**make_metadata(), "truck": object()})
    assert not os.listdir(tmp_path)
    with pytest.raises(VlsdError, match="does not exist"):
        save_model(str(tmp_path / "no" / "x.npz"), random_weights(), make_metadata())


def test_runtime_does_not_import_torch() -> None:
    code = "import sys, vlsd.model; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
