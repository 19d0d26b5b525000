"""One simulated run: a truck of a given mass, a driver, its ECUs and their bus traffic.

`Run.frames()` yields the bus frames in time order and fills `Run.truth` (10 Hz) as it goes.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from vlsd.j1939.codec import Codec
from vlsd.sim.cycle import TEST_WINDOWS, SpeedTrace, tailored_wltc
from vlsd.sim.drivers import Manoeuvre, SpeedTraceFollower
from vlsd.sim.ecu import Ecus, SensorConfig
from vlsd.sim.traffic import Frame, Traffic
from vlsd.sim.truck import Truck, TruckState
from vlsd.truck import REFERENCE_TRUCK, TruckParams

DT_S = 0.01
TRUTH_EVERY = 10  # truth rows at 10 Hz
# Log timestamps start here, like a logger's wall clock (fixed, so a seed gives the same bytes).
DEFAULT_START_S = 1_765_000_000.0

TRUTH_COLUMNS = (
    "t_s",
    "run_t_s",
    "mass_kg",
    "speed_mps",
    "accel_mps2",
    "gear",
    "grade_rad",
    "pedal_pct",
    "brake",
    "engine_speed_rpm",
    "net_torque_nm",
    "clutch_engaged",
    "parking_brake",
    "window",
    "grade_pct",
    "wind_mps",
)


@dataclass
class RunSpec:
    """Everything that decides a run's bytes."""

    mass_kg: float
    seed: int
    params: TruckParams = REFERENCE_TRUCK
    sensors: SensorConfig = field(default_factory=SensorConfig)
    background: bool = False
    grade: Callable[[float], float] | None = (
        None  # distance (m) -> grade angle (rad), vlsd.sim.road
    )
    wind_mps: float = 0.0  # constant head wind (negative: tail wind)
    wind: Callable[[float], float] | None = None  # time (s) -> head wind (m/s), vlsd.sim.wind
    start_s: float = DEFAULT_START_S


class Run:
    """Base: physics stepping, traffic and truth; subclasses supply the driver."""

    auto_shift = True

    def __init__(self, spec: RunSpec) -> None:
        self.spec = spec
        self.rng = random.Random(spec.seed)
        self.truck = Truck(
            spec.params,
            spec.mass_kg,
            grade=spec.grade,
            wind_mps=spec.wind_mps,
            wind=spec.wind,
            auto_shift=self.auto_shift,
        )
        self.ecus = Ecus(spec.params, spec.sensors, self.rng)
        self.traffic = Traffic(
            Codec.default(), self.ecus, self.rng, DT_S, spec.start_s, spec.background
        )
        self.truth: list[tuple[object, ...]] = []

    # -- what subclasses define
    def duration_s(self) -> float:
        raise NotImplementedError

    def reset(self) -> None:
        raise NotImplementedError

    def controls(self, t_s: float, state: TruckState) -> tuple[float, float]:
        raise NotImplementedError

    def parking_brake(self, t_s: float, state: TruckState) -> bool:
        return False

    def window(self, t_s: float) -> str:
        return ""

    # -- the loop
    def frames(self) -> Iterator[Frame]:
        self.reset()
        yield from self.traffic.address_claims()
        steps = round(self.duration_s() / DT_S)
        state = self.truck.state
        for k in range(steps + 1):
            t_s = k * DT_S
            if k:
                pedal, brake = self.controls(t_s, state)
                state = self.truck.step(DT_S, pedal, brake)
            parked = self.parking_brake(t_s, state)
            if k % TRUTH_EVERY == 0:
                self._record(t_s, state, parked)
            yield from self.traffic.step(k, state, parked)

    def _record(self, t_s: float, s: TruckState, parked: bool) -> None:
        self.truth.append(
            (
                round(self.spec.start_s + t_s, 6),
                round(t_s, 3),
                self.spec.mass_kg,
                s.speed_mps,
                s.accel_mps2,
                s.gear,
                s.grade_rad,
                100.0 * s.pedal,
                s.brake,
                s.engine_speed_rpm,
                s.net_torque_nm,
                int(s.clutch_engaged and not s.shifting),
                int(parked),
                self.window(t_s),
                100.0 * math.tan(s.grade_rad),
                s.wind_mps,
            )
        )


class CycleRun(Run):
    """The truck follows a speed trace (default: the tailored WLTC class 2)."""

    def __init__(self, spec: RunSpec, trace: SpeedTrace | None = None) -> None:
        super().__init__(spec)
        self.trace = trace if trace is not None else tailored_wltc()
        self.driver = SpeedTraceFollower(self.trace.t_s, self.trace.speed_mps, spec.params)

    def duration_s(self) -> float:
        return float(self.trace.t_s[-1])

    def reset(self) -> None:
        self.truck.reset(float(self.trace.speed_mps[0]))

    def controls(self, t_s: float, state: TruckState) -> tuple[float, float]:
        return self.driver(t_s, state)

    def parking_brake(self, t_s: float, state: TruckState) -> bool:
        # The driver sets the parking brake after 2 s at a standstill that lasts 5 s or more.
        if state.speed_mps > 0.0:
            return False
        return _standing(self.trace, t_s - 2.0, t_s + 5.0)

    def window(self, t_s: float) -> str:
        for name, start, end, *_ in TEST_WINDOWS:
            if start <= t_s < end:
                return str(name)
        return ""


def _standing(trace: SpeedTrace, t_from: float, t_to: float) -> bool:
    t, v = trace.t_s, trace.speed_mps
    inside = (t >= t_from) & (t <= t_to)
    return bool(inside.any() and (v[inside] <= 0.0).all())


class ManoeuvreRun(Run):
    """One of the paper's training manoeuvres, held in one gear (default the top gear), after a
    short lead-in."""

    auto_shift = False

    def __init__(
        self,
        spec: RunSpec,
        manoeuvre: Manoeuvre,
        lead_in_s: float = 1.0,
        gear: int | None = None,
    ) -> None:
        super().__init__(spec)
        self.manoeuvre = manoeuvre
        self.lead_in_s = lead_in_s
        self.gear = spec.params.top_gear if gear is None else gear

    def duration_s(self) -> float:
        return self.lead_in_s + self.manoeuvre.duration_s

    def reset(self) -> None:
        m = self.manoeuvre
        self.truck.reset(m.initial_speed_kmh / 3.6, gear=self.gear, pedal=m.initial_pedal)

    def controls(self, t_s: float, state: TruckState) -> tuple[float, float]:
        return self.manoeuvre.pedal(max(0.0, t_s - self.lead_in_s)), 0.0
