"""The gate: the conditions a 10 Hz sample must meet to enter a window, for each gearbox kind.

Every sample needs fresh, valid values of the REQUIRED signals and a reference torque, the
driveline closed, the top gear (or one of the configured `gears`), the brake released and a
speed within the window of the paper's data (60-95 km/h by default). "Driveline closed" depends
on the gearbox (SAE J1939-71):

- manual: the CCVS1 clutch switch (SPN 598) released;
- amt (automated manual): ETC1 driveline engaged (SPN 560) and no shift in process (SPN 574);
- torque_converter (e.g. Allison): ETC1 torque converter lockup engaged (SPN 573) and no shift
  in process (SPN 574): only a locked converter passes the engine's torque without slip;
- auto: from what the bus offers: the clutch switch while it is valid, else the lockup state
  once any ETC1 has carried it (a torque-converter gearbox), else driveline engaged.

The gear comes from ETC2's current gear (SPN 523) for every kind, checked against the engine
speed over wheel speed ratio where the gears' ratios are configured (`gear_rpm_per_mps`).

`Gate.check` returns every failing condition of a sample, in the order of REASONS (the first
is "the" reason, counted in `rejections`; all of them are counted in `conditions`).
"""

from __future__ import annotations

from vlsd.pipeline.config import GEAR_RATIO_TOLERANCE, GEARBOXES, PipelineConfig
from vlsd.pipeline.signals import Signal, Signals

MIN_RATIO_SPEED_MPS = 3.0  # below this the wheel speed is too coarse to check a gear by

# Signals every accepted sample needs, in the order their trouble is reported.
REQUIRED = (
    "speed_mps",
    "accel_mps2",
    "engine_speed_rpm",
    "actual_torque_pct",
    "pedal_pct",
    "brake_switch",
    "current_gear",
)

# The gate's per-sample reasons, in the order of their VlsdMainRejection codes 1..8 (vlsd.publish).
REASONS = (
    "stale",  # a required signal older than its staleness limit (reason names the signal)
    "invalid",  # a required signal "not available" or in error (names the signal)
    "no_reference_torque",  # no EC1 yet and none configured
    "clutch_open",  # the driveline is open: clutch, shift, or torque converter not locked up
    "not_top_gear",
    "braking",
    "speed_low",
    "speed_high",
)

# The signals that close the driveline, per gearbox kind, with the value each must hold.
DRIVELINE = {
    "manual": (("clutch_switch", 0.0),),
    "amt": (("driveline_engaged", 1.0), ("shift_in_process", 0.0)),
    "torque_converter": (("lockup_engaged", 1.0), ("shift_in_process", 0.0)),
}


class Gate:
    def __init__(self, config: PipelineConfig, signals: Signals) -> None:
        self.config = config
        self.signals = signals
        self._gears = frozenset(config.gated_gears)
        self._min_mps = config.min_speed_kmh / 3.6
        self._max_mps = config.max_speed_kmh / 3.6

    def gearbox(self, t: float) -> str:
        """The gearbox kind whose rule applies at t (configured, or read from the bus)."""
        kind = self.config.gearbox
        if kind != "auto":
            return kind
        sig = self.signals
        if sig.fresh("clutch_switch", t) is None:
            return "manual"
        if sig.by_name["lockup_engaged"].valid_from:
            return "torque_converter"
        return "amt"

    def check(self, t: float, has_reference_torque: bool) -> list[str]:
        """Every condition the sample at t fails (empty: it passes). A value is judged only
        where it is fresh: a stale gear is "stale:current_gear", not also "not_top_gear"."""
        sig = self.signals
        failing: list[str] = []
        unknown: set[str] = set()
        for name in REQUIRED:
            reason = sig.fresh(name, t)
            if reason is not None:
                failing.append(reason)
                unknown.add(name)
        if "accel_mps2" not in unknown and sig.accel_implausible(t):
            failing.append("implausible:accel_mps2")
        if not has_reference_torque:
            failing.append("no_reference_torque")
        values = sig.by_name
        open_ = False
        before_driveline = len(failing)
        for name, wanted in DRIVELINE[self.gearbox(t)]:
            reason = sig.fresh(name, t)
            if reason is not None:
                failing.append(reason)
            elif values[name].value != wanted:
                open_ = True
        if open_:
            failing.append("clutch_open")
        if "current_gear" not in unknown and round(values["current_gear"].value) not in self._gears:
            failing.append("not_top_gear")
        closed = not open_ and len(failing) == before_driveline
        known = not unknown & {"current_gear", "engine_speed_rpm", "speed_mps"}
        if closed and known and not self._gear_matches(values):
            failing.append("implausible:current_gear")
        if "brake_switch" not in unknown and values["brake_switch"].value != 0.0:
            failing.append("braking")
        if "speed_mps" not in unknown:
            speed = values["speed_mps"].value
            if speed < self._min_mps:
                failing.append("speed_low")
            elif speed > self._max_mps:
                failing.append("speed_high")
        return failing

    def _gear_matches(self, values: dict[str, Signal]) -> bool:
        """With the driveline closed: the engine turns as the gear's ratio says (where known)."""
        k = self.config.gear_rpm_per_mps
        gear = round(values["current_gear"].value)
        speed = values["speed_mps"].value
        if not k or not 1 <= gear <= len(k) or speed < MIN_RATIO_SPEED_MPS:
            return True
        expected = k[gear - 1] * speed
        return abs(values["engine_speed_rpm"].value - expected) <= GEAR_RATIO_TOLERANCE * expected


__all__ = ["DRIVELINE", "GEARBOXES", "REASONS", "REQUIRED", "Gate"]
