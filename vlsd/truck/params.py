"""What a truck is: its masses, engine curves, driveline, tyres and body, with units in the names.

Nothing here simulates or estimates: the simulator (`vlsd.sim.truck`), the RLS baseline
(`vlsd.rls`) and the model metadata all read one `TruckParams`. Dimensionless fields (ratios,
efficiencies, coefficients, shares, counts) carry no unit suffix; every other field ends in its
unit. The reference truck is VECTO's generic "Class 2 rigid truck 4x2" (European Commission /
TU Graz, EUPL-1.1) at the seed paper's 6.8 t curb mass; docs/simulator.md gives every
parameter's source. A truck profile file (`vlsd.truck.profile`, docs/trucks.md) gives a
`TruckParams` for any truck; the shipped `class2-rigid` profile is exactly `REFERENCE_TRUCK`.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

RADS_TO_RPM = 60.0 / (2.0 * math.pi)
RPM_TO_RADS = 2.0 * math.pi / 60.0


@dataclass(frozen=True)
class TruckParams:
    """A truck's parameters. Defaults: VECTO's generic Class 2 rigid truck at 6.8 t curb mass.

    Sources (see docs/simulator.md): VECTO generic vehicle data for the engine curves, gearbox,
    axle, tyres, inertias and auxiliaries; VECTO's physical constants (air density 1.188 kg/m3,
    rolling-resistance exponent 0.9); the seed paper for the curb mass.
    """

    # -- masses
    curb_mass_kg: float = 6800.0
    max_laden_mass_kg: float = 11990.0
    max_mass_kg: float = 40000.0  # the largest mass a Truck accepts (plausibility bound)
    # -- engine (6.87 l, 175 kW at 2,200 rpm)
    engine_rpm: tuple[float, ...] = (
        600.0, 800.0, 1000.0, 1200.0, 1400.0, 1600.0,
        1800.0, 2000.0, 2200.0, 2400.0, 2500.0, 2600.0,
    )  # fmt: skip
    full_load_torque_nm: tuple[float, ...] = (
        478.0, 666.0, 852.0, 956.0, 956.0, 956.0,
        895.0, 826.0, 760.0, 649.0, 566.0, 0.0,
    )  # fmt: skip
    motoring_torque_nm: tuple[float, ...] = (
        -35.0, -43.0, -49.0, -59.0, -68.0, -77.0,
        -82.0, -88.0, -99.0, -107.0, -111.0, -116.0,
    )  # fmt: skip
    idle_rpm: float = 600.0
    engine_inertia_kgm2: float = 3.565
    torque_lag_s: float = 0.15  # first-order lag of the fuelled torque fraction
    aux_power_w: float = 3500.0
    reference_torque_nm: float = 956.0  # J1939 SPN 544: the full-load curve's maximum
    # -- gearbox and axle
    gear_ratios: tuple[float, ...] = (6.7, 3.8, 2.29, 1.48, 1.0, 0.73)
    # Assumed (VECTO's generic gearbox loss maps are not reproduced here): ~2 % loss in the
    # direct gear, ~4 % in the others.
    gear_efficiency: tuple[float, ...] = (0.96, 0.96, 0.96, 0.96, 0.98, 0.96)
    # Gearbox input side (clutch disc, input shaft), lumped with the engine. Assumed.
    gearbox_inertia_kgm2: float = 0.3
    final_drive: float = 4.18
    # Axle torque loss (at the axle's input) against input torque; linear beyond the last point.
    axle_loss_input_nm: tuple[float, ...] = (0.0, 1990.0, 4919.0)
    axle_loss_nm: tuple[float, ...] = (38.0, 75.8, 134.0)
    top_gear: int = 6
    shift_time_s: float = 2.0
    # -- wheels and tyres (265/70 R19.5)
    wheel_radius_m: float = 0.421
    wheel_inertia_kgm2: float = 6.5  # per wheel
    wheel_count: int = 6
    tyre_rrc_front: float = 0.0065  # ISO rolling-resistance coefficients at the ISO load
    tyre_rrc_rear: float = 0.0075
    tyre_iso_load_n: float = 20850.0
    tyres_front: int = 2
    tyres_rear: int = 4
    front_axle_share: float = 0.4  # share of the weight on the front axle
    rrc_exponent: float = 0.9  # VECTO's beta
    # A semitrailer's axles (none on a rigid truck): their share of the combination's weight,
    # their tyres and ISO coefficient; the rear (drive) axle carries what the others do not.
    trailer_axle_share: float = 0.0
    tyres_trailer: int = 0
    tyre_rrc_trailer: float = 0.0
    tyre_iso_load_trailer_n: float = 0.0
    # -- body and environment
    cda_m2: float = 4.83
    air_density_kgpm3: float = 1.188
    gravity_mps2: float = 9.81
    # -- brakes and speed limiter
    brake_decel_max_mps2: float = 0.6 * 9.81  # service brake at input 1 (EBS: load-compensated)
    max_speed_kmh: float = 90.0  # EU speed limiter for trucks over 3.5 t
    limiter_band_kmh: float = 1.5  # fuelling falls from full to zero over this band

    def __post_init__(self) -> None:
        n = len(self.engine_rpm)
        if len(self.full_load_torque_nm) != n or len(self.motoring_torque_nm) != n:
            raise ValueError(
                f"Expected full-load and motoring curves with {n} points (one per engine_rpm), "
                f"but got {len(self.full_load_torque_nm)} and {len(self.motoring_torque_nm)}."
            )
        if any(b <= a for a, b in zip(self.engine_rpm, self.engine_rpm[1:], strict=False)):
            raise ValueError(f"Expected increasing engine_rpm, but got {self.engine_rpm}.")
        if len(self.gear_efficiency) != len(self.gear_ratios):
            raise ValueError(
                f"Expected one gear efficiency per gear ({len(self.gear_ratios)}), "
                f"but got {len(self.gear_efficiency)}."
            )
        if not 1 <= self.top_gear <= len(self.gear_ratios):
            raise ValueError(
                f"Expected top_gear in 1..{len(self.gear_ratios)}, but got {self.top_gear}."
            )
        if len(self.axle_loss_input_nm) != 3 or len(self.axle_loss_nm) != 3:
            raise ValueError(
                "Expected an axle loss table of 3 points, "
                f"but got {len(self.axle_loss_input_nm)} and {len(self.axle_loss_nm)}."
            )
        if not 0.0 < self.front_axle_share + self.trailer_axle_share < 1.0:
            raise ValueError(
                "Expected front and trailer axle shares leaving some weight on the rear axle, "
                f"but got {self.front_axle_share:g} and {self.trailer_axle_share:g}."
            )
        if self.tyres_trailer and (
            self.trailer_axle_share <= 0 or self.tyre_iso_load_trailer_n <= 0
        ):
            raise ValueError(
                "Expected a trailer axle share and tyre ISO load above 0 with trailer tyres, "
                f"but got {self.trailer_axle_share:g} and {self.tyre_iso_load_trailer_n:g} N."
            )

    # -- derived quantities (not for the hot loop)
    def rolling_resistance_coefficient(self, mass_kg: float) -> float:
        """The truck's combined rolling-resistance coefficient at `mass_kg` (VECTO's formula).

        Each axle's ISO coefficient is scaled by (tyre load / ISO load) ** (beta - 1) and the
        axles are weighted by their share of the weight (a semitrailer's axles too, if any).
        """
        weight_n = mass_kg * self.gravity_mps2
        beta = self.rrc_exponent
        s_f = self.front_axle_share
        front = s_f * self.tyre_rrc_front
        front *= (s_f * weight_n / (self.tyres_front * self.tyre_iso_load_n)) ** (beta - 1.0)
        s_r = 1.0 - s_f - self.trailer_axle_share
        rear = s_r * self.tyre_rrc_rear
        rear *= (s_r * weight_n / (self.tyres_rear * self.tyre_iso_load_n)) ** (beta - 1.0)
        if not self.tyres_trailer:
            return front + rear
        s_t = self.trailer_axle_share
        load_t = s_t * weight_n / (self.tyres_trailer * self.tyre_iso_load_trailer_n)
        return front + rear + s_t * self.tyre_rrc_trailer * load_t ** (beta - 1.0)

    def total_ratio(self, gear: int) -> float:
        """Engine revolutions per wheel revolution in `gear` (1-based)."""
        return self.gear_ratios[gear - 1] * self.final_drive

    def rotating_mass_kg(self, gear: int | None) -> float:
        """Translational equivalent of the rotating inertias; `gear=None`: clutch open."""
        r2 = self.wheel_radius_m**2
        wheels = self.wheel_count * self.wheel_inertia_kgm2
        if gear is None:
            return wheels / r2
        j_engine = self.engine_inertia_kgm2 + self.gearbox_inertia_kgm2
        return (j_engine * self.total_ratio(gear) ** 2 + wheels) / r2

    def engine_rpm_at(self, speed_mps: float, gear: int) -> float:
        """Engine speed with the clutch closed in `gear` at `speed_mps`."""
        return speed_mps / self.wheel_radius_m * self.total_ratio(gear) * RADS_TO_RPM

    def nearest_gear(self, speed_mps: float, rpm: float, gears: Sequence[int]) -> int:
        """Of `gears`, the one whose ratio best gives `rpm` at `speed_mps` (the first of them
        where the speed tells nothing)."""
        if len(gears) == 1 or not speed_mps > 0.0:
            return gears[0]
        return min(gears, key=lambda g: abs(rpm - self.engine_rpm_at(speed_mps, g)))

    def full_load_torque(self, rpm: float) -> float:
        """Full-load net torque at `rpm` (Nm), linearly interpolated, held beyond the ends."""
        return interpolate(self.engine_rpm, self.full_load_torque_nm, rpm)

    def motoring_torque(self, rpm: float) -> float:
        """Motoring (drag) net torque at `rpm` (Nm, negative)."""
        return interpolate(self.engine_rpm, self.motoring_torque_nm, rpm)

    def axle_loss(self, input_torque_nm: float) -> float:
        """Axle torque loss (Nm at the axle input) for a given input torque of either sign."""
        x, y = self.axle_loss_input_nm, self.axle_loss_nm
        t = abs(input_torque_nm)
        if t < x[1]:
            return y[0] + (y[1] - y[0]) / (x[1] - x[0]) * (t - x[0])
        return y[1] + (y[2] - y[1]) / (x[2] - x[1]) * (t - x[1])

    def drive_force_n(self, gear: int, speed_mps: float, fuel_fraction: float) -> float:
        """Force at the wheels (N) with the clutch closed, at steady engine speed.

        `fuel_fraction` 0 is fuel cut (engine brake), 1 is the full-load curve. Same equations
        as `Truck.step`; for drivers and analysis, not for the hot loop.
        """
        w = speed_mps / self.wheel_radius_m * self.total_ratio(gear)
        rpm = w * RADS_TO_RPM
        t_mot = self.motoring_torque(rpm)
        t_net = t_mot + fuel_fraction * (self.full_load_torque(rpm) - t_mot)
        t_clutch = t_net - self.aux_power_w / max(w, 1e-6)
        g = self.gear_ratios[gear - 1]
        eta = self.gear_efficiency[gear - 1]
        t_prop = t_clutch * g * eta if t_clutch > 0.0 else t_clutch * g / eta
        return (t_prop - self.axle_loss(t_prop)) * self.final_drive / self.wheel_radius_m

    def resistance_n(
        self, mass_kg: float, speed_mps: float, grade_rad: float = 0.0, wind_mps: float = 0.0
    ) -> float:
        """Aerodynamic + rolling + grade resistance (N) at `speed_mps`."""
        vr = speed_mps + wind_mps
        aero = 0.5 * self.air_density_kgpm3 * self.cda_m2 * vr * abs(vr)
        mu = self.rolling_resistance_coefficient(mass_kg)
        weight = mass_kg * self.gravity_mps2
        return aero + mu * weight * math.cos(grade_rad) + weight * math.sin(grade_rad)


REFERENCE_TRUCK = TruckParams()


def interpolate(xs: Sequence[float], ys: Sequence[float], x: float) -> float:
    """`ys` at `x`, linearly interpolated over increasing `xs`, held beyond the ends."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x) - 1
    return ys[i] + (ys[i + 1] - ys[i]) * (x - xs[i]) / (xs[i + 1] - xs[i])
