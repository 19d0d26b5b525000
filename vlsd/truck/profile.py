"""Truck profiles: a YAML file giving everything the simulator and the estimator know of a truck.

`load_profile(SPEC)` takes a shipped name (`class2-rigid`, the default, or `class5-tractor`) or
a path, checks every key like the daemon's configuration (one line naming the file, the key, what
was expected and what was given; unknown and missing keys, wrong units, curves that do not rise
or fall as they must) and gives a `TruckProfile`: its name, its kind of combination and gearbox,
and a `TruckParams`. docs/trucks.md describes the keys and the sources of the shipped values.

A model records the profile it was made for (`profile_metadata`: the name and a digest of the
parameters) and `check_model_profile` refuses it with another profile, unless the model declares
itself made for a class of trucks (`{"class": ...}`). A model without the key predates profiles
and was made for the default class-2 rigid truck.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from vlsd.config import _fail, _Section, read_yaml
from vlsd.errors import ConfigError, DataError
from vlsd.truck.params import TruckParams

DEFAULT_PROFILE = "class2-rigid"
SHIPPED_PROFILES = ("class2-rigid", "class5-tractor")
COMBINATIONS = ("rigid", "tractor-semitrailer")
GEARBOXES = ("manual", "automated")  # manual: CCVS1 clutch switch; automated: none
METADATA_KEY = "truck_profile"
_NAME = re.compile(r"[a-z0-9][a-z0-9-]{0,62}")


class ProfileError(ConfigError):
    """A truck profile that cannot be used (exit 78, like the daemon's configuration)."""


@dataclass(frozen=True)
class TruckProfile:
    name: str
    description: str
    vehicle_class: str  # what a model for a class of trucks names
    combination: str  # "rigid" or "tractor-semitrailer"
    gearbox: str  # "manual" or "automated"
    params: TruckParams
    # The paper's protocol over this truck (`protocol_ranges`): the widest load range, in kg
    # above curb mass. Not part of the digest: it decides no simulated byte.
    protocol_load_kg: float = 4000.0
    # The gears the estimator's gate accepts and its models are trained in (`gearbox.gated_gears`,
    # default the top gear alone, the paper's rule). Not part of the digest either: a model
    # records them in its gate.
    gated_gears: tuple[int, ...] = ()

    @property
    def gears(self) -> tuple[int, ...]:
        """The gated gears, lowest first: `gated_gears`, or the top gear alone."""
        return self.gated_gears or (self.params.top_gear,)

    def protocol_ranges(self, count: int = 4) -> tuple[float, ...]:
        """The load ranges of the paper's protocol in tonnes, nested as the paper's
        R_i = [curb, curb + i t]: R_i = curb + [0, i / count of `protocol_load_kg`]."""
        return tuple(
            round(self.protocol_load_kg * i / count / 1000.0, 6) for i in range(1, count + 1)
        )

    def test_masses(self, count: int = 21) -> tuple[float, ...]:
        """`count` masses evenly spaced over curb + [0, `protocol_load_kg`] (the paper's 21 at
        200 kg steps for the class-2 truck)."""
        step = self.protocol_load_kg / (count - 1)
        return tuple(self.params.curb_mass_kg + step * k for k in range(count))

    @property
    def digest(self) -> str:
        """A digest of the parameters (not of the name or the comments): 16 hex digits."""
        text = json.dumps(asdict(self.params), sort_keys=True)
        return hashlib.sha256(text.encode("ascii")).hexdigest()[:16]

    def metadata(self) -> dict[str, str]:
        """What a model made for this profile records under `truck_profile`."""
        return {"name": self.name, "digest": self.digest}


def profile_path(spec: str) -> Path:
    """The file of a shipped profile name, or `spec` as a path."""
    if spec in SHIPPED_PROFILES:
        return Path(str(resources.files("vlsd.truck").joinpath("profiles", f"{spec}.yaml")))
    path = Path(spec)
    if not path.is_file():
        raise ProfileError(
            f"truck profile: expected a shipped profile ({', '.join(SHIPPED_PROFILES)}) or a "
            f"profile file, but got {spec!r} (no such file)"
        )
    return path


@lru_cache(maxsize=16)
def load_profile(spec: str = DEFAULT_PROFILE) -> TruckProfile:
    """The profile named `spec` (shipped) or in the file `spec` (ProfileError on any fault)."""
    path = profile_path(spec)
    try:
        data = read_yaml(path)
    except ConfigError as exc:
        raise ProfileError(f"truck profile: {str(exc).removeprefix('config: ')}") from None
    return parse_profile(data, str(path))


def parse_profile(data: object, where: str = "<profile>") -> TruckProfile:
    """Check a parsed profile document and build the profile; errors name `where`."""
    try:
        return _parse(data)
    except ConfigError as exc:
        raise ProfileError(f"truck profile {where}: {str(exc).removeprefix('config: ')}") from None


# -- reading ----------------------------------------------------------------------------------


def _missing(sec: _Section, key: str, expected: str) -> None:
    if key not in sec.data:
        full = f"{sec.where}.{key}" if sec.where else key
        raise ConfigError(f"{full}: expected {expected}, but it is missing")


def _num(
    sec: _Section,
    key: str,
    lo: float,
    hi: float,
    lo_open: bool = True,
    default: float | None = None,
) -> float:
    """A required number (or `default` when absent) in lo..hi."""
    if default is None:
        _missing(sec, key, "a number")
    return sec.real(key, 0.0 if default is None else default, lo, hi, lo_open)


def _int(sec: _Section, key: str, lo: int, hi: int, default: int | None = None) -> int:
    if default is None:
        _missing(sec, key, f"an integer {lo}..{hi}")
    return sec.integer(key, 0 if default is None else default, lo, hi)


def _text(sec: _Section, key: str, choices: tuple[str, ...] = ()) -> str:
    _missing(sec, key, "one of " + ", ".join(choices) if choices else "a non-empty string")
    value = sec.string(key, None, choices)
    assert value is not None
    return value


def _curve(
    sec: _Section, key: str, lo: float, hi: float, length: int | None = None, order: str = ""
) -> tuple[float, ...]:
    """A required list of numbers in lo..hi; `order` "rising" (strictly), "falling" (strictly)
    or "non-rising"; `length`: exactly that many."""
    size = f" of {length}" if length is not None else " of at least 2"
    shape = {"rising": " rising", "falling": " falling", "non-rising": " non-rising"}.get(order, "")
    expected = f"a{shape} list{size} numbers {lo:g}..{hi:g}"
    _missing(sec, key, expected)
    full = sec._key(key)
    value = sec.data[key]
    if (
        not isinstance(value, list)
        or len(value) < 2
        or (length is not None and len(value) != length)
    ):
        raise _fail(full, expected, value)
    out: list[float] = []
    for item in value:
        if isinstance(item, bool) or not isinstance(item, int | float):
            raise _fail(full, expected, item)
        x = float(item)
        if not math.isfinite(x) or not lo <= x <= hi:
            raise _fail(full, expected, item)
        out.append(x)
    pairs = list(zip(out, out[1:], strict=False))
    if (
        (order == "rising" and any(b <= a for a, b in pairs))
        or (order == "falling" and any(b >= a for a, b in pairs))
        or (order == "non-rising" and any(b > a for a, b in pairs))
    ):
        raise ConfigError(f"{full}: expected {expected}, but got {value}")
    return tuple(out)


def _parse(data: object) -> TruckProfile:
    top = _Section(data, "")
    name = _text(top, "name")
    if not _NAME.fullmatch(name):
        raise _fail("name", "lower-case letters, digits and dashes", name)
    description = _text(top, "description")
    vehicle_class = _text(top, "vehicle_class")
    combination = _text(top, "combination", COMBINATIONS)

    m = top.section("masses")
    _missing(top, "masses", "a mapping of keys")
    curb = _num(m, "curb_mass_kg", 500.0, 100_000.0)
    laden = _num(m, "max_laden_mass_kg", 500.0, 100_000.0)
    limit = _num(m, "max_mass_kg", 500.0, 100_000.0)
    if not curb < laden <= limit:
        raise ConfigError(
            "masses: expected curb_mass_kg < max_laden_mass_kg <= max_mass_kg, "
            f"but got {curb:g}, {laden:g} and {limit:g}"
        )
    protocol_load = _num(m, "protocol_load_kg", 0.0, limit - curb, default=laden - curb)
    m.done()

    e = top.section("engine")
    _missing(top, "engine", "a mapping of keys")
    rpm = _curve(e, "speed_rpm", 100.0, 10_000.0, order="rising")
    full = _curve(e, "full_load_torque_nm", 0.0, 20_000.0, len(rpm))
    motoring = _curve(e, "motoring_torque_nm", -5_000.0, 0.0, len(rpm), "non-rising")
    engine: dict[str, Any] = {
        "engine_rpm": rpm,
        "full_load_torque_nm": full,
        "motoring_torque_nm": motoring,
        "idle_rpm": _num(e, "idle_rpm", rpm[0], rpm[-1], lo_open=False),
        "engine_inertia_kgm2": _num(e, "inertia_kgm2", 0.0, 100.0),
        "torque_lag_s": _num(e, "torque_lag_s", 0.0, 5.0),
        "aux_power_w": _num(e, "aux_power_w", 0.0, 100_000.0, lo_open=False),
        "reference_torque_nm": _num(e, "reference_torque_nm", 1.0, 64_255.0, lo_open=False),
    }
    e.done()

    g = top.section("gearbox")
    _missing(top, "gearbox", "a mapping of keys")
    gearbox = _text(g, "kind", GEARBOXES)
    ratios = _curve(g, "ratios", 0.1, 30.0, order="falling")
    gears: dict[str, Any] = {
        "gear_ratios": ratios,
        "gear_efficiency": _curve(g, "efficiencies", 0.5, 1.0, len(ratios)),
        "gearbox_inertia_kgm2": _num(g, "inertia_kgm2", 0.0, 100.0, lo_open=False),
        "top_gear": _int(g, "top_gear", 1, len(ratios)),
        "shift_time_s": _num(g, "shift_time_s", 0.0, 10.0),
    }
    gated = _gated_gears(g, gears["top_gear"])
    g.done()

    a = top.section("axle")
    _missing(top, "axle", "a mapping of keys")
    axle: dict[str, Any] = {
        "final_drive": _num(a, "final_drive_ratio", 0.5, 20.0),
        "axle_loss_input_nm": _curve(a, "loss_input_torque_nm", 0.0, 1e6, 3, "rising"),
        "axle_loss_nm": _curve(a, "loss_nm", 0.0, 1e5, 3),
    }
    a.done()
    if axle["axle_loss_input_nm"][0] != 0.0:
        raise ConfigError(
            "axle.loss_input_torque_nm: expected a table starting at 0 Nm, "
            f"but got {axle['axle_loss_input_nm'][0]:g}"
        )

    w = top.section("wheels")
    _missing(top, "wheels", "a mapping of keys")
    wheels: dict[str, Any] = {
        "wheel_radius_m": _num(w, "radius_m", 0.1, 2.0),
        "wheel_inertia_kgm2": _num(w, "inertia_kgm2", 0.0, 200.0),
        "wheel_count": _int(w, "count", 2, 64),
        "front_axle_share": _num(w, "front_axle_share", 0.0, 1.0),
        "tyres_front": _int(w, "front_tyres", 1, 16),
        "tyre_rrc_front": _num(w, "front_rrc", 0.0, 0.05),
        "tyres_rear": _int(w, "rear_tyres", 1, 16),
        "tyre_rrc_rear": _num(w, "rear_rrc", 0.0, 0.05),
        "tyre_iso_load_n": _num(w, "iso_load_n", 1000.0, 200_000.0),
        "rrc_exponent": _num(w, "rrc_exponent", 0.0, 2.0),
        "trailer_axle_share": _num(w, "trailer_axle_share", 0.0, 1.0, False, default=0.0),
        "tyres_trailer": _int(w, "trailer_tyres", 0, 32, default=0),
        "tyre_rrc_trailer": _num(w, "trailer_rrc", 0.0, 0.05, False, default=0.0),
        "tyre_iso_load_trailer_n": _num(w, "trailer_iso_load_n", 0.0, 200_000.0, False, 0.0),
    }
    w.done()
    if combination == "tractor-semitrailer" and not wheels["tyres_trailer"]:
        raise ConfigError(
            "wheels.trailer_tyres: expected the semitrailer's tyres for a tractor-semitrailer, "
            "but it is missing"
        )

    b = top.section("body")
    _missing(top, "body", "a mapping of keys")
    body: dict[str, Any] = {
        "cda_m2": _num(b, "cda_m2", 0.1, 30.0),
        "air_density_kgpm3": _num(b, "air_density_kgpm3", 0.5, 2.0),
        "gravity_mps2": _num(b, "gravity_mps2", 9.7, 9.9),
    }
    b.done()

    lim = top.section("limits")
    _missing(top, "limits", "a mapping of keys")
    brake_g = _num(lim, "brake_decel_max_g", 0.05, 1.5)
    limits: dict[str, Any] = {
        "brake_decel_max_mps2": brake_g * body["gravity_mps2"],
        "max_speed_kmh": _num(lim, "max_speed_kmh", 20.0, 150.0),
        "limiter_band_kmh": _num(lim, "limiter_band_kmh", 0.0, 20.0),
    }
    lim.done()
    top.done()

    try:
        params = TruckParams(
            curb_mass_kg=curb,
            max_laden_mass_kg=laden,
            max_mass_kg=limit,
            **engine,
            **gears,
            **axle,
            **wheels,
            **body,
            **limits,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return TruckProfile(
        name, description, vehicle_class, combination, gearbox, params, protocol_load, gated
    )


def _gated_gears(sec: _Section, top_gear: int) -> tuple[int, ...]:
    """`gated_gears`: a rising list of gears ending at the top gear (absent: the top gear)."""
    full = sec._key("gated_gears")
    if "gated_gears" not in sec.data:
        return ()
    value = sec.data["gated_gears"]
    expected = f"a rising list of gears 1..{top_gear} ending at top_gear {top_gear}"
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(g, int) and not isinstance(g, bool) for g in value)
        or value != sorted(set(value))
        or value[0] < 1
        or value[-1] != top_gear
    ):
        raise ConfigError(f"{full}: expected {expected}, but got {value!r}")
    return () if value == [top_gear] else tuple(value)


# -- models and profiles ----------------------------------------------------------------------


def model_profile(metadata: Mapping[str, Any]) -> Mapping[str, Any]:
    """What a model says it was made for; a model older than profiles: the default profile."""
    declared = metadata.get(METADATA_KEY)
    if declared is None:
        return load_profile(DEFAULT_PROFILE).metadata()
    return declared if isinstance(declared, Mapping) else {"name": declared}


def check_model_profile(
    metadata: Mapping[str, Any], profile: TruckProfile, name: str = "model"
) -> None:
    """Refuse (DataError, exit 65, one line) a model made for another truck profile; a model
    made for a class of trucks is taken for any profile of that class."""
    declared = model_profile(metadata)
    if "class" in declared:
        if declared["class"] == profile.vehicle_class:
            return
        raise DataError(
            f"{name}: expected a model for trucks of class {profile.vehicle_class} (truck "
            f"profile {profile.name}), but it was made for class {declared['class']!r}"
        )
    if declared.get("name") == profile.name and declared.get("digest") == profile.digest:
        return
    raise DataError(
        f"{name}: expected a model made for truck profile {profile.name} ({profile.digest}), "
        f"but it was made for {declared.get('name')!r} ({declared.get('digest')}); "
        "give its profile (--truck, truck.profile) or a model made for this one"
    )


__all__ = [
    "DEFAULT_PROFILE",
    "SHIPPED_PROFILES",
    "ProfileError",
    "TruckProfile",
    "check_model_profile",
    "load_profile",
    "model_profile",
    "parse_profile",
    "profile_path",
]
