"""Longitudinal dynamics of a rigid truck: the seed paper's eqs (1)-(5) with an engine, a clutch
and an automated 6-speed gearbox.

The truck's parameters are a `vlsd.truck.TruckParams` (default: the reference truck, VECTO's
generic "Class 2 rigid truck 4x2" at the paper's 6.8 t curb mass; see docs/simulator.md).

Equations (flat road, clutch closed, v > 0)::

    m_eff * dv/dt = F_drive - F_brake - F_aero - F_roll - F_grade                      (1)
    F_aero  = 0.5 * rho * CdA * (v + v_wind) * |v + v_wind|                             (2)
    F_roll  = mu(m) * m * g * cos(theta)                                                (3)
    F_grade = m * g * sin(theta)                                                        (4)
    F_drive = ((T_net - P_aux / w) * g_r * eta_gear - T_axle_loss) * g_final / r        (5)
    m_eff   = m + ((J_engine + J_gearbox) * (g_r * g_final)**2 + J_wheels) / r**2

Eq (5) is the paper's (T_engine - J_eq * dw/dt) * g_r * g_final / r with the inertia term moved
to the left-hand side as the rotating-mass equivalent, plus the driveline's losses.

Engine torque follows J1939: the indicated torque (SPN 513) includes the engine's own friction,
the friction torque (SPN 514) is minus the motoring curve, and the net torque at the flywheel is
indicated - friction. The pedal commands the fuelled fraction between the motoring curve (fuel
cut: the engine brake) and the full-load curve; the fraction follows the command with a
first-order lag.

`Truck.step` is the hot loop of dataset generation (millions of steps), so it works on plain
floats and precomputed lists; no numpy inside.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass

from vlsd.truck import RADS_TO_RPM, RPM_TO_RADS, TruckParams

# The clutch closes in one step (`_engage`: engine and truck meet at a common speed), so the
# truck's speed steps. A real clutch's last slip takes a fraction of a second, and the
# accelerometer feels it: the step goes into the felt acceleration (TruckState.felt_accel_mps2)
# over this long, so that what the accelerometer senses integrates to the speed. It did not:
# on a tailored WLTC about 70 such steps, 0.01-0.6 m/s each, left the distance-weighted mean of
# the sensed acceleration less dv/dt at -4 mm/s^2, as much as the accelerometer offset's whole
# error budget (vlsd.pipeline.grade). Meanwhile the clutch is still settling
# (TruckState.clutch_settling) and the truck's controllers report the driveline open: the
# engine's torque does not carry the flywheel's share, and a gate that took those samples fed
# the trip fit a force it could not explain (its first estimate on +-1.5 % hills came at 55 s of
# gated driving instead of 23 s, vlsd evaluate's seed 0).
CLUTCH_FELT_S = 0.2

# Clutch modes.
LOCKED = 0  # clutch closed: engine speed tied to wheel speed through the gear
OPEN = 1  # clutch open: shifting, or rolling/standing in neutral; engine on its idle governor
SLIP = 2  # clutch slipping while moving off


@dataclass(slots=True)
class TruckState:
    """The truck after a step. The acceleration, the torques, the gear and the clutch flags
    are those of the step just taken; time, distance and speeds are at its end (a shift decided
    at the end of a step shows from the next one). Energies are cumulative since `reset`, in J.
    """

    t_s: float
    distance_m: float
    speed_mps: float
    accel_mps2: float
    gear: int
    clutch_engaged: bool  # clutch closed (not shifting, not slipping, not in neutral)
    shifting: bool
    engine_speed_rpm: float
    indicated_torque_nm: float  # J1939 SPN 513 sense: friction included
    friction_torque_nm: float  # J1939 SPN 514 sense: positive
    net_torque_nm: float  # indicated - friction, at the flywheel
    pedal: float  # the driver's pedal input, 0..1
    brake: float  # the driver's brake input, 0..1
    grade_rad: float
    engine_work_j: float  # net torque x engine speed
    brake_j: float  # service brake (and holding at standstill)
    aero_j: float
    roll_j: float
    grade_j: float  # negative downhill
    driveline_loss_j: float  # gearbox and axle
    aux_j: float
    clutch_loss_j: float  # slip while moving off and engaging
    wind_mps: float = 0.0  # head wind (positive) or tail wind (negative) during the step
    # this step's share of the clutch's speed steps, spread over CLUTCH_FELT_S (m/s^2)
    clutch_felt_mps2: float = 0.0

    @property
    def felt_accel_mps2(self) -> float:
        """What an accelerometer feels of the motion: the acceleration with the clutch's speed
        steps spread over CLUTCH_FELT_S."""
        return self.accel_mps2 + self.clutch_felt_mps2

    @property
    def clutch_settling(self) -> bool:
        """The clutch's last slip: a speed step still being felt. The truck's controllers report
        the driveline as not yet closed meanwhile (vlsd.sim.ecu), as a real clutch is not closed
        until it stops slipping."""
        return self.clutch_felt_mps2 != 0.0


class Truck:
    """One truck of a given mass on a straight road.

    `auto_shift=False` holds the gear (the paper's training manoeuvres run in top gear only).
    `grade(distance_m) -> rad` gives the road's slope (uphill positive); `wind_mps` is a
    constant headwind (positive) or tailwind (negative), `wind(t_s) -> m/s` a varying one (it
    replaces `wind_mps`; time since the last `reset`).
    """

    # Shift strategy: after an upshift the engine turns at least UPSHIFT_RPM (+ PEDAL term at
    # full pedal); below DOWNSHIFT_RPM (+ PEDAL term) the truck shifts down.
    UPSHIFT_RPM = 900.0
    UPSHIFT_PEDAL_RPM = 150.0
    DOWNSHIFT_RPM = 700.0
    DOWNSHIFT_PEDAL_RPM = 150.0
    UPSHIFT_HOLD_S = 0.5  # no upshift until this long after the last shift ended
    SHIFT_HOLD_S = 3.0  # no downshift until this long after the last shift ended
    LAUNCH_RPM_PER_PEDAL = 500.0  # engine speed held while moving off: idle + this x pedal
    GOVERNOR_S = 0.3  # time constant of the engine-speed governor with the clutch open
    IDLE_GOVERNOR_RPM = 100.0  # clutch closed: fuel from none to full over idle + this..idle

    def __init__(
        self,
        params: TruckParams,
        mass_kg: float,
        *,
        grade: Callable[[float], float] | None = None,
        wind_mps: float = 0.0,
        wind: Callable[[float], float] | None = None,
        auto_shift: bool = True,
    ) -> None:
        if not (params.curb_mass_kg <= mass_kg <= params.max_mass_kg) or math.isnan(mass_kg):
            raise ValueError(
                f"Expected a mass between {params.curb_mass_kg:g} and {params.max_mass_kg:g} kg, "
                f"but got {mass_kg:g}."
            )
        if not math.isfinite(wind_mps) or abs(wind_mps) > 40.0:
            raise ValueError(f"Expected a wind speed within +-40 m/s, but got {wind_mps:g}.")
        self.params = params
        self.mass_kg = float(mass_kg)
        self.grade = grade
        self.wind_mps = float(wind_mps)
        self.wind = wind
        self.auto_shift = auto_shift
        p = params
        n_gears = len(p.gear_ratios)
        r = p.wheel_radius_m
        # Precomputed for the hot loop (index 0 unused so gear numbers index directly).
        self._ratio = [0.0, *p.gear_ratios]
        self._eta = [1.0, *p.gear_efficiency]
        self._g_over_r = [0.0] + [p.total_ratio(k) / r for k in range(1, n_gears + 1)]
        self._m_locked = [0.0] + [
            self.mass_kg + p.rotating_mass_kg(k) for k in range(1, n_gears + 1)
        ]
        self._m_open = self.mass_kg + p.rotating_mass_kg(None)
        self._j_engine = p.engine_inertia_kgm2 + p.gearbox_inertia_kgm2
        self._j_wheels = p.wheel_count * p.wheel_inertia_kgm2
        self._rpm = list(p.engine_rpm)
        self._full = list(p.full_load_torque_nm)
        self._mot = list(p.motoring_torque_nm)
        self._span = [f - m for f, m in zip(self._full, self._mot, strict=True)]
        self._d_rpm = [b - a for a, b in zip(self._rpm, self._rpm[1:], strict=False)]
        self._rpm_lo = self._rpm[0]
        self._rpm_hi = self._rpm[-1]
        x, y = p.axle_loss_input_nm, p.axle_loss_nm
        self._ax0, self._ax_x1, self._ax_y1 = y[0], x[1], y[1]
        self._ax_s0 = (y[1] - y[0]) / (x[1] - x[0])
        self._ax_s1 = (y[2] - y[1]) / (x[2] - x[1])
        self._gf_over_r = p.final_drive / r
        self._k_aero = 0.5 * p.air_density_kgpm3 * p.cda_m2
        self._weight = self.mass_kg * p.gravity_mps2
        self._f_roll = p.rolling_resistance_coefficient(self.mass_kg) * self._weight
        self._f_brake_max = p.brake_decel_max_mps2 * self.mass_kg
        self._v_set = (p.max_speed_kmh + p.limiter_band_kmh / 3.0) / 3.6
        self._inv_band = 3.6 / p.limiter_band_kmh
        self._idle_w = p.idle_rpm * RPM_TO_RADS
        self._gov_w = (p.idle_rpm + self.IDLE_GOVERNOR_RPM) * RPM_TO_RADS
        self._gov_k = 1.0 / (self.IDLE_GOVERNOR_RPM * RPM_TO_RADS)
        self._top = p.top_gear
        self.reset(0.0)

    # -- energy in the moving parts
    def kinetic_energy_j(self) -> float:
        """Translational kinetic energy of the truck's mass."""
        return 0.5 * self.mass_kg * self._v * self._v

    def rotational_energy_j(self) -> float:
        """Kinetic energy of the wheels and of the engine with the gearbox input."""
        w_wheel = self._v / self.params.wheel_radius_m
        return 0.5 * (self._j_wheels * w_wheel * w_wheel + self._j_engine * self._w * self._w)

    @property
    def state(self) -> TruckState:
        return self._state

    def reset(
        self,
        speed_mps: float,
        gear: int | None = None,
        pedal: float = 0.0,
        *,
        neutral: bool = False,
    ) -> TruckState:
        """Start over at t = 0, distance 0, zero energies, steady at `speed_mps`.

        `gear=None` lets the shift strategy choose. With the clutch closed the engine's torque
        is already settled at what `pedal` asks for. `neutral=True` rolls in neutral with the
        engine idling until the next reset (coast-down tests).
        """
        if not (0.0 <= speed_mps <= 40.0):
            raise ValueError(f"Expected a speed between 0 and 40 m/s, but got {speed_mps!r}.")
        if not (0.0 <= pedal <= 1.0):
            raise ValueError(f"Expected a pedal between 0 and 1, but got {pedal!r}.")
        n_gears = len(self.params.gear_ratios)
        if gear is not None and not (1 <= gear <= n_gears):
            raise ValueError(f"Expected a gear between 1 and {n_gears}, but got {gear!r}.")
        self._t = 0.0
        self._x = 0.0
        self._v = float(speed_mps)
        self._e = [0.0] * 8  # engine, brake, aero, roll, grade, driveline, aux, clutch
        self._shift_left = 0.0
        self._since_shift = 1e9
        self._unfelt = 0.0  # the clutch's speed step not yet in the acceleration (m/s)
        self._felt_rate = 0.0  # how fast it goes in (m/s^2)
        if gear is None:
            gear = self._choose_gear(self._v, pedal)
        self._gear = gear
        self._target_gear = gear
        self._neutral = neutral
        w_in = self._v * self._g_over_r[gear]
        if w_in >= self._idle_w and not neutral:
            self._mode = LOCKED
            self._w = w_in
            self._fuel = min(pedal, self._limiter(self._v))
        else:
            self._mode = OPEN
            self._w = self._idle_w
            self._fuel = self._idle_fuel()
        self._clutch_nm = 0.0
        self._state = self._advance(0.0, pedal, 0.0)
        return self._state

    # -- helpers outside the hot path
    def _limiter(self, v: float) -> float:
        lim = (self._v_set - v) * self._inv_band
        return 0.0 if lim < 0.0 else (1.0 if lim > 1.0 else lim)

    def _idle_fuel(self) -> float:
        rpm = self.params.idle_rpm
        t_mot = self.params.motoring_torque(rpm)
        span = self.params.full_load_torque(rpm) - t_mot
        return min(1.0, max(0.0, (self.params.aux_power_w / self._idle_w - t_mot) / span))

    def _choose_gear(self, v: float, pedal: float) -> int:
        """Highest gear (up to top gear) in which the engine turns at least the upshift speed."""
        need = (self.UPSHIFT_RPM + self.UPSHIFT_PEDAL_RPM * pedal) * RPM_TO_RADS
        for k in range(self._top, 0, -1):
            if v * self._g_over_r[k] >= need:
                return k
        return 1

    def _engage(self) -> None:
        """Close the clutch: engine and truck meet at a common speed (momentum is conserved,
        the kinetic energy lost is clutch loss)."""
        g_over_r = self._g_over_r[self._gear]
        j_e = self._j_engine
        before = 0.5 * (self._m_open * self._v * self._v + j_e * self._w * self._w)
        m_locked = self._m_locked[self._gear]
        v = (self._m_open * self._v + j_e * g_over_r * self._w) / m_locked
        v = v if v > 0.0 else 0.0
        self._unfelt += v - self._v
        self._felt_rate = abs(self._unfelt) / CLUTCH_FELT_S
        self._v = v
        self._w = self._v * g_over_r
        self._e[7] += before - 0.5 * m_locked * self._v * self._v
        self._mode = LOCKED
        self._clutch_nm = 0.0

    def _start_shift(self, gear: int) -> None:
        self._target_gear = gear
        self._shift_left = self.params.shift_time_s
        self._mode = OPEN

    # -- the hot loop
    def step(self, dt_s: float, pedal: float, brake: float) -> TruckState:
        """Advance by `dt_s` seconds with the driver's `pedal` and `brake` (each 0..1)."""
        if not (0.0 < dt_s <= 0.05):
            raise ValueError(f"Expected a time step in (0, 0.05] s, but got {dt_s!r}.")
        if not (0.0 <= pedal <= 1.0):
            raise ValueError(f"Expected a pedal between 0 and 1, but got {pedal!r}.")
        if not (0.0 <= brake <= 1.0):
            raise ValueError(f"Expected a brake between 0 and 1, but got {brake!r}.")
        self._state = self._advance(dt_s, pedal, brake)
        return self._state

    def _curves(self, rpm: float) -> tuple[float, float]:
        """(motoring torque, full-load minus motoring) at `rpm`."""
        if rpm <= self._rpm_lo:
            return self._mot[0], self._span[0]
        if rpm >= self._rpm_hi:
            return self._mot[-1], self._span[-1]
        i = bisect_right(self._rpm, rpm) - 1
        u = (rpm - self._rpm[i]) / self._d_rpm[i]
        mot = self._mot
        span = self._span
        return mot[i] + u * (mot[i + 1] - mot[i]), span[i] + u * (span[i + 1] - span[i])

    def _advance(self, dt: float, pedal: float, brake: float) -> TruckState:
        """One explicit-Euler step: road loads, the driveline's force, the truck's motion, then
        the energy books and the clutch and gear decisions."""
        v = self._v
        gear = self._gear
        mode = self._mode
        theta, wind, f_roll, f_grade, f_aero = self._road_loads(v)
        f_brake = brake * self._f_brake_max
        k_lag = dt / self.params.torque_lag_s
        if mode == LOCKED:
            drive = self._locked_drive(k_lag, pedal, v, gear)
        else:
            drive = self._open_drive(k_lag, pedal, v, gear, mode)
        fuel, t_ind, t_mot, t_net, t_aux, t_clutch, f_drive, m_x = drive
        # -- integrate the truck (explicit Euler; works use the trapezoidal distance)
        f_sum = f_drive - f_aero - f_roll - f_grade - f_brake
        if v <= 0.0 and f_sum < 0.0:
            # Standing and nothing pushes hard enough: the truck stays.
            f_sum = 0.0
            f_brake = 0.0
        a = f_sum / m_x
        v_new = v + a * dt
        if v_new < 0.0:
            # Stops within this step: the brakes (or friction) hold the rest.
            a_eff = -v / dt
            v_new = 0.0
        else:
            a_eff = a
        dx = 0.5 * (v + v_new) * dt
        e = self._e
        # When the truck stops inside the step the forces did less work than their full value;
        # the difference is booked to the brakes (they hold the truck).
        e[1] += f_brake * dx + m_x * (a - a_eff) * dx
        e[2] += f_aero * dx
        e[3] += f_roll * dx
        e[4] += f_grade * dx
        w_new = self._turn_engine(dt, dx, v_new, gear, mode, t_net, t_aux, t_clutch, f_drive)
        self._t += dt
        self._x += dx
        self._v = v_new
        self._w = w_new
        self._fuel = fuel
        shifting = self._shift_left > 0.0
        if dt > 0.0:
            self._since_shift += dt
            self._update_clutch(dt, pedal, v_new)
        return TruckState(
            self._t,
            self._x,
            self._v,
            a_eff,
            gear,
            mode == LOCKED,
            shifting,
            self._w * RADS_TO_RPM,
            t_ind,
            -t_mot,
            t_net,
            pedal,
            brake,
            theta,
            e[0],
            e[1],
            e[2],
            e[3],
            e[4],
            e[5],
            e[6],
            e[7],
            wind,
            self._felt(dt) if dt > 0.0 else 0.0,
        )

    def _road_loads(self, v: float) -> tuple[float, float, float, float, float]:
        """(grade angle, head wind, rolling, grade and aerodynamic forces) at the truck's place
        and time."""
        if self.grade is not None:
            theta = self.grade(self._x)
            f_roll = self._f_roll * math.cos(theta)
            f_grade = self._weight * math.sin(theta)
        else:
            theta = 0.0
            f_roll = self._f_roll
            f_grade = 0.0
        wind = self.wind_mps if self.wind is None else self.wind(self._t)
        vr = v + wind
        f_aero = self._k_aero * vr * abs(vr)
        if v <= 0.0:
            # Standing: rolling resistance and the brakes only hold, never push back.
            f_roll = 0.0
        return theta, wind, f_roll, f_grade, f_aero

    def _axle_loss(self, t_abs: float) -> float:
        if t_abs < self._ax_x1:
            return self._ax0 + self._ax_s0 * t_abs
        return self._ax_y1 + self._ax_s1 * (t_abs - self._ax_x1)

    def _locked_drive(
        self, k_lag: float, pedal: float, v: float, gear: int
    ) -> tuple[float, float, float, float, float, float, float, float]:
        """Clutch closed: the lagged fuel fraction (pedal, speed limiter, low-idle governor) and
        the force it gives at the wheels. Returns (fuel, indicated, motoring, net, auxiliaries'
        and clutch torques, drive force, moving mass)."""
        w = self._w
        demand = pedal
        lim = (self._v_set - v) * self._inv_band
        if lim < demand:
            demand = lim if lim > 0.0 else 0.0
        if w < self._gov_w:
            # Low-idle governor: fuel rises to full as the engine sags to idle speed.
            gov = (self._gov_w - w) * self._gov_k
            if gov > demand:
                demand = gov if gov < 1.0 else 1.0
        fuel = self._fuel + (demand - self._fuel) * k_lag
        t_mot, span = self._curves(w * RADS_TO_RPM)
        t_ind = fuel * span
        t_net = t_mot + t_ind
        t_aux = self.params.aux_power_w / w
        t_cl = t_net - t_aux
        if t_cl > 0.0:
            t_prop = t_cl * self._ratio[gear] * self._eta[gear]
            t_abs = t_prop
        else:
            t_prop = t_cl * self._ratio[gear] / self._eta[gear]
            t_abs = -t_prop
        f_drive = (t_prop - self._axle_loss(t_abs)) * self._gf_over_r
        return fuel, t_ind, t_mot, t_net, t_aux, t_cl, f_drive, self._m_locked[gear]

    def _open_drive(
        self, k_lag: float, pedal: float, v: float, gear: int, mode: int
    ) -> tuple[float, float, float, float, float, float, float, float]:
        """Clutch open or slipping: the engine on its governor; the truck rolls with the gearbox
        output and axle only, plus what a slipping clutch passes. Same return as
        `_locked_drive`, the clutch torque being the slipping clutch's (0 when open)."""
        w = self._w
        t_mot, span = self._curves(w * RADS_TO_RPM)
        t_aux = self.params.aux_power_w / w
        t_slip = 0.0
        if mode == SLIP:
            w_target = self._idle_w + self.LAUNCH_RPM_PER_PEDAL * RPM_TO_RADS * pedal
            t_cmd = t_mot + pedal * span - t_aux
            if t_cmd < 0.0:
                t_cmd = 0.0
            # The clutch closes as the engine comes up to its moving-off speed.
            rise = w_target - self._idle_w
            if rise > 1.0 and w < w_target:
                t_cmd *= (w - self._idle_w) / rise if w > self._idle_w else 0.0
            self._clutch_nm += (t_cmd - self._clutch_nm) * k_lag
            t_slip = self._clutch_nm
        elif self._shift_left > 0.0:
            w_target = v * self._g_over_r[self._target_gear]
            if w_target < self._idle_w:
                w_target = self._idle_w
        else:
            w_target = self._idle_w
        t_dem = t_aux + t_slip + self._j_engine * (w_target - w) / self.GOVERNOR_S
        f_dem = (t_dem - t_mot) / span if span > 0.0 else 0.0
        f_dem = 0.0 if f_dem < 0.0 else (1.0 if f_dem > 1.0 else f_dem)
        fuel = self._fuel + (f_dem - self._fuel) * k_lag
        t_ind = fuel * span
        t_net = t_mot + t_ind
        t_prop = 0.0
        if mode == SLIP:
            t_prop = t_slip * self._ratio[gear] * self._eta[gear]
        loss = self._axle_loss(t_prop)
        if v <= 0.0 and loss > t_prop:
            loss = t_prop  # standing: axle friction only holds
        f_drive = (t_prop - loss) * self._gf_over_r
        return fuel, t_ind, t_mot, t_net, t_aux, t_slip, f_drive, self._m_open

    def _turn_engine(
        self,
        dt: float,
        dx: float,
        v_new: float,
        gear: int,
        mode: int,
        t_net: float,
        t_aux: float,
        t_clutch: float,
        f_drive: float,
    ) -> float:
        """Book the engine's, auxiliaries', driveline's and clutch's work over the step and
        return the engine speed at its end (tied to the wheels when the clutch is closed)."""
        e = self._e
        if mode == LOCKED:
            g_over_r = self._g_over_r[gear]
            e[0] += t_net * g_over_r * dx
            e[6] += t_aux * g_over_r * dx
            e[5] += t_clutch * g_over_r * dx - f_drive * dx
            return v_new * g_over_r
        w = self._w
        w_dot = (t_net - t_aux - t_clutch) / self._j_engine
        w_new = w + w_dot * dt
        w_avg_dt = 0.5 * (w + w_new) * dt
        e[0] += t_net * w_avg_dt
        e[6] += t_aux * w_avg_dt
        if mode == SLIP:
            g_over_r = self._g_over_r[gear]
            e[7] += t_clutch * (w_avg_dt - g_over_r * dx)
            e[5] += t_clutch * g_over_r * dx - f_drive * dx
        else:
            e[5] -= f_drive * dx
        return w_new

    def _felt(self, dt: float) -> float:
        """This step's share of the clutch's speed steps, as an acceleration (m/s^2)."""
        left = self._unfelt
        if left == 0.0:
            return 0.0
        step = math.copysign(min(abs(left), self._felt_rate * dt), left)
        self._unfelt = left - step
        return step / dt

    def _update_clutch(self, dt: float, pedal: float, v: float) -> None:
        """Clutch and gear decisions after a step: shift, open against stalling, engage."""
        mode = self._mode
        if self._neutral:
            return
        if mode == LOCKED:
            w = self._w
            if w < self._idle_w:
                self._mode = OPEN  # declutch before the engine stalls
                self._fuel = max(self._fuel, self._idle_fuel())
                return
            if not self.auto_shift or self._since_shift < self.UPSHIFT_HOLD_S:
                return
            gear = self._gear
            if gear < self._top:
                need = (self.UPSHIFT_RPM + self.UPSHIFT_PEDAL_RPM * pedal) * RPM_TO_RADS
                if v * self._g_over_r[gear + 1] >= need:
                    self._start_shift(self._choose_gear(v, pedal))
                    return
            if gear > 1 and self._since_shift >= self.SHIFT_HOLD_S:
                floor = (self.DOWNSHIFT_RPM + self.DOWNSHIFT_PEDAL_RPM * pedal) * RPM_TO_RADS
                if w < floor:
                    self._start_shift(min(gear - 1, self._choose_gear(v, pedal)))
            return
        if self._shift_left > 0.0:
            self._shift_left -= dt
            if self._shift_left > 1e-9:
                return
            self._shift_left = 0.0
            self._gear = self._target_gear
            self._since_shift = 0.0
        # Clutch open (a shift just ended, or neutral) or slipping: engage when the engine can
        # take it, move off when the driver asks, otherwise stay open.
        just_shifted = self._since_shift == 0.0
        if self.auto_shift and mode == OPEN and not just_shifted:
            self._gear = self._target_gear = self._choose_gear(v, pedal)
        w_in = v * self._g_over_r[self._gear]
        if mode == SLIP:
            if pedal <= 0.0:
                self._mode = OPEN
                self._clutch_nm = 0.0
            elif w_in >= self._w or w_in >= 1.02 * self._idle_w:
                self._engage()  # the idle governor takes over from the slipping clutch
            return
        if w_in >= self._idle_w:
            if just_shifted:
                self._engage()
            else:
                self._start_shift(self._gear)  # synchronise first, then engage
        elif pedal > 0.0:
            if self.auto_shift:
                self._gear = self._target_gear = 1
            self._mode = SLIP
