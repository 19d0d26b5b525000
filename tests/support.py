"""Helpers shared by the tests in tests/ and tests/vcan/ (and bench/daemon.py through
tests/vcan/daemon_support.py).

Importable as `support`: pytest's default (prepend) import mode puts tests/ on sys.path for the
test modules here (tests/ has no __init__.py); tests/vcan/daemon_support.py adds it itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlsd.model import save_model, weight_shapes
from vlsd.pipeline import FEATURES, PipelineConfig

#: Min-max ranges wide enough for any drive the simulator makes (speed 0-30 m/s, +-3 m/s^2).
WIDE_NORMALISATION: dict[str, Any] = {
    "kind": "minmax",
    "feature_min": [0.0, -3.0, 0.0, -2000.0, 0.0],
    "feature_max": [30.0, 3.0, 2500.0, 3000.0, 100.0],
    "target_min_kg": 6800.0,
    "target_max_kg": 10800.0,
}

#: Min-max ranges of a drive in top gear on the highway (16-27 m/s, +-1 m/s^2).
TOP_GEAR_NORMALISATION: dict[str, Any] = {
    **WIDE_NORMALISATION,
    "feature_min": [16.0, -1.0, 500.0, -500.0, 0.0],
    "feature_max": [27.0, 1.0, 2200.0, 3000.0, 100.0],
}


def write_tiny_model(
    path: Path,
    config: PipelineConfig | None = None,
    hidden: Sequence[int] = (8,),
    **metadata_overrides: Any,
) -> Path:
    """A random-weight LSTM (seed 0, weights uniform in +-0.3) whose metadata fits `config`'s
    pipeline (default `PipelineConfig()`), for tests where accuracy does not matter.

    `metadata_overrides` replace top-level metadata keys last (e.g. `window_len=50`, or
    `normalisation=TOP_GEAR_NORMALISATION`); the normalisation is `WIDE_NORMALISATION` otherwise.
    """
    hidden_sizes = list(hidden)
    config = config or PipelineConfig()
    n = len(config.features)
    rng = np.random.default_rng(0)
    weights = {
        name: rng.uniform(-0.3, 0.3, shape).astype(np.float32)
        for name, shape in weight_shapes(n, hidden_sizes).items()
    }
    normalisation = WIDE_NORMALISATION
    if n > len(FEATURES):  # the grade input, within +-1 m/s^2
        normalisation = {
            **normalisation,
            "feature_min": [*normalisation["feature_min"], -1.0],
            "feature_max": [*normalisation["feature_max"], 1.0],
        }
    metadata = {
        "architecture": {"kind": "lstm", "n_features": n, "hidden_sizes": hidden_sizes},
        "feature_units": ["m/s", "m/s^2", "rpm", "N*m", "%", "m/s^2"][:n],
        "normalisation": normalisation,
        **config.spec(),
        **metadata_overrides,
    }
    save_model(str(path), weights, metadata)
    return path


def _real_logs() -> Path:
    """shared/real-logs: beside the checkout (as CI lays it out), else the workplace's copy."""
    beside = Path(__file__).resolve().parents[2] / "shared" / "real-logs"
    return beside if beside.is_dir() else Path("/work/shared/real-logs")


#: The real J1939 captures the tests read (never the product).
REAL_LOGS_DIR = _real_logs()
