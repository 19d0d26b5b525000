"""The state file: the last converged estimate, kept across power cycles.

A small JSON object:

    {"version": 1, "mass_kg": 9012.5, "spread_kg": 41.0, "t_s": 1765000123.4,
     "model": "N4.npz"}

and, where the model reads the grade, "accel_offset": {"offset_mps2": ..., "distance_m": ...},
the accelerometer's offset estimate (vlsd.pipeline.grade): the sensor's mounting, which the next
trip starts from. One that cannot be an estimate is ignored with a warning, the mass kept.

Reading never fails the caller: a missing file is simply no state, and one that cannot be used
(over `MAX_STATE_BYTES`, not JSON, nested too deep, not an object, no `mass_kg` in
(0, `MAX_MASS_KG`]) is set aside as `<name>.bad` with a warning and treated as no state, so a
damaged file costs one estimate, never the daemon, and is kept for a look. Writing is atomic (a
temp file in the same folder, fsync, os.replace, then fsync of the folder), so a power cut leaves
the old file or the new one, never half of one; the temp files a kill leaves behind
(`.<name>.*.tmp`) are removed at the next load.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from vlsd.aggregate import Published
from vlsd.errors import EX_CANTCREAT, VlsdError

log = logging.getLogger(__name__)

STATE_VERSION = 1
MAX_STATE_BYTES = 64 * 1024  # the file is about a hundred bytes
# A ceiling no road vehicle nears: it only keeps absurd values (1e300) out; the truck's own mass
# range is checked where the held mass is used.
MAX_MASS_KG = 1_000_000.0
BAD_SUFFIX = ".bad"


def _positive_number(value: object) -> bool:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        number = float(value)  # an int of 400 digits overflows here
    except OverflowError:
        return False
    return math.isfinite(number) and 0 < number <= MAX_MASS_KG


def _shown(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _remove_stale_temp_files(path: Path) -> None:
    try:
        stale = list(path.parent.glob(f".{path.name}.*.tmp"))
    except OSError:
        return
    for tmp in stale:
        try:
            tmp.unlink()
            log.info("state file %s: removed %s, left by an interrupted write", path, tmp.name)
        except OSError as exc:
            log.warning("state file %s: cannot remove %s (%s)", path, tmp.name, exc.strerror)


def _set_aside(path: Path, why: str) -> None:
    bad = path.with_name(path.name + BAD_SUFFIX)
    try:
        os.replace(path, bad)
        kept = f"moved to {bad.name}"
    except OSError as exc:
        kept = f"left in place ({exc.strerror or exc})"
    log.warning("state file %s: %s; %s, starting without a held mass", path, why, kept)


def _parse(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """The state in `raw`, or None and why it cannot be used."""
    if len(raw) > MAX_STATE_BYTES:
        return None, f"expected at most {MAX_STATE_BYTES} bytes, but it is larger"
    try:
        state = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as exc:
        # ValueError: an integer of more digits than Python converts (sys.int_info)
        return None, f"not valid JSON ({str(exc).splitlines()[0][:80]})"
    if not isinstance(state, dict):
        return None, "expected a JSON object"
    if not _positive_number(state.get("mass_kg")):
        return None, (
            f"expected a mass_kg in (0, {MAX_MASS_KG:.0f}], but got {_shown(state.get('mass_kg'))}"
        )
    return state, ""


def load_state(path: str | Path) -> dict[str, Any] | None:
    """The saved state, or None if there is none or it cannot be used (set aside as
    `<name>.bad`, warning logged). Never raises."""
    target = Path(path)
    _remove_stale_temp_files(target)
    try:
        with open(target, "rb") as f:
            raw = f.read(MAX_STATE_BYTES + 1)
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("state file %s: cannot read (%s); starting without a held mass", path, exc)
        return None
    state, why = _parse(raw)
    if state is None:
        _set_aside(target, why)
    return state


def save_state(path: str | Path, state: dict[str, Any]) -> None:
    """Write `state` atomically; raises VlsdError (one line) if it cannot be written."""
    if not _positive_number(state.get("mass_kg")):
        raise ValueError(f"Expected a positive mass_kg in the state, but got {state!r}.")
    try:
        text = json.dumps({"version": STATE_VERSION, **state}, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"Expected a JSON-serialisable state, but got {state!r} ({exc})."
        ) from None
    target = Path(path)
    folder = target.parent.resolve()
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
        tmp = None
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)  # the rename itself survives a power cut
        finally:
            os.close(dir_fd)
    except OSError as exc:
        raise VlsdError(f"cannot write state file {path}: {exc}", EX_CANTCREAT) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def state_from_published(
    published: Published, model: str, accel_offset: dict[str, float] | None = None
) -> dict[str, Any] | None:
    """The state to save for a converged estimate (None when there is nothing to keep), with
    the accelerometer's offset estimate where the grade is an input (Session.carried_offset)."""
    if published.state != "converged" or published.mass_kg is None:
        return None
    state: dict[str, Any] = {
        "mass_kg": published.mass_kg,
        "spread_kg": published.spread_kg,
        "t_s": published.t_s,
        "windows_used": published.windows_used,
        "model": model,
    }
    if accel_offset is not None and accel_offset["distance_m"] > 0:
        state["accel_offset"] = dict(accel_offset)
    return state


def held_mass_kg(state: dict[str, Any] | None) -> float | None:
    """The mass to hold from a loaded state (None without one)."""
    return None if state is None else float(state["mass_kg"])


__all__ = ["STATE_VERSION", "held_mass_kg", "load_state", "save_state", "state_from_published"]
