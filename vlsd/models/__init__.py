"""The shipped models N1-N4 (`vlsd/models/N*.npz`), trained by `scripts/train-models`; the one
place that names the default model (the daemon's, replay's, the demo's)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

NAMES = ("N1", "N2", "N3", "N4")
DEFAULT = "N4"  # the widest load range


def shipped(name: str | None = None) -> Path:
    """The path of a shipped model (None: the default)."""
    return Path(str(resources.files("vlsd.models") / f"{name or DEFAULT}.npz"))


def available() -> dict[str, Path]:
    return {n: p for n in NAMES if (p := shipped(n)).exists()}
