"""Pipeline settings: what the estimator sees, how often, and which samples it accepts."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from vlsd.pipeline.grade import GRADE_FEATURE, MIN_DISTANCE_M

# The network's inputs, in order, with their units in the names.
FEATURES = ("speed_mps", "accel_mps2", "engine_speed_rpm", "engine_torque_nm", "pedal_pct")

ACCEL_SOURCES = ("vdc2", "accs", "wheel")
# The gate's rule for a closed driveline (vlsd.pipeline.gate): auto reads it from the bus.
GEARBOXES = ("auto", "manual", "amt", "torque_converter")
# What the shipped models were trained on and the daemon's default: every truck has wheel speed.
DEFAULT_ACCEL_SOURCE = "wheel"

# How old a held value may get before the sample counts as stale: about three periods of the
# group that carries it on a real truck (shared design notes), but never less than 0.15 s.
DEFAULT_STALENESS_S = {
    "speed_mps": 0.35,  # CCVS1, 100 ms
    "accel_mps2": 0.15,  # VDC2 10 ms / ACCS 20 ms; derived: from CCVS1
    # VDC2 (10 ms) averaged over a sample period, besides the wheel speed's acceleration: the
    # trip fit's accelerometer and the grade input
    "sensed_mean_mps2": 0.15,
    "engine_speed_rpm": 0.15,  # EEC1, 10-20 ms
    "actual_torque_pct": 0.15,  # EEC1
    "pedal_pct": 0.25,  # EEC2, 50 ms
    "clutch_switch": 0.35,  # CCVS1
    "brake_switch": 0.35,  # CCVS1
    "driveline_engaged": 0.15,  # ETC1, 10 ms
    "lockup_engaged": 0.15,  # ETC1
    "shift_in_process": 0.15,  # ETC1
    "current_gear": 0.35,  # ETC2, 100 ms
}


# Engine speed and gear disagree when the engine turns more than this far from the speed the
# gear's ratio gives (tyre wear and load change the rolling radius by a few percent).
GEAR_RATIO_TOLERANCE = 0.15


def gear_rpm_per_mps(
    gear_ratios: tuple[float, ...], axle_ratio: float, wheel_radius_m: float
) -> tuple[float, ...]:
    """Engine rpm per m/s of wheel speed in each gear: gear ratio x axle ratio / (2 pi r) x 60."""
    return tuple(g * axle_ratio * 60.0 / (2.0 * math.pi * wheel_radius_m) for g in gear_ratios)


def wants_grade(metadata: dict[str, Any]) -> bool:
    """Whether a model file's inputs include the grade (`PipelineConfig.grade_input`)."""
    features = metadata.get("features")
    return isinstance(features, list) and GRADE_FEATURE in features


@dataclass(frozen=True)
class PipelineConfig:
    sample_rate_hz: float = 10.0
    window_s: float = 10.0
    hop_s: float = 1.0  # a new window every hop while the gate stays open
    accel_source: str = DEFAULT_ACCEL_SOURCE
    top_gear: int = 6
    # the gears the gate accepts (empty: the top gear only, the paper's rule; a truck profile's
    # `gearbox.gated_gears`, e.g. a 12-speed AMT's 11th and 12th)
    gears: tuple[int, ...] = ()
    min_speed_kmh: float = 60.0
    max_speed_kmh: float = 95.0
    reference_torque_nm: float | None = None  # fallback when no EC1 has arrived
    gap_s: float = 1.0  # silence longer than this ends everything held
    derived_accel_span_s: float = 1.0  # regression span for acceleration from wheel speed
    staleness_s: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_STALENESS_S))
    # group or signal (or "reference_torque") -> only this SA; a signal's own key wins
    sources: dict[str, int] = field(default_factory=dict)
    gearbox: str = "auto"  # the gate's driveline rule: manual, amt, torque_converter, auto
    # engine rpm per m/s of wheel speed in each gear (1, 2, ...; `gear_rpm_per_mps`): where
    # given, a gear that does not match the engine-to-wheel speed ratio is refused
    gear_rpm_per_mps: tuple[float, ...] = ()
    # Gate reasons that only flag a window instead of ending it. Evaluation uses this to judge the
    # network on the paper's T4-T6 (braking, below 60 km/h) as the paper does; never the daemon.
    flag_only: tuple[str, ...] = ()
    # A sixth input after FEATURES: the grade the accelerometer senses (vlsd.pipeline.grade),
    # for a network trained on roads with it; needs the wheel speed's acceleration and VDC2.
    grade_input: bool = False
    grade_min_distance_m: float = MIN_DISTANCE_M  # driven before the offset counts as known

    def __post_init__(self) -> None:
        if self.accel_source not in ACCEL_SOURCES:
            raise ValueError(
                f"Expected accel_source one of {', '.join(ACCEL_SOURCES)}, "
                f"but got {self.accel_source!r}."
            )
        if not 0 < self.sample_rate_hz <= 100:
            raise ValueError(
                f"Expected a sample rate in (0, 100] Hz, but got {self.sample_rate_hz}."
            )
        if self.window_len < 2 or self.hop_len < 1:
            raise ValueError(
                f"Expected a window of at least 2 samples and a hop of at least 1, but got "
                f"{self.window_s} s and {self.hop_s} s at {self.sample_rate_hz} Hz."
            )
        if self.gearbox not in GEARBOXES:
            raise ValueError(
                f"Expected gearbox one of {', '.join(GEARBOXES)}, but got {self.gearbox!r}."
            )
        if not all(isinstance(g, int) and 1 <= g <= self.top_gear for g in self.gears):
            raise ValueError(
                f"Expected gated gears in 1..{self.top_gear} (the top gear), but got {self.gears}."
            )
        if not all(math.isfinite(k) and k > 0 for k in self.gear_rpm_per_mps):
            raise ValueError(
                f"Expected positive rpm per m/s for each gear, but got {self.gear_rpm_per_mps}."
            )
        flaggable = {"braking", "speed_low", "speed_high"}
        if not set(self.flag_only) <= flaggable:
            raise ValueError(
                f"Expected flag_only reasons among {sorted(flaggable)}, but got {self.flag_only}."
            )
        if self.grade_input and self.accel_source != "wheel":
            raise ValueError(
                "Expected accel_source wheel with grade_input (the grade is the accelerometer "
                f"less the wheel speed's slope), but got {self.accel_source!r}."
            )
        if not self.min_speed_kmh < self.max_speed_kmh:
            raise ValueError(
                f"Expected min_speed_kmh < max_speed_kmh, but got {self.min_speed_kmh} and "
                f"{self.max_speed_kmh}."
            )

    @property
    def accel_from_wheel(self) -> bool:
        """The network's acceleration is the wheel speed's slope (the shipped models'): the
        accelerometer, where a truck sends one, is then read averaged over each sample period,
        for the trip fit's grade (vlsd.pipeline.signals.SENSED_MEAN)."""
        return self.accel_source == "wheel"

    @property
    def gated_gears(self) -> tuple[int, ...]:
        """The gears the gate accepts: `gears`, or the top gear alone."""
        return tuple(sorted(set(self.gears))) or (self.top_gear,)

    @property
    def window_len(self) -> int:
        return round(self.window_s * self.sample_rate_hz)

    @property
    def hop_len(self) -> int:
        return round(self.hop_s * self.sample_rate_hz)

    def gate_settings(self) -> dict[str, Any]:
        settings: dict[str, Any] = {
            "top_gear": self.top_gear,
            "min_speed_kmh": self.min_speed_kmh,
            "max_speed_kmh": self.max_speed_kmh,
            "accel_source": self.accel_source,
            "clutch": "CCVS1 clutch released, else ETC1 driveline engaged and no shift",
            "brake": "CCVS1 brake switch released",
        }
        if self.gated_gears != (self.top_gear,):  # recorded only where not the paper's rule
            settings["gears"] = list(self.gated_gears)
        return settings

    @property
    def features(self) -> tuple[str, ...]:
        """The columns of a window's `x`: FEATURES, and the grade where `grade_input`."""
        return (*FEATURES, GRADE_FEATURE) if self.grade_input else FEATURES

    def spec(self) -> dict[str, Any]:
        """What a model file must agree with to be fed by this pipeline."""
        return {
            "features": list(self.features),
            "sample_rate_hz": self.sample_rate_hz,
            "window_len": self.window_len,
            "gate": self.gate_settings(),
        }

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def for_model(cls, metadata: dict[str, Any], **overrides: Any) -> PipelineConfig:
        """The pipeline a model file was trained behind (its rate, window and gate)."""
        rate = float(metadata["sample_rate_hz"])
        gate = metadata.get("gate", {})
        settings: dict[str, Any] = {
            "sample_rate_hz": rate,
            "window_s": int(metadata["window_len"]) / rate,
            "accel_source": gate.get("accel_source", DEFAULT_ACCEL_SOURCE),
            "top_gear": gate.get("top_gear", 6),
            "gears": tuple(int(g) for g in gate.get("gears", ())),
            "min_speed_kmh": gate.get("min_speed_kmh", 60.0),
            "max_speed_kmh": gate.get("max_speed_kmh", 95.0),
            "grade_input": wants_grade(metadata),
        }
        settings.update(overrides)
        return cls(**settings)
