"""The shipped models N1-N4 (`vlsd/models/N*.npz`), trained by `scripts/train-models`; the one
place that names the default model (the daemon's, replay's, the demo's). Models for other truck
profiles lie in a folder each (`vlsd/models/tractor/`, `scripts/train-tractor`)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from vlsd.errors import DataError

NAMES = ("N1", "N2", "N3", "N4")
DEFAULT = "N4"  # the widest load range
# R4's network that reads the grade (vlsd.pipeline.grade): trained on random grades and hills;
# needs VDC2 and 5 km of driving before its first window (README, "A network that reads the
# grade")
GRADE = "N4g"
# truck profile -> its shipped models (the last: its default, for the daemon, replay, fleet
# replay, calibrate and the demo when no model is given); the default profile's: NAMES, DEFAULT
PROFILE_MODELS = {"class5-tractor": ("tractor/N1", "tractor/N2", "tractor/N3", "tractor/N4")}


def shipped(name: str | None = None) -> Path:
    """The path of a shipped model (None: the default)."""
    return Path(str(resources.files("vlsd.models") / f"{name or DEFAULT}.npz"))


def resolve(given: str) -> Path:
    """A model given by the user: the file at `given`, else the shipped model of that name
    (N1-N4, N4g, tractor/N4, ...), else `given` as it is (whoever opens it says it is missing)."""
    path = Path(given)
    shipped_names = (*NAMES, GRADE, *(n for ns in PROFILE_MODELS.values() for n in ns))
    if not path.exists() and given in shipped_names:
        return shipped(given)
    return path


def load_grade_model(given: str, profile: Any) -> Any:
    """The grade model a user named (`resolve`), refused (DataError, one line) if it was made
    for another truck profile than `profile` (a vlsd.truck.profile.TruckProfile)."""
    from vlsd.model.file import load_model
    from vlsd.truck.profile import check_model_profile

    path = resolve(given)
    model = load_model(str(path))
    check_model_profile(model.metadata, profile, f"grade model {path}")
    return model


def default_for(profile: str) -> Path:
    """The default shipped model of the truck profile named `profile`; DataError (one line) where
    vlsd ships none for it."""
    if profile == "class2-rigid":  # the default profile (vlsd.truck.profile.DEFAULT_PROFILE)
        return shipped()
    names = PROFILE_MODELS.get(profile)
    if not names:
        raise DataError(
            f"no model: expected a model made for truck profile {profile} (vlsd train --truck "
            "PROFILE), but vlsd ships none for it; give one (--model, the daemon's model:)"
        )
    return shipped(names[-1])


def available(profile: str | None = None) -> dict[str, Path]:
    """The shipped models by name: N1-N4, or those made for truck `profile`."""
    names = NAMES if profile is None else PROFILE_MODELS.get(profile, ())
    return {n: p for n in names if (p := shipped(n)).exists()}
