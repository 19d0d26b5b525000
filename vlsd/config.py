"""The daemon's configuration file (`vlsd run --config FILE`), checked completely at start-up.

A YAML mapping; every key is optional (defaults below, and a commented example of every key in
systemd/vlsd.yaml). Anything wrong, an unknown key, a wrong type, a value out of range, is a
ConfigError (exit 78, so systemd does not restart-loop on it) with one line naming the key, the
value and what was expected:

    config: j1939.source_address: expected an integer 0..253, but got 300
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import can
import yaml

from vlsd import models
from vlsd.aggregate import PUBLISHED_FROM, ActivationRule, AggregateConfig
from vlsd.errors import ConfigError
from vlsd.j1939.name import SETTABLE_FIELDS, Name
from vlsd.pipeline.config import (
    ACCEL_SOURCES,
    DEFAULT_ACCEL_SOURCE,
    GEARBOXES,
    PipelineConfig,
    gear_rpm_per_mps,
)
from vlsd.pipeline.signals import SOURCE_GROUPS, SOURCE_SIGNALS
from vlsd.tripfit import TripFitConfig

DEFAULT_STATE_FILE = "/var/lib/vlsd/state.json"
MAX_CONFIG_BYTES = 256 * 1024  # a configuration is a few kilobytes (systemd/vlsd.yaml: about 4)
LOG_LEVELS = ("debug", "info", "warning", "error")
# Python-can's interface names, entry-point plugins included.
INTERFACES = tuple(sorted(can.interfaces.VALID_INTERFACES))


def packaged_model_path(profile: str = "class2-rigid") -> Path:
    """The shipped model for truck profile `profile` (a shipped profile's name or a profile
    file, by the name it gives): N4 for the class-2 rigid truck, vlsd/models/tractor/N4.npz for
    the class-5 tractor (vlsd.models.PROFILE_MODELS); DataError where vlsd ships none for it."""
    if profile not in models.PROFILE_MODELS:
        from vlsd.truck.profile import load_profile  # it reads YAML with this module's checks

        profile = load_profile(profile).name
    return models.default_for(profile)


@dataclass(frozen=True)
class BusConfig:
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None  # SocketCAN: set with `ip link`, not here


@dataclass(frozen=True)
class J1939Config:
    source_address: int = 128  # preferred address (self-configurable range 128..247)
    arbitrary_address_capable: bool = True
    name: Name = field(default_factory=lambda: Name(function=255))
    max_frames_per_s: float = 20.0
    request_interval_s: float = 0.1
    compare_tolerance_pct: float = 10.0  # another node's mass this far from ours: a DTC

    @property
    def full_name(self) -> Name:
        """The NAME with its arbitrary-address-capable bit set from the configuration."""
        return replace(self.name, arbitrary_address_capable=int(self.arbitrary_address_capable))


@dataclass(frozen=True)
class TruckConfig:
    profile: str = "class2-rigid"  # a shipped truck profile or a profile file (vlsd.truck.profile)
    top_gear: int = 6
    # the gears the gate accepts besides: the profile's gearbox.gated_gears (empty: top_gear alone)
    gated_gears: tuple[int, ...] = ()
    accel_source: str = DEFAULT_ACCEL_SOURCE
    reference_torque_nm: float | None = None  # fallback until EC1 arrives
    curb_mass_kg: float = 6800.0
    # group or signal (or reference_torque) -> only this SA; a signal's own key wins
    sources: dict[str, int] = field(default_factory=dict)
    gearbox: str = "auto"  # the gate's driveline rule: manual, amt, torque_converter, auto
    # engine rpm per m/s in each gear, from `truck.driveline` (empty: the gear is not checked)
    gear_rpm_per_mps: tuple[float, ...] = ()
    calibration: str | None = None  # the truck's correction (vlsd calibrate -o FILE)
    calibrate_when_empty: bool = False  # fit it on the first empty trip after a marked stop

    def log_settings(self) -> dict[str, Any]:
        """What a log recorded on this truck is read with (`PipelineConfig.for_model` settings
        over the model's own): the sources, the gearbox and its driveline, and the reference
        torque where one is set."""
        out: dict[str, Any] = {
            "sources": dict(self.sources),
            "gearbox": self.gearbox,
            "gear_rpm_per_mps": self.gear_rpm_per_mps,
        }
        if self.reference_torque_nm is not None:
            out["reference_torque_nm"] = self.reference_torque_nm
        return out


@dataclass(frozen=True)
class DaemonConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    j1939: J1939Config = field(default_factory=J1939Config)
    truck: TruckConfig = field(default_factory=TruckConfig)
    model: str | None = None  # None: the model vlsd ships for truck.profile
    # a model that reads the grade, for the windows `model` is refused on grades (N4g)
    grade_model: str | None = None
    broadcast_period_s: float = 1.0  # CVW (the FMS standard uses 10 s)
    status_period_s: float = 1.0  # VLSD_STATUS
    state_file: str | None = DEFAULT_STATE_FILE  # None: no state kept
    aggregation: AggregateConfig | None = None  # None: defaults, separation = window length
    log_level: str = "info"

    def model_path(self) -> Path:
        if self.model is not None:
            return models.resolve(self.model)  # a file, or a shipped model's name (N4g)
        return packaged_model_path(self.truck.profile)

    def pipeline_config(self) -> PipelineConfig:
        t = self.truck
        return PipelineConfig(
            accel_source=t.accel_source,
            top_gear=t.top_gear,
            gears=t.gated_gears,
            reference_torque_nm=t.reference_torque_nm,
            sources=dict(t.sources),
            gearbox=t.gearbox,
            gear_rpm_per_mps=t.gear_rpm_per_mps,
        )

    def aggregate_config(self) -> AggregateConfig:
        return self.aggregation if self.aggregation is not None else AggregateConfig()


# -- reading ----------------------------------------------------------------------------------


def _show(value: object) -> str:
    """A value as the user wrote it in YAML, for error messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return repr(value)
    text = str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _fail(key: str, expected: str, value: object) -> ConfigError:
    return ConfigError(f"config: {key}: expected {expected}, but got {_show(value)}")


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in ({lo:g}, {hi:g}]" if lo_open else f"{lo:g}..{hi:g}"
    if lo is not None:
        return f"> {lo:g}" if lo_open else f">= {lo:g}"
    return f"<= {hi:g}"


class _Section:
    """One mapping of the file: typed getters that check and remember each key, then `done`
    refuses the keys no getter asked for."""

    def __init__(self, data: object, where: str, keys: list[str] | None = None) -> None:
        self.keys = keys  # every key asked for, dotted (for `config_keys`)
        if data is None:
            data = {}
        if not isinstance(data, dict):
            if not where:
                raise ConfigError(
                    f"config: expected a mapping of keys at the top level, but got {_show(data)}"
                )
            raise _fail(where, "a mapping of keys", data)
        self.data: dict[object, object] = data
        self.where = where
        self.known: list[str] = []

    def _key(self, key: str) -> str:
        self.known.append(key)
        full = f"{self.where}.{key}" if self.where else key
        if self.keys is not None:
            self.keys.append(full)
        return full

    def integer(self, key: str, default: int, lo: int, hi: int) -> int:
        full = self._key(key)
        value = self.data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise _fail(full, f"an integer {lo}..{hi}", value)
        return value

    def optional_integer(self, key: str, default: int | None, lo: int, hi: int) -> int | None:
        if self.data.get(key, default) is None:
            self._key(key)
            return None
        return self.integer(key, 0 if default is None else default, lo, hi)

    def number(
        self,
        key: str,
        default: float | None,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        optional: bool = False,
    ) -> float | None:
        full = self._key(key)
        value = self.data.get(key, default)
        if value is None and optional:
            return None
        expected = "a number " + _range_text(lo, hi, lo_open)
        if optional:
            expected += " or null"
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(full, expected, value)
        number = float(value)
        if (
            math.isnan(number)
            or (math.isinf(number) and hi != math.inf)  # .inf only where the range says so
            or (lo is not None and (number <= lo if lo_open else number < lo))
            or (hi is not None and number > hi)
        ):
            raise _fail(full, expected, value)
        return number

    def real(self, key: str, default: float, lo: float, hi: float, lo_open: bool = False) -> float:
        value = self.number(key, default, lo, hi, lo_open)
        assert value is not None
        return value

    def boolean(self, key: str, default: bool) -> bool:
        full = self._key(key)
        value = self.data.get(key, default)
        if not isinstance(value, bool):
            raise _fail(full, "true or false", value)
        return value

    def string(
        self,
        key: str,
        default: str | None,
        choices: tuple[str, ...] = (),
        optional: bool = False,
    ) -> str | None:
        full = self._key(key)
        value = self.data.get(key, default)
        if value is None and optional:
            return None
        if choices:
            if value not in choices:
                raise _fail(full, "one of " + ", ".join(choices), value)
        elif not isinstance(value, str) or not value.strip():
            raise _fail(full, "a non-empty string" + (" or null" if optional else ""), value)
        assert isinstance(value, str)
        return value

    def section(self, key: str) -> _Section:
        full = self._key(key)
        return _Section(self.data.get(key), full, self.keys)

    def done(self) -> None:
        for key in self.data:
            if key not in self.known:
                where = f"{self.where}.{key}" if self.where else str(key)
                raise ConfigError(
                    f"config: {where}: expected one of {', '.join(self.known)}, "
                    f"but got an unknown key"
                )


def _name(sec: _Section) -> Name:
    defaults = J1939Config().name
    values = {
        f: sec.integer(f, getattr(defaults, f), 0, (1 << width) - 1) for f, width in SETTABLE_FIELDS
    }
    sec.done()
    return Name(**values)


def _sources(sec: _Section) -> dict[str, int]:
    out: dict[str, int] = {}
    for key in list(sec.data):
        if key not in SOURCE_GROUPS and key not in SOURCE_SIGNALS:
            raise ConfigError(
                f"config: {sec.where}.{key}: expected one of {', '.join(SOURCE_GROUPS)} (a group) "
                f"or of {', '.join(SOURCE_SIGNALS)} (a signal), but got an unknown name"
            )
        out[str(key)] = sec.integer(str(key), 0, 0, 253)
    sec.done()
    return out


def _driveline(sec: _Section) -> tuple[float, ...]:
    """`truck.driveline`: gear_ratios (a list, first gear first), axle_ratio and wheel_radius_m,
    all or none; as engine rpm per m/s of wheel speed in each gear."""
    full = sec._key("gear_ratios")
    ratios = sec.data.get("gear_ratios")
    axle = sec.number("axle_ratio", None, 0.0, 50.0, lo_open=True, optional=True)
    radius = sec.number("wheel_radius_m", None, 0.0, 2.0, lo_open=True, optional=True)
    sec.done()
    if ratios is None and axle is None and radius is None:
        return ()
    good = (
        isinstance(ratios, list)
        and ratios
        and all(
            isinstance(r, int | float) and not isinstance(r, bool) and 0 < r < 50 for r in ratios
        )
    )
    if not good:
        raise _fail(full, "a list of gear ratios, each > 0 and < 50", ratios)
    if axle is None or radius is None:
        raise ConfigError(
            f"config: {sec.where}: expected gear_ratios, axle_ratio and wheel_radius_m together, "
            "but got only some"
        )
    assert isinstance(ratios, list)
    return gear_rpm_per_mps(tuple(float(r) for r in ratios), axle, radius)


def parse_config(data: object, keys: list[str] | None = None) -> DaemonConfig:
    """Check a parsed YAML document and build the configuration (ConfigError on any fault).
    `keys`, if given, receives every key the file may have, dotted."""
    top = _Section(data, "", keys)

    b = top.section("bus")
    d_bus = BusConfig()
    interface = b.string("interface", d_bus.interface, INTERFACES)
    channel = b.string("channel", d_bus.channel)
    bitrate = b.optional_integer("bitrate", d_bus.bitrate, 10_000, 1_000_000)
    b.done()
    assert interface is not None and channel is not None
    bus = BusConfig(interface, channel, bitrate)

    j = top.section("j1939")
    d_j = J1939Config()
    j1939 = J1939Config(
        source_address=j.integer("source_address", d_j.source_address, 0, 253),
        arbitrary_address_capable=j.boolean(
            "arbitrary_address_capable", d_j.arbitrary_address_capable
        ),
        name=_name(j.section("name")),
        max_frames_per_s=j.real("max_frames_per_s", d_j.max_frames_per_s, 1.0, 1000.0),
        request_interval_s=j.real("request_interval_s", d_j.request_interval_s, 0.0, 10.0),
        compare_tolerance_pct=j.real(
            "compare_tolerance_pct", d_j.compare_tolerance_pct, 0.0, 100.0, lo_open=True
        ),
    )
    j.done()

    t = top.section("truck")
    d_t = _profile_defaults(str(t.string("profile", TruckConfig().profile)))
    top_gear = t.integer("top_gear", d_t.top_gear, 1, 125)
    truck = TruckConfig(
        profile=d_t.profile,
        top_gear=top_gear,
        # the profile's gated gears go with its top gear; a top_gear of one's own gates it alone
        gated_gears=d_t.gated_gears if top_gear == d_t.top_gear else (),
        accel_source=str(t.string("accel_source", d_t.accel_source, ACCEL_SOURCES)),
        reference_torque_nm=t.number(
            "reference_torque_nm", d_t.reference_torque_nm, 1.0, 64255.0, optional=True
        ),
        curb_mass_kg=t.real("curb_mass_kg", d_t.curb_mass_kg, 0.0, 642550.0, lo_open=True),
        sources=_sources(t.section("sources")),
        gearbox=str(t.string("gearbox", TruckConfig.gearbox, GEARBOXES)),
        gear_rpm_per_mps=_driveline(t.section("driveline")),
        calibration=t.string("calibration", None, optional=True),
        calibrate_when_empty=t.boolean("calibrate_when_empty", False),
    )
    t.done()
    _check_calibration(truck)

    model = top.string("model", None, optional=True)
    grade_model = top.string("grade_model", None, optional=True)
    broadcast_period_s = top.real("broadcast_period_s", 1.0, 0.1, 60.0)
    status_period_s = top.real("status_period_s", 1.0, 0.1, 60.0)
    state_file = top.string("state_file", DEFAULT_STATE_FILE, optional=True)
    aggregation = _aggregation(top.section("aggregation"))
    log_level = str(top.string("log_level", "info", LOG_LEVELS))
    top.done()

    return DaemonConfig(
        bus=bus,
        j1939=j1939,
        truck=truck,
        model=model,
        grade_model=grade_model,
        broadcast_period_s=broadcast_period_s,
        status_period_s=status_period_s,
        state_file=state_file,
        aggregation=aggregation,
        log_level=log_level,
    )


def _profile_defaults(spec: str) -> TruckConfig:
    """The truck settings a truck profile implies (its top gear, gated gears and curb mass); the
    keys of the `truck` section, where given, override them."""
    from vlsd.truck.profile import load_profile  # it reads YAML with this module's checks

    try:
        profile = load_profile(spec)
    except ConfigError as exc:
        text = str(exc).removeprefix("truck profile: ")
        raise ConfigError(f"config: truck.profile: {text}") from None
    p = profile.params
    return TruckConfig(
        profile=spec,
        top_gear=p.top_gear,
        gated_gears=profile.gated_gears,
        curb_mass_kg=p.curb_mass_kg,
    )


def _check_calibration(truck: TruckConfig) -> None:
    """truck.calibration read and checked now (against the model when the daemon loads it); it
    may be missing only where the daemon is to write it (truck.calibrate_when_empty)."""
    path = truck.calibration
    if path is None:
        if truck.calibrate_when_empty:
            raise ConfigError(
                "config: truck.calibrate_when_empty: expected truck.calibration, the file to "
                "write the fit to, but got none"
            )
        return
    from vlsd.calibration import load_calibration

    if Path(path).exists():
        try:
            load_calibration(path)
        except ConfigError as exc:
            raise ConfigError(f"config: truck.calibration: {exc}") from None
        return
    if not truck.calibrate_when_empty:
        raise ConfigError(
            f"config: truck.calibration: expected a calibration file (vlsd calibrate -o FILE), "
            f"but got {path!r} (no such file)"
        )
    folder = os.path.dirname(os.path.abspath(path))
    if not os.access(folder, os.W_OK):
        raise ConfigError(
            f"config: truck.calibration: expected a file in a writable folder (the daemon "
            f"writes it), but got {path!r}"
        )


def _aggregation(sec: _Section) -> AggregateConfig | None:
    given = bool(sec.data)
    d = AggregateConfig()
    a = sec.section("activation")
    d_a = d.activation
    activation = ActivationRule(
        min_mean_pedal_pct=a.real("min_mean_pedal_pct", d_a.min_mean_pedal_pct, 0.0, 100.0),
        min_mean_accel_mps2=a.real("min_mean_accel_mps2", d_a.min_mean_accel_mps2, -5.0, 5.0),
        max_pedal_release_pct=a.real(
            "max_pedal_release_pct", d_a.max_pedal_release_pct, 0.0, 100.0
        ),
        max_grade_pct=a.real("max_grade_pct", d_a.max_grade_pct, 0.0, math.inf, lo_open=True),
    )
    a.done()
    f = sec.section("fit")
    d_f = d.fit
    fit = TripFitConfig(
        max_se_pct=f.real("max_se_pct", d_f.max_se_pct, 0.0, 100.0, lo_open=True),
        min_seconds=f.integer("min_seconds", d_f.min_seconds, 3, 100_000),
        min_gated_seconds=f.integer("min_gated_seconds", d_f.min_gated_seconds, 0, 100_000),
        min_accelerometer_share=f.real(
            "min_accelerometer_share", d_f.min_accelerometer_share, 0.0, 1.0
        ),
        speed_term=f.boolean("speed_term", d_f.speed_term),
        speed_term_seconds=f.integer("speed_term_seconds", d_f.speed_term_seconds, 3, 100_000),
        max_rotating_share=f.real("max_rotating_share", d_f.max_rotating_share, 0.0, 10.0),
        min_speed_kmh=f.real("min_speed_kmh", d_f.min_speed_kmh, 0.0, 200.0),
        wheel_max_se_pct=f.real("wheel_max_se_pct", d_f.wheel_max_se_pct, 0.0, 100.0, lo_open=True),
        wheel_settle_s=f.real("wheel_settle_s", d_f.wheel_settle_s, 0.0, 60.0),
        carry_sigmas=f.real("carry_sigmas", d_f.carry_sigmas, 0.0, 100.0),
        carry_max_se_pct=f.real("carry_max_se_pct", d_f.carry_max_se_pct, 0.0, 100.0),
    )
    f.done()
    values: dict[str, Any] = {
        "activation": activation,
        "published_from": sec.string("published_from", d.published_from, PUBLISHED_FROM),
        "fit": fit,
        "agreement_sigmas": sec.real("agreement_sigmas", d.agreement_sigmas, 0.0, 100.0),
        "agreement_max_se_pct": sec.real(
            "agreement_max_se_pct", d.agreement_max_se_pct, 0.0, 100.0
        ),
        "agreement_taper_sigmas": sec.real(
            "agreement_taper_sigmas", d.agreement_taper_sigmas, 0.0, 100.0
        ),
        "fit_floor_pct": sec.real("fit_floor_pct", d.fit_floor_pct, 0.0, 100.0),
        "network_floor_pct": sec.real("network_floor_pct", d.network_floor_pct, 0.0, 100.0),
        "network_wait_gated_s": sec.real(
            "network_wait_gated_s", d.network_wait_gated_s, 0.0, 3600.0
        ),
        "min_windows": sec.integer("min_windows", d.min_windows, 1, 1000),
        "max_spread_pct": sec.real("max_spread_pct", d.max_spread_pct, 0.0, 100.0, lo_open=True),
        "history": sec.integer("history", d.history, 1, 10_000),
        "loading_stop_s": sec.real("loading_stop_s", d.loading_stop_s, 0.0, 86400.0, lo_open=True),
        "standstill_mps": sec.real("standstill_mps", d.standstill_mps, 0.0, 5.0),
        "min_separation_s": sec.real("min_separation_s", d.min_separation_s, 0.0, 3600.0),
    }
    sec.done()
    unknown = set(values) - {f.name for f in fields(AggregateConfig)}
    assert not unknown, unknown
    if not given:
        return None  # DaemonConfig.aggregate_config() gives the defaults
    try:
        return AggregateConfig(**values)
    except ValueError as exc:
        raise ConfigError(f"config: aggregation: {exc}") from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML keeps the last)."""


def _mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict[object, object]:
    seen: set[object] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        if isinstance(key, list | dict):
            line = key_node.start_mark.line + 1
            raise ConfigError(
                f"config: expected a name as each key, but got {_show(key)} on line {line}"
            )
        if key in seen:
            mark = key_node.start_mark
            raise ConfigError(
                f"config: {key}: expected each key once, but got it again on line {mark.line + 1}"
            )
        seen.add(key)
    return dict(loader.construct_mapping(node))


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)


def config_keys() -> list[str]:
    """Every key a configuration file may have, dotted (`truck.sources`: groups, signals)."""
    keys: list[str] = []
    parse_config({}, keys)
    return keys


def load_config(path: str | os.PathLike[str]) -> DaemonConfig:
    """Read and check the configuration file."""
    return parse_config(read_yaml(path))


def read_yaml(path: str | os.PathLike[str]) -> object:
    """The YAML document of a configuration file (the daemon's, a truck profile), each key once;
    at most MAX_CONFIG_BYTES are read, so a path to /dev/zero or a huge file is refused at once."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"config: cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(
            f"config: {path}: expected a configuration file of at most {MAX_CONFIG_BYTES // 1024}"
            " KiB, but it is larger"
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config: {path}: expected UTF-8 text, but got {exc.reason}") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ConfigError(f"config: {path}: expected YAML, but got nesting too deep") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise ConfigError(f"config: {path}: not valid YAML{where}: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config: {path}: not valid YAML: {exc}") from None
    return data


def check_state_file(path: str | None) -> None:
    """Fail at start-up, not at the first converged estimate, if the state cannot be written."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ConfigError(
            f"config: state_file: expected a file in an existing folder, but got {path!r} "
            f"({folder} does not exist)"
        )
    if not os.access(folder, os.W_OK):
        raise ConfigError(
            f"config: state_file: expected a file in a writable folder, but got {path!r} "
            f"({folder} is not writable)"
        )


__all__ = [
    "BusConfig",
    "DaemonConfig",
    "J1939Config",
    "TruckConfig",
    "check_state_file",
    "config_keys",
    "load_config",
    "packaged_model_path",
    "parse_config",
    "read_yaml",
]
