"""What the truck's ECUs put on the bus: the true state seen through estimates and sensors.

Turns a physics `TruckState` into the values of each J1939 group (in vlsd's feature names and
units; quantisation to J1939 resolution happens in the codec's encoder). Every error source a real
truck has and the paper's TruckMaker data may not: the engine ECU's torque estimate, sensor noise,
accelerometer bias and the gravity component it senses on a grade, switch states per gearbox kind.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from vlsd.sim.truck import TruckState
from vlsd.truck import TruckParams

GEARBOXES = ("manual", "automated", "torque_converter")


@dataclass(frozen=True)
class SensorConfig:
    """Error model of the reported signals. Defaults are our best guess of a real truck."""

    torque_map_error: float = 0.03  # amplitude of the ECU's torque-estimate error (fraction)
    torque_noise_pct: float = 0.4  # per-sample noise of SPN 513, % of reference torque
    torque_run_bias: float = 0.0  # sigma of a per-run gain error (robustness studies)
    torque_gain: float = 1.0  # a fixed gain error of the torque estimate (1.03: reads 3 % high)
    rpm_noise: float = 2.0  # rpm
    speed_noise_kmh: float = 0.05
    vdc2_noise_mps2: float = 0.05
    accs_noise_mps2: float = 0.03
    accel_bias_sigma_mps2: float = 0.02  # per-run accelerometer offset
    # "manual": CCVS1 clutch switch; "automated": switch not available, ETC1 driveline engaged;
    # "torque_converter": no clutch switch, ETC1 torque converter lockup (SPN 573)
    gearbox: str = "manual"
    vdc2: bool = True  # trucks without ESC send no VDC2
    accs: bool = True
    ec1_length: int = 40  # real engines send 34, 39 or 40 bytes
    quirks: tuple[str, ...] = ()  # bus quirks of real trucks (vlsd.sim.traffic.QUIRKS)

    def __post_init__(self) -> None:
        if self.gearbox not in GEARBOXES:
            raise ValueError(
                f"Expected gearbox one of {', '.join(GEARBOXES)}, but got {self.gearbox!r}."
            )
        if self.ec1_length not in range(9, 41):
            raise ValueError(f"Expected an EC1 length of 9..40 bytes, but got {self.ec1_length}.")
        if not 0.5 <= self.torque_gain <= 1.5:
            raise ValueError(f"Expected a torque gain of 0.5..1.5, but got {self.torque_gain}.")


def torque_map_error(rpm: float, torque_fraction: float, amplitude: float) -> float:
    """A smooth, fixed error of the ECU's torque estimate over its operating map (|e| ≤ amplitude).

    ECUs compute SPN 513 from injected fuel through calibrated maps; their error depends on the
    operating point, not on the load carried, so a network can learn part of it.
    """
    return amplitude * (
        0.6 * math.sin((rpm - 600.0) / 420.0) + 0.4 * math.cos(2.7 * torque_fraction + 0.5)
    )


class Ecus:
    """Signal values per group for one run; random errors drawn from `rng` (seeded per run)."""

    def __init__(self, params: TruckParams, config: SensorConfig, rng: random.Random) -> None:
        self.params = params
        self.config = config
        self.rng = rng
        self.ref_nm = params.reference_torque_nm
        self._g = params.gravity_mps2
        self.accel_bias = rng.gauss(0.0, config.accel_bias_sigma_mps2)
        self.torque_gain = config.torque_gain * (1.0 + rng.gauss(0.0, config.torque_run_bias))

    def _sensed_accel(self, s: TruckState, noise: float) -> float:
        # A longitudinal accelerometer senses specific force, not acceleration: dv/dt plus the
        # component of gravity along the road, g sin(grade) (uphill positive; standing on a hill
        # it reads g sin(grade)). The wheel-speed derivative sees dv/dt alone. Same g as the
        # physics, so that their difference is exactly the grade term. The clutch's speed steps
        # are felt spread over a fraction of a second (TruckState.felt_accel_mps2).
        return (
            s.felt_accel_mps2
            + self._g * math.sin(s.grade_rad)
            + self.accel_bias
            + self.rng.gauss(0, noise)
        )

    def eec1(self, s: TruckState) -> dict[str, float | None]:
        cfg = self.config
        frac = s.indicated_torque_nm / self.ref_nm
        err = torque_map_error(s.engine_speed_rpm, frac, cfg.torque_map_error)
        reported = 100.0 * frac * (1.0 + err) * self.torque_gain
        reported += self.rng.gauss(0.0, cfg.torque_noise_pct)
        demand = 100.0 * s.pedal  # driver's demand as percent of the full-load curve, roughly
        return {
            "torque_mode": 1.0 if s.pedal > 0 else 0.0,  # accelerator pedal / low idle governor
            "demand_torque_pct": demand,
            "actual_torque_pct": reported,
            "engine_speed_rpm": max(0.0, s.engine_speed_rpm + self.rng.gauss(0.0, cfg.rpm_noise)),
            "torque_control_sa": None,
        }

    def eec2(self, s: TruckState) -> dict[str, float | None]:
        load = 100.0 * max(0.0, s.net_torque_nm) / self.ref_nm
        return {
            "pedal_low_idle": 1.0 if s.pedal < 0.01 else 0.0,
            "pedal_pct": 100.0 * s.pedal,
            "engine_load_pct": load,
        }

    def eec3(self, s: TruckState) -> dict[str, float | None]:
        return {"friction_torque_pct": 100.0 * s.friction_torque_nm / self.ref_nm}

    def ec1(self) -> dict[str, float | None]:
        return {
            "idle_speed_rpm": self.params.idle_rpm,
            "idle_torque_pct": None,
            "reference_torque_nm": self.ref_nm,
        }

    def ccvs1(self, s: TruckState, parking_brake: bool) -> dict[str, float | None]:
        speed_kmh = max(0.0, s.speed_mps * 3.6 + self.rng.gauss(0.0, self.config.speed_noise_kmh))
        if self.config.gearbox == "manual":
            clutch: float | None = 0.0 if s.clutch_engaged and not s.clutch_settling else 1.0
        else:
            clutch = None
        return {
            "parking_brake": 1.0 if parking_brake else 0.0,
            "speed_mps": speed_kmh / 3.6 if s.speed_mps > 0.0 else 0.0,
            "brake_switch": 1.0 if s.brake > 0.0 else 0.0,
            "clutch_switch": clutch,
            "cruise_state": 0.0,  # off
        }

    def etc1(self, s: TruckState) -> dict[str, float | None]:
        p = self.params
        output_rpm = s.speed_mps / p.wheel_radius_m * p.final_drive * 60.0 / (2.0 * math.pi)
        engaged = s.clutch_engaged and not s.shifting and not s.clutch_settling
        # A torque converter's lockup clutch closes from second gear on, once the launch is over.
        locked = engaged and s.gear >= 2
        tc = self.config.gearbox == "torque_converter"
        return {
            "driveline_engaged": 1.0 if engaged else 0.0,
            "lockup_engaged": (1.0 if locked else 0.0) if tc else None,
            "shift_in_process": 1.0 if s.shifting else 0.0,
            "output_shaft_rpm": output_rpm,
            "clutch_slip_pct": 0.0 if engaged else 100.0,
            "input_shaft_rpm": output_rpm * p.gear_ratios[s.gear - 1] if s.gear > 0 else 0.0,
        }

    def etc2(self, s: TruckState) -> dict[str, float | None]:
        ratio = self.params.gear_ratios[s.gear - 1] if s.gear > 0 else None
        return {
            "selected_gear": float(s.gear),
            "gear_ratio": ratio,
            "current_gear": float(s.gear) if not s.shifting else 0.0,
        }

    def vdc2(self, s: TruckState) -> dict[str, float | None]:
        return {
            "lateral_accel_mps2": self.rng.gauss(0.0, 0.02),
            "accel_mps2": self._sensed_accel(s, self.config.vdc2_noise_mps2),
        }

    def accs(self, s: TruckState) -> dict[str, float | None]:
        return {
            "lateral_accel_mps2": self.rng.gauss(0.0, 0.02),
            "accel_mps2": self._sensed_accel(s, self.config.accs_noise_mps2),
        }
