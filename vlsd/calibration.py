"""A per-truck correction fitted on the user's own trips of known mass (`vlsd calibrate`).

A real engine's torque estimate (SPN 513) is a few percent off, and a real truck's drag and
rolling resistance are not its profile's. The network only sees its inputs, so the correction
is applied to them before it, where the physics says the error enters:

- `torque_gain`: the engine torque the network sees is `torque_gain` times the reported one (an
  engine whose estimate reads 5 % high wants 1/1.05);
- `accel_offset_mps2`: added to the acceleration the network sees. A rolling-resistance
  coefficient off by d_mu is a resistance force d_mu * g * m, proportional to the mass like
  m * a: it is the same as an acceleration offset of d_mu * g. The activation rule still
  judges the raw window;
- `torque_offset_nm`: added to the torque, a force offset at the wheel that does not scale with
  the mass (the drag's difference near the gate's speeds);
- `mass_gain`, `mass_offset_kg`: an affine correction of the network's output instead (measured
  against the input correction in bench/calibration.py; the README quotes the figures).

`fit` takes the used windows of each trip (`collect`) and finds the parameters of one `FITS`
kind by Gauss-Newton on the windows' relative errors, each trip weighted alike. The standard
errors count each trip's distinct windows as its independent measurements (overlapping windows
are not independent; vlsd.aggregate). The file (`truck.calibration`, `vlsd replay
--calibration`) records the model file and truck profile it was fitted for; used with others it
is refused in one line.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from vlsd.errors import ConfigError, DataError
from vlsd.pipeline.config import FEATURES

log = logging.getLogger(__name__)

_TORQUE = FEATURES.index("engine_torque_nm")
_ACCEL = FEATURES.index("accel_mps2")

# The parameters a fit may move, their neutral value and the finite-difference step of the fit.
PARAMETERS: dict[str, tuple[float, float]] = {
    "torque_gain": (1.0, 0.01),
    "accel_offset_mps2": (0.0, 0.01),
    "torque_offset_nm": (0.0, 5.0),
    "mass_gain": (1.0, 0.01),
    "mass_offset_kg": (0.0, 50.0),
}
# What `vlsd calibrate --fit` offers. "gain" is what trips at one mass (empty trips) allow.
FITS: dict[str, tuple[str, ...]] = {
    "input": ("torque_gain", "accel_offset_mps2", "torque_offset_nm"),
    "gain": ("torque_gain",),
    "output": ("mass_gain", "mass_offset_kg"),
}
DEFAULT_FIT = "input"
# Trips whose masses span less than this share of their mean are "at one mass": a fit of more
# than one parameter cannot tell a gain from an offset there.
MIN_MASS_SPAN = 0.10
MIN_DISTINCT_WINDOWS = 3  # what the aggregator needs to publish (vlsd.aggregate)
MAX_RESIDUAL_PCT = 3.0  # a trip the fit misses by more disagrees with the others
# A correction beyond these is not a calibration but a wrong profile, model or mass.
PLAUSIBLE = {
    "torque_gain": (0.8, 1.25),
    "accel_offset_mps2": (-0.3, 0.3),
    "torque_offset_nm": (-500.0, 500.0),
    "mass_gain": (0.7, 1.4),
    "mass_offset_kg": (-5000.0, 5000.0),
}
CALIBRATION_VERSION = 1


def file_digest(path: str | Path) -> str:
    """The first 16 hex digits of a file's SHA-256: how a calibration names its model."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


@dataclass(frozen=True)
class Calibration:
    """The correction; `estimate` is what the session calls per window."""

    torque_gain: float = 1.0
    accel_offset_mps2: float = 0.0
    torque_offset_nm: float = 0.0
    mass_gain: float = 1.0
    mass_offset_kg: float = 0.0
    model: Mapping[str, str] = field(default_factory=dict)  # {"name", "digest"}
    truck_profile: Mapping[str, str] = field(default_factory=dict)  # {"name", "digest"}
    fit: Mapping[str, Any] = field(default_factory=dict)  # figures of the fit, for the record
    # the trip fit's own correction of its mass (fitted on the same trips: its error is the
    # engine torque's gain, while the network's terms also take drag and rolling resistance,
    # which the fit's intercept already has); None: the network's terms apply to it
    fit_gain: float | None = None

    def values(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in PARAMETERS}

    def features(self, x: np.ndarray) -> np.ndarray:
        """The window(s) (..., T, F) as the network should see them."""
        if self.torque_gain == 1.0 and self.torque_offset_nm == 0.0 and not self.accel_offset_mps2:
            return x
        out = np.array(x, dtype=np.float64, copy=True)
        out[..., _TORQUE] = self.torque_gain * out[..., _TORQUE] + self.torque_offset_nm
        out[..., _ACCEL] += self.accel_offset_mps2
        return out

    def mass(self, mass_kg: np.ndarray | float) -> Any:
        return self.mass_gain * mass_kg + self.mass_offset_kg

    def fit_features(self, rows: np.ndarray) -> np.ndarray:
        """The trip fit's samples as it should see them: as recorded where the fit has a gain of
        its own, else with the network's input terms (what a self-calibration has)."""
        return rows if self.fit_gain is not None else self.features(rows)

    def fit_mass(self, mass_kg: float, se_kg: float) -> tuple[float, float]:
        """The trip fit's mass and standard error, corrected: by its own gain, else by the
        network's output terms."""
        if self.fit_gain is not None:
            return mass_kg * self.fit_gain, se_kg * self.fit_gain
        return float(self.mass(mass_kg)), se_kg * self.mass_gain

    def estimate(self, model: Any, x: np.ndarray) -> float:
        """One window's corrected estimate (ValueError on non-finite features, as the model)."""
        return float(self.mass(model.predict_one(self.features(x))))

    def check_for(self, model_name: str, model_digest: str, profile: Any, where: str) -> None:
        """Refuse (DataError, one line: exit 65 like every model mismatch) a calibration fitted
        for another model or profile."""
        if self.model and self.model.get("digest") != model_digest:
            raise DataError(
                f"{where}: expected a calibration fitted for model {model_name} "
                f"({model_digest}), but it was fitted for {self.model.get('name')!r} "
                f"({self.model.get('digest')}); run vlsd calibrate again with this model"
            )
        if self.truck_profile and self.truck_profile.get("digest") != profile.digest:
            raise DataError(
                f"{where}: expected a calibration fitted for truck profile {profile.name} "
                f"({profile.digest}), but it was fitted for "
                f"{self.truck_profile.get('name')!r} ({self.truck_profile.get('digest')})"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": CALIBRATION_VERSION,
            **self.values(),
            "model": dict(self.model),
            "truck_profile": dict(self.truck_profile),
            "fit": _plain(self.fit),
            **({} if self.fit_gain is None else {"fit_gain": float(self.fit_gain)}),
        }


def _plain(value: Any) -> Any:
    """JSON/YAML-ready values (numpy scalars to floats, tuples to lists)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_calibration(path: str | Path, calibration: Calibration) -> None:
    """Write the file atomically (a temp file beside it, then os.replace)."""
    import yaml

    text = "# vlsd calibration (vlsd calibrate): the daemon's truck.calibration\n"
    text += yaml.safe_dump(calibration.to_dict(), sort_keys=False)
    path = Path(path)
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text(text)
    os.replace(temp, path)


def load_calibration(path: str | Path) -> Calibration:
    """Read and check a calibration file (ConfigError, one line naming the file and key)."""
    from vlsd.config import _Section, read_yaml

    where = f"calibration {path}"
    try:
        sec = _Section(read_yaml(path), "")
        version = sec.integer("version", CALIBRATION_VERSION, 1, 1000)
        if version != CALIBRATION_VERSION:
            raise ConfigError(f"config: version: expected {CALIBRATION_VERSION}, but got {version}")
        values: dict[str, Any] = {}
        for name, (lo, hi) in PLAUSIBLE.items():
            values[name] = sec.real(name, PARAMETERS[name][0], lo, hi)
        identity: dict[str, Any] = {
            key: _identity(sec.section(key)) for key in ("model", "truck_profile")
        }
        fit_gain = sec.number("fit_gain", None, *PLAUSIBLE["mass_gain"], optional=True)
        fit_data = sec.data.get("fit", {})
        sec.section("fit")  # free-form figures: not checked, only kept
        sec.done()
    except ConfigError as exc:
        text = str(exc).removeprefix("config: ")
        raise ConfigError(f"{where}: {text}") from None
    fit_figures = fit_data if isinstance(fit_data, dict) else {}
    return Calibration(**values, **identity, fit=fit_figures, fit_gain=fit_gain)


def calibration_for(path: str | Path, model_path: str | Path, profile: Any) -> Calibration:
    """The calibration file at `path`, refused in one line if fitted for another model file or
    truck profile (what the daemon's truck.calibration and `vlsd replay --calibration` load)."""
    calibration = load_calibration(path)
    model_name = Path(model_path).name
    calibration.check_for(model_name, file_digest(model_path), profile, f"calibration {path}")
    return calibration


def _identity(sec: Any) -> dict[str, str]:
    out = {key: str(sec.string(key, None)) for key in ("name", "digest")} if sec.data else {}
    sec.done()
    return out


# -- fitting ----------------------------------------------------------------------------------


@dataclass
class Trip:
    """One log of known mass: its used windows (raw features) and when each ended."""

    name: str
    mass_kg: float
    windows: np.ndarray  # (N, T, F)
    t_end_s: np.ndarray  # (N,)
    distinct: int  # windows ending min_separation_s apart (vlsd.aggregate)
    fit_mass_kg: float | None = None  # the trip fit's mass at the end (vlsd.tripfit), if any


class _Recorder(Calibration):
    """A calibration (`base`'s values) that keeps every window the session estimates."""

    def __init__(self, min_separation_s: float, base: Calibration | None = None) -> None:
        base = Calibration() if base is None else base
        super().__init__(**{f.name: getattr(base, f.name) for f in fields(Calibration)})
        object.__setattr__(self, "seen", [])
        object.__setattr__(self, "min_separation_s", min_separation_s)

    def estimate(self, model: Any, x: np.ndarray) -> float:
        self.seen.append(np.array(x))  # type: ignore[attr-defined]
        return super().estimate(model, x)


def recording_session(model: Any, pipeline_config: Any, aggregate_config: Any) -> Any:
    """A session that keeps every window it estimates (`session.calibration.seen`)."""
    from vlsd.aggregate import AggregateConfig
    from vlsd.session import Session

    aggregate_config = aggregate_config or AggregateConfig()
    recorder = _Recorder(aggregate_config.min_separation_s)
    return Session(model, pipeline_config, aggregate_config, calibration=recorder)


def trip_of(name: str, mass_kg: float, session: Any, windows: Sequence[tuple[Any, Any]]) -> Trip:
    """The used windows of a recording session's trip (`windows`: what its feed returned)."""
    recorder = session.calibration
    used = [
        (x, est.t_end_s)
        for x, (est, _) in zip(recorder.seen, windows, strict=True)
        if est.reason is None
    ]
    trip = _trip(name, mass_kg, used, recorder.min_separation_s)
    if windows:
        trip.fit_mass_kg = windows[-1][1].fit_mass_kg
    return trip


def _trip(
    name: str, mass_kg: float, used: Sequence[tuple[np.ndarray, float]], separation_s: float
) -> Trip:
    distinct, last = 0, -math.inf
    for _, t in used:
        if t - last >= separation_s:
            distinct, last = distinct + 1, t
    x = np.array([x for x, _ in used])
    return Trip(name, mass_kg, x, np.array([t for _, t in used]), distinct)


def collect(
    log: str | Path, mass_kg: float, model: Any, pipeline_config: Any, aggregate_config: Any
) -> Trip:
    """Replay `log` (vlsd.replay) and keep its used windows."""
    from vlsd.replay import run_replay

    session = recording_session(model, pipeline_config, aggregate_config)
    report = run_replay(log, session)
    return trip_of(str(log), mass_kg, session, report.windows)


@dataclass
class Fit:
    calibration: Calibration
    kind: str
    names: tuple[str, ...]
    values: np.ndarray
    standard_errors: np.ndarray
    trips: list[dict[str, Any]]  # per trip: name, mass, windows, before/after median error %
    rms_before_pct: float
    rms_after_pct: float

    def figures(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "parameters": {
                n: {"value": float(v), "standard_error": float(s)}
                for n, v, s in zip(self.names, self.values, self.standard_errors, strict=True)
            },
            "rms_error_before_pct": self.rms_before_pct,
            "rms_error_after_pct": self.rms_after_pct,
            "trips": self.trips,
        }


def _with(base: Calibration, names: Sequence[str], theta: np.ndarray) -> Calibration:
    changes: dict[str, Any] = {n: float(v) for n, v in zip(names, theta, strict=True)}
    return replace(base, **changes)


def _predict(model: Any, calibration: Calibration, windows: np.ndarray) -> np.ndarray:
    return np.asarray(calibration.mass(model.predict(calibration.features(windows))))


def check_trips(trips: Sequence[Trip], kind: str, n: int) -> None:
    """Refuse (DataError, one line) what cannot support a fit of `n` parameters (`kind`)."""
    if not trips:
        raise DataError("calibrate: expected at least one log of known mass, but got none")
    for trip in trips:
        if trip.distinct < MIN_DISTINCT_WINDOWS:
            raise DataError(
                f"calibrate: log {trip.name}: expected at least {MIN_DISTINCT_WINDOWS} distinct "
                f"used windows (gated top-gear driving under pedal), but got {trip.distinct}"
            )
    masses = np.array([t.mass_kg for t in trips])
    span = (masses.max() - masses.min()) / masses.mean()
    if n > 1 and span < MIN_MASS_SPAN:
        raise DataError(
            f"calibrate: a {n}-parameter fit ({kind}) needs trips at different masses: expected "
            f"masses spanning at least {100 * MIN_MASS_SPAN:.0f} % of their mean, but got "
            f"{masses.min():.0f}..{masses.max():.0f} kg; give trips at other masses, or --fit gain"
        )


def fit(
    trips: Sequence[Trip],
    model: Any,
    kind: str = DEFAULT_FIT,
    base: Calibration | None = None,
    names: tuple[str, ...] | None = None,
    iterations: int = 12,
) -> Fit:
    """Fit the parameters of `kind` (FITS; or `names` of PARAMETERS, `kind` then a label) to
    the trips (Gauss-Newton, trips weighted alike), from `base`'s values (the others kept as
    `base` has them; default: neutral)."""
    names = FITS[kind] if names is None else names
    check_trips(trips, kind, len(names))
    base = Calibration() if base is None else base
    windows = np.concatenate([t.windows for t in trips])
    truth = np.concatenate([np.full(len(t.windows), t.mass_kg) for t in trips])
    # Weight: each trip counts as its distinct windows, shared among its (overlapping) windows.
    weight = np.concatenate([np.full(len(t.windows), t.distinct / len(t.windows)) for t in trips])
    steps = np.array([PARAMETERS[n][1] for n in names])
    theta = np.array([getattr(base, n) for n in names], dtype=np.float64)

    def residuals(th: np.ndarray) -> np.ndarray:
        return _predict(model, _with(base, names, th), windows) / truth - 1.0

    before = residuals(theta)
    jac = np.zeros((len(windows), len(names)))
    for _ in range(iterations):
        r = residuals(theta)
        for k in range(len(names)):
            th = theta.copy()
            th[k] += steps[k]
            jac[:, k] = (residuals(th) - r) / steps[k]
        jtw = jac.T * weight
        delta = np.linalg.solve(jtw @ jac + 1e-9 * np.eye(len(names)), -jtw @ r)
        theta = theta + delta
        if np.all(np.abs(delta) < 1e-3 * steps):
            break
    r = residuals(theta)
    dof = max(1.0, weight.sum() - len(names))
    sigma2 = float(weight @ r**2) / dof
    cov = sigma2 * np.linalg.inv((jac.T * weight) @ jac + 1e-12 * np.eye(len(names)))
    se = np.sqrt(np.diag(cov))
    rows: list[dict[str, Any]] = []
    start = 0
    for t in trips:
        stop = start + len(t.windows)
        rows.append(
            {
                "log": t.name,
                "mass_kg": t.mass_kg,
                "windows": len(t.windows),
                "distinct_windows": t.distinct,
                "error_before_pct": 100.0 * float(np.median(before[start:stop])),
                "error_after_pct": 100.0 * float(np.median(r[start:stop])),
            }
        )
        start = stop
    result = Fit(
        calibration=_with(base, names, theta),
        kind=kind,
        names=names,
        values=theta,
        standard_errors=se,
        trips=rows,
        rms_before_pct=_rms([row["error_before_pct"] for row in rows]),
        rms_after_pct=_rms([row["error_after_pct"] for row in rows]),
    )
    _check_fit(result)
    result.calibration = replace(result.calibration, fit_gain=fit_gain(trips))
    return result


def fit_gain(trips: Sequence[Trip]) -> float | None:
    """The trip fit's mass gain: truth against the fit's final mass over the trips that have
    one (least squares through the origin); None where none has, or it is not plausible."""
    pairs = [(t.mass_kg, t.fit_mass_kg) for t in trips if t.fit_mass_kg]
    if not pairs:
        return None
    gain = sum(m * f for m, f in pairs) / sum(f * f for _, f in pairs)
    lo, hi = PLAUSIBLE["mass_gain"]
    return gain if lo <= gain <= hi else None


def _rms(values: Sequence[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _check_fit(result: Fit) -> None:
    for name, value in zip(result.names, result.values, strict=True):
        lo, hi = PLAUSIBLE[name]
        if not lo <= value <= hi:
            raise DataError(
                f"calibrate: expected {name} within {lo:g}..{hi:g}, but the fit gives "
                f"{value:.4g}: the logs do not fit this model and profile (wrong masses?)"
            )
    worst = max(result.trips, key=lambda row: abs(row["error_after_pct"]))
    if abs(worst["error_after_pct"]) > MAX_RESIDUAL_PCT:
        raise DataError(
            f"calibrate: log {worst['log']}: expected every trip within {MAX_RESIDUAL_PCT:g} % "
            f"after the fit, but it is off by {worst['error_after_pct']:+.1f} % "
            "(inconsistent with the others: its mass?)"
        )


# -- self-calibration (truck.calibrate_when_empty) ---------------------------------------------

MARKER_NAME = "empty"  # beside the calibration file: "the truck is empty on its next trip"
SELF_MIN_DISTINCT = 8  # distinct windows of the empty trip before its torque gain is fitted


class EmptyTripWatch:
    """The daemon calibrating itself: told the truck is empty (a file named `empty` beside
    truck.calibration, e.g. `touch /var/lib/vlsd/empty` while it is unloaded), it fits the
    torque gain (FITS["gain"], the other parameters kept) on the first trip after the next
    loading stop, taking the truck's curb mass as that trip's mass, writes truck.calibration,
    applies it to the session and removes the marker. A fit refused is logged and tried again on
    the trip after the next stop.

    The session's calibration is a recording one while the watch runs (`install`); the daemon
    passes each feed's windows to `after_windows`."""

    def __init__(
        self,
        output: str | Path,
        curb_mass_kg: float,
        model: Mapping[str, str],
        truck_profile: Mapping[str, str],
        min_separation_s: float,
    ) -> None:
        self.output = Path(output)
        self.marker = self.output.parent / MARKER_NAME
        self.curb_mass_kg = curb_mass_kg
        self.identity: dict[str, Any] = {"model": dict(model), "truck_profile": dict(truck_profile)}
        self.separation_s = min_separation_s
        self.armed = False
        self.fitted: Fit | None = None  # the latest fit
        self._stops = 0
        self._used: list[tuple[np.ndarray, float]] = []

    def install(self, session: Any) -> None:
        session.calibration = _Recorder(self.separation_s, session.calibration)

    def after_windows(self, session: Any, records: Sequence[tuple[Any, Any]]) -> None:
        recorder = session.calibration
        seen = recorder.seen[-len(records) :] if records else []
        recorder.seen.clear()
        stops = session.stats().loading_stops
        if stops != self._stops:  # a loading stop since the last windows: a new trip
            self._stops = stops
            self._used.clear()
            self.armed = self.marker.exists()
            if self.armed:
                log.info("told the truck is empty (%s): calibrating on this trip", self.marker)
        if not self.armed:
            return
        pairs = zip(seen, records, strict=True)
        self._used += [(x, est.t_end_s) for x, (est, _) in pairs if est.reason is None]
        trip = _trip("empty trip", self.curb_mass_kg, self._used, self.separation_s)
        if trip.distinct < SELF_MIN_DISTINCT:
            return
        self.armed = False
        self._used.clear()
        base = Calibration(**recorder.values())
        try:
            result = fit([trip], session.model, "gain", base)
        except DataError as exc:
            log.warning("self-calibration refused: %s; trying again after the next stop", exc)
            return
        calibration = replace(result.calibration, **self.identity, fit=result.figures())
        save_calibration(self.output, calibration)
        self.marker.unlink(missing_ok=True)
        session.calibration = _Recorder(self.separation_s, calibration)
        self.fitted = result
        log.info(
            "self-calibration on the empty trip (%d windows): torque_gain %.4f +- %.4f, wrote %s",
            len(trip.windows),
            result.values[0],
            result.standard_errors[0],
            self.output,
        )


__all__ = [
    "Calibration",
    "EmptyTripWatch",
    "FITS",
    "Fit",
    "Trip",
    "calibration_for",
    "check_trips",
    "collect",
    "file_digest",
    "fit",
    "load_calibration",
    "save_calibration",
]
