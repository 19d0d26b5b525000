"""`vlsd simulate fleet`: N trucks x M days of candump logs with their known masses.

A day is one log: the truck powers up, drives a few trips (each a short run in top gear on the
highway, between standstills), is loaded at a loading stop between them (a standstill with the
parking brake set for longer than the aggregator's `loading_stop_s`) and has one break with the
engine off (the logger goes quiet: a power cycle, the load unchanged). Each truck's engine claims
its address with a NAME of its own, so `vlsd fleet` tells the trucks apart. One truck is loaded
above its maximum laden mass. Every truck is one truck profile's (`--truck`; default the class-2
reference truck).
"""

from __future__ import annotations

import csv
import random
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vlsd.fleet.table import MASSES_COLUMNS
from vlsd.fleet.trips import name_label
from vlsd.j1939.ids import PGN_ADDRESS_CLAIMED
from vlsd.j1939.name import Name
from vlsd.sim.cycle import SpeedTrace
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import write_log
from vlsd.sim.scenario import DEFAULT_START_S, DT_S, CycleRun, RunSpec
from vlsd.sim.traffic import ECU_NAMES, ENGINE, Frame
from vlsd.truck import REFERENCE_TRUCK

if TYPE_CHECKING:
    from vlsd.truck.profile import TruckProfile

DAY_S = 86_400.0
BREAK_S = 1_800.0  # the engine-off break within a day: a power cycle in the log
LOADING_S = 75.0  # the standstill before a loading stop's end (parking brake on after 2 s)
HALT_S = 10.0  # the standstill before the engine goes off
# The simulated trucks are plated at 10 t (the reference truck's own 11.99 t lies above the
# shipped networks' 6.8-10.8 t range, where no estimate reaches), one carries 500 kg too many.
MAX_LADEN_KG = 10_000.0
OVERLOAD_KG = 500.0
PLATED_SHARE = 4 / 5  # of the protocol's load range above curb: 6.8 + 3.2 = 10 t for class 2

# One trip's speed trace (km/h at t s): away from the kerb through the gears, a firm pull in top
# gear from 62 to 88 km/h (the windows the estimator uses), and a stop. The standstill that ends
# it is appended per trip: a loading stop, or a short halt before the engine goes off.
TRIP_KNOTS = ((0.0, 0.0), (35.0, 62.0), (45.0, 62.0), (75.0, 88.0), (85.0, 88.0), (115.0, 0.0))


@dataclass(frozen=True)
class Trip:
    """One simulated trip of a day's log."""

    mass_kg: float
    after_break: bool  # the engine was off before it (a power cycle), else a loading stop


def trip_trace(stand_s: float) -> SpeedTrace:
    """The trip's trace at 1 Hz with the closing standstill."""
    knots = np.array(TRIP_KNOTS + ((TRIP_KNOTS[-1][0] + stand_s, 0.0),))
    t_s = np.arange(0.0, knots[-1, 0] + 1.0)
    return SpeedTrace(t_s, np.interp(t_s, knots[:, 0], knots[:, 1]) / 3.6)


def engine_name(truck: int) -> Name:
    """Truck `truck`'s engine NAME: the simulator's, with an identity number of its own."""
    return Name(**{**ECU_NAMES[ENGINE].__dict__, "identity_number": 0x10000 + truck})


def truck_label(truck: int) -> str:
    """The truck as `vlsd fleet` names it from its engine's NAME."""
    return name_label(engine_name(truck).to_int())


def plated_mass_kg(profile: TruckProfile | None = None) -> float:
    """The fleet's plated mass: `PLATED_SHARE` of the profile's protocol load above its curb
    mass, so that the overloaded truck too lies within the load range its models cover
    (class-2: `MAX_LADEN_KG`, 10 t; the tractor 34.9 t)."""
    if profile is None:
        return MAX_LADEN_KG
    return profile.params.curb_mass_kg + profile.protocol_load_kg * PLATED_SHARE


def day_frames(
    truck: int, day: int, trips: list[Trip], seed: int, profile: TruckProfile | None = None
) -> Iterator[Frame]:
    """The frames of one truck's day: trips back to back, a break of silence before those
    `after_break`, each powering up with the truck's own engine NAME; the truck of `profile`
    (default: the class-2 reference truck)."""
    claim = engine_name(truck).to_bytes()
    params = REFERENCE_TRUCK if profile is None else profile.params
    sensors = SensorConfig(gearbox="manual" if profile is None else profile.gearbox)
    t0 = DEFAULT_START_S + day * DAY_S
    for i, trip in enumerate(trips):
        if i and trip.after_break:
            t0 += BREAK_S
        loading = i + 1 < len(trips) and not trips[i + 1].after_break
        trace = trip_trace(LOADING_S if loading else HALT_S)
        spec = RunSpec(trip.mass_kg, seed * 1_000_003 + i, params, sensors, start_s=t0)
        run = CycleRun(spec, trace)
        for frame in run.frames():
            t_s, can_id, data = frame
            if (can_id >> 8) & 0x3FF00 == PGN_ADDRESS_CLAIMED:
                if i and not trip.after_break:
                    continue  # the engine runs on through a loading stop: no new claim
                if can_id & 0xFF == ENGINE:
                    frame = (t_s, can_id, claim)
            yield frame
        t0 += trace.duration_s + DT_S


def plan(
    trucks: int, days: int, seed: int, profile: TruckProfile | None = None
) -> list[tuple[int, int, list[Trip]]]:
    """(truck, day, trips) for every log: three trips a day, a loading stop after the first, the
    break after the second; truck 0 is overloaded on its first trip of each day."""
    rng = random.Random(seed)
    curb = REFERENCE_TRUCK.curb_mass_kg if profile is None else profile.params.curb_mass_kg
    plated = plated_mass_kg(profile)
    out = []
    for truck in range(trucks):
        for day in range(days):
            masses = [round(rng.uniform(curb + 500.0, plated - 300.0), -1) for _ in range(2)]
            if truck == 0:
                masses[0] = plated + OVERLOAD_KG
            trips = [Trip(masses[0], False), Trip(masses[1], False), Trip(masses[1], True)]
            out.append((truck, day, trips))
    return out


def log_name(truck: int, day: int) -> str:
    return f"truck{truck:03d}-day{day + 1:02d}.log"


def simulate_fleet(
    folder: str | Path,
    trucks: int,
    days: int,
    seed: int = 0,
    progress: object = None,
    profile: TruckProfile | None = None,
) -> Path:
    """Write the logs and `masses.csv` (the `vlsd fleet replay --masses` table) into `folder`;
    returns the CSV's path. `progress`: a `vlsd.progress.Progress`, updated per log; `profile`:
    the trucks' (default: the class-2 reference truck)."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    plated = plated_mass_kg(profile)
    for truck, day, trips in plan(trucks, days, seed, profile):
        name = log_name(truck, day)
        day_seed = seed * 7919 + truck * 101 + day
        write_log(out / name, day_frames(truck, day, trips, day_seed, profile))
        label = truck_label(truck)
        for k, trip in enumerate(trips, start=1):
            rows.append((name, k, label, trip.mass_kg, plated))
        if progress is not None:
            progress.update()  # type: ignore[attr-defined]
    masses = out / "masses.csv"
    with open(masses, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(MASSES_COLUMNS)
        w.writerows(rows)
    return masses


def write_fleet(
    output: str | None, trucks: int, days: int, seed: int, profile: TruckProfile | None = None
) -> int:
    """`vlsd simulate fleet`: the logs and masses.csv into `output`, with a progress bar."""
    from vlsd.errors import UsageError
    from vlsd.progress import Progress

    if not output:
        raise UsageError("fleet: expected -o FOLDER for the logs")
    if trucks < 1 or days < 1:
        raise UsageError(f"fleet: expected --trucks and --days >= 1, but got {trucks} and {days}")
    with Progress(trucks * days, "fleet") as bar:
        masses = simulate_fleet(output, trucks, days, seed, bar, profile)
    print(f"wrote {trucks * days} logs and {masses} to {output}", file=sys.stderr)
    return 0
