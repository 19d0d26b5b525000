"""Drivers for the simulated truck: the paper's pedal manoeuvres and a speed-trace follower."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlsd.sim.truck import TruckState
from vlsd.truck import TruckParams, interpolate

# The paper's training grid (section 5): 4 initial speeds x 2 initial pedals x 11 final pedals
# x 5 ramp times = 440 manoeuvres of 10 s, run at each of 9 masses per mass range (3,960 runs).
GRID_INITIAL_SPEEDS_KMH = (60.0, 70.0, 80.0, 90.0)
GRID_INITIAL_PEDALS = (0.0, 1.0)
GRID_FINAL_PEDALS = tuple(round(0.1 * k, 1) for k in range(11))
GRID_RAMPS_S = (0.5, 1.0, 2.0, 5.0, 10.0)


@dataclass(frozen=True)
class Manoeuvre:
    """Pedal held at `initial_pedal` at t = 0, ramped linearly to `final_pedal` over `ramp_s`,
    then held until `duration_s`. Pedals are fractions 0..1."""

    initial_speed_kmh: float
    initial_pedal: float
    final_pedal: float
    ramp_s: float
    duration_s: float = 10.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.initial_speed_kmh <= 140.0):
            raise ValueError(
                f"Expected an initial speed between 0 and 140 km/h, "
                f"but got {self.initial_speed_kmh!r}."
            )
        for name in ("initial_pedal", "final_pedal"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"Expected {name} between 0 and 1, but got {value!r}.")
        if not self.ramp_s > 0.0:
            raise ValueError(f"Expected a ramp time > 0 s, but got {self.ramp_s!r}.")
        if not self.duration_s > 0.0:
            raise ValueError(f"Expected a duration > 0 s, but got {self.duration_s!r}.")

    def pedal(self, t_s: float) -> float:
        """Pedal position at `t_s` seconds into the manoeuvre."""
        if t_s <= 0.0:
            return self.initial_pedal
        if t_s >= self.ramp_s:
            return self.final_pedal
        return self.initial_pedal + (self.final_pedal - self.initial_pedal) * t_s / self.ramp_s

    @property
    def name(self) -> str:
        """A short stable label, e.g. "v60_p0_to50_r0.5"."""
        return (
            f"v{self.initial_speed_kmh:g}_p{100 * self.initial_pedal:.0f}"
            f"_to{100 * self.final_pedal:.0f}_r{self.ramp_s:g}"
        )


def training_grid(
    initial_speeds_kmh: tuple[float, ...] = GRID_INITIAL_SPEEDS_KMH,
) -> list[Manoeuvre]:
    """The paper's 440 manoeuvres, ordered by initial speed, then initial pedal, then final
    pedal, then ramp time (each ascending), so index = ((v*2 + p0)*11 + pf)*5 + ramp.
    Other initial speeds extend the grid the same way (55 manoeuvres per speed and pedal)."""
    return [
        Manoeuvre(v0, p0, pf, ramp)
        for v0 in initial_speeds_kmh
        for p0 in GRID_INITIAL_PEDALS
        for pf in GRID_FINAL_PEDALS
        for ramp in GRID_RAMPS_S
    ]


class SpeedTraceFollower:
    """A driver that follows a speed trace: feed-forward from the road loads and the trace's
    acceleration over a short preview, plus PI on the speed error, with anti-windup.

    The pedal comes first; the service brake only when the engine brake (pedal 0) cannot slow
    the truck enough. `mass_kg` is the mass the driver assumes for the feed-forward (default:
    half-laden); the PI absorbs the difference to the true mass.
    """

    def __init__(
        self,
        t_s: np.ndarray,
        speed_mps: np.ndarray,
        params: TruckParams,
        *,
        mass_kg: float | None = None,
        preview_s: float = 1.0,
        kp_per_s: float = 1.0,
        ki_per_s2: float = 0.15,
    ) -> None:
        t = np.asarray(t_s, dtype=float)
        v = np.asarray(speed_mps, dtype=float)
        if t.ndim != 1 or t.shape != v.shape or len(t) < 2:
            raise ValueError(
                "Expected t_s and speed_mps as 1-D arrays of one length (at least 2), "
                f"but got shapes {t.shape} and {v.shape}."
            )
        if not np.all(np.diff(t) > 0.0):
            raise ValueError("Expected strictly increasing t_s, but got a trace that is not.")
        if not preview_s > 0.0:
            raise ValueError(f"Expected a preview > 0 s, but got {preview_s!r}.")
        self.params = params
        self.mass_kg = (
            float(mass_kg)
            if mass_kg is not None
            else 0.5 * (params.curb_mass_kg + params.max_laden_mass_kg)
        )
        self.preview_s = preview_s
        self.kp = kp_per_s
        self.ki = ki_per_s2
        self._t = [float(x) for x in t]
        self._v = [float(x) for x in v]
        self._integral = 0.0
        self._last_t: float | None = None
        self._roll_n = params.rolling_resistance_coefficient(self.mass_kg) * (
            self.mass_kg * params.gravity_mps2
        )
        self._k_aero = 0.5 * params.air_density_kgpm3 * params.cda_m2
        self._brake_n = params.brake_decel_max_mps2 * self.mass_kg
        self.integral_limit_mps2 = 1.0

    def speed_at(self, t_s: float) -> float:
        """The trace's speed at `t_s` (linear interpolation, held beyond its ends)."""
        return interpolate(self._t, self._v, t_s)

    def __call__(self, t_s: float, state: TruckState) -> tuple[float, float]:
        """(pedal, brake) for the truck in `state` at `t_s`."""
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        p = self.params
        v = state.speed_mps
        v_ref = self.speed_at(t_s)
        v_ahead = self.speed_at(t_s + self.preview_s)
        if v_ref <= 0.0 and v_ahead <= 0.0:
            # The trace stands: brake to a stop and hold.
            self._integral = 0.0
            return 0.0, 0.3 if v < 0.5 else 0.6
        error = v_ref - v
        a_ff = (v_ahead - v_ref) / self.preview_s
        a_cmd = a_ff + self.kp * error + self.ki * self._integral
        gear = state.gear
        locked = state.clutch_engaged
        m_eq = self.mass_kg + p.rotating_mass_kg(gear if locked else None)
        f_need = m_eq * a_cmd + self._k_aero * v * v + (self._roll_n if v > 0.0 else 0.0)
        if locked:
            f_zero = p.drive_force_n(gear, v, 0.0)
            f_full = p.drive_force_n(gear, v, 1.0)
        else:
            # Clutch open or slipping: think of the engine at the speed it would turn in gear.
            v_eng = max(v, p.idle_rpm / p.engine_rpm_at(1.0, gear))
            f_zero = -p.axle_loss(0.0) * p.final_drive / p.wheel_radius_m
            f_full = p.drive_force_n(gear, v_eng, 1.0)
        if f_need >= f_zero:
            span = f_full - f_zero
            pedal = (f_need - f_zero) / span if span > 1.0 else 1.0
            brake = 0.0
        else:
            pedal = 0.0
            brake = (f_zero - f_need) / self._brake_n
        pedal = min(1.0, max(0.0, pedal))
        brake = min(1.0, max(0.0, brake))
        # Anti-windup: no integration while shifting (the pedal does nothing then) or with
        # an actuator saturated in the direction of the error.
        saturated = (pedal >= 1.0 and error > 0.0) or (brake >= 1.0 and error < 0.0)
        if not state.shifting and not saturated:
            limit = self.integral_limit_mps2 / self.ki if self.ki > 0.0 else 0.0
            self._integral = min(limit, max(-limit, self._integral + error * dt))
        return pedal, brake
