"""`vlsd simulate`: a simulated truck writing real J1939 traffic to a log or onto a bus."""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from vlsd.bus import open_bus
from vlsd.cli import add_truck_option, require_extra
from vlsd.dataset import range_masses
from vlsd.errors import UsageError, check_writable
from vlsd.progress import Progress
from vlsd.sim.drivers import Manoeuvre, training_grid
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import play, supported_suffix, write_log
from vlsd.sim.road import parse_road
from vlsd.sim.scenario import TRUTH_COLUMNS, CycleRun, ManoeuvreRun, Run, RunSpec
from vlsd.sim.traffic import QUIRKS
from vlsd.sim.truck import Truck
from vlsd.sim.wind import parse_wind
from vlsd.truck.profile import TruckProfile, load_profile

SCENARIOS = ("cycle", "manoeuvre", "grid", "fleet")
T = TypeVar("T")


def add_bus_options(parser: argparse.ArgumentParser) -> None:
    """Bus options as python-can's own tools spell them."""
    parser.add_argument("-i", "--interface", help="python-can interface (socketcan, virtual, ...)")
    parser.add_argument("-c", "--channel", help="bus channel, e.g. vcan0")
    parser.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s")


SCENARIO_HELP = {
    "cycle": "the tailored WLTC class 2 (1,606 s) at one mass",
    "manoeuvre": "one manoeuvre of the training grid: a pedal ramp from a set speed",
    "grid": "the paper's training grid for one mass range: 9 masses x 440 manoeuvres",
    "fleet": "N trucks x M days of logs with their known masses (masses.csv)",
}


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate a truck and write its J1939 traffic",
        description="Simulate a truck (--truck; default the class-2 reference truck) and write "
        "its J1939 traffic to a log "
        "(format by suffix; candump -L for .log) with FILE.truth.csv beside it, "
        "or send it onto a bus in real time. `vlsd simulate SCENARIO --help` for each.",
    )
    scenarios = p.add_subparsers(dest="scenario", metavar="SCENARIO")
    scenarios.required = True
    for name in SCENARIOS:
        s = scenarios.add_parser(name, help=SCENARIO_HELP[name], description=SCENARIO_HELP[name])
        s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
        if name == "fleet":
            _add_fleet_options(s)
        else:
            _add_truck_options(s, name)
        s.set_defaults(func=_do_simulate)


def _add_fleet_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", help="folder: a day's log per truck, masses.csv")
    p.add_argument("--trucks", type=int, default=3, help="trucks in the fleet")
    p.add_argument("--days", type=int, default=2, help="days of logs per truck")
    add_truck_option(p)


def _add_truck_options(p: argparse.ArgumentParser, scenario: str) -> None:
    """The options of one truck's runs (cycle, manoeuvre, grid)."""
    if scenario == "grid":
        p.add_argument("-o", "--output", help="folder for the runs and their index.csv")
    else:
        p.add_argument(
            "--mass-kg", type=float, help="vehicle mass (the profile's curb mass + load)"
        )
        p.add_argument("-o", "--output", help="log file (format by suffix)")
        add_bus_options(p)
        p.add_argument("--rate", type=float, default=1.0, help="bus playback speed (1 = real time)")
    add_truck_option(p)
    p.add_argument("--background", action="store_true", help="add unrelated traffic")
    p.add_argument(
        "--gearbox",
        choices=("manual", "automated", "torque_converter"),
        default=None,
        help="clutch switch in CCVS1 (manual), none (automated: ETC1 driveline engaged), or "
        "a torque converter's lockup in ETC1 (torque_converter); default: the profile's",
    )
    p.add_argument(
        "--quirks",
        metavar="LIST",
        default="",
        help="bus quirks of real trucks, comma-separated: " + ", ".join(QUIRKS),
    )
    p.add_argument(
        "--torque-error-pct",
        type=float,
        default=0.0,
        help="the engine's torque estimate (EEC1 SPN 513) reads this many %% high (negative: "
        "low), a fixed gain error on top of the simulator's operating-point map error",
    )
    p.add_argument("--no-vdc2", action="store_true", help="a truck without ESC (no VDC2)")
    p.add_argument("--no-accs", action="store_true", help="no ACCS group")
    p.add_argument("--grade-pct", type=float, default=0.0, help="constant road grade in %%")
    p.add_argument("--wind-mps", type=float, default=0.0, help="head wind in m/s")
    p.add_argument(
        "--road",
        metavar="SPEC",
        help="road profile: flat, grade:G (%%), hills:A:L (amplitude %%, wavelength m), "
        "pass:G[:L] (climb and descent at G %%, each L m), or FILE.csv "
        "(distance_m,grade_pct or distance_m,altitude_m); seeded by --seed",
    )
    p.add_argument(
        "--wind",
        metavar="SPEC",
        help="wind: calm, head:V, tail:V (m/s), or gusts:MEAN:SIGMA[:TAU] (head wind MEAN m/s "
        "with first-order Gauss-Markov gusts of sd SIGMA m/s, time constant TAU s, default 2)",
    )
    p.add_argument("--ec1-length", type=int, default=40, help="EC1 payload size (34, 39, 40)")
    if scenario == "manoeuvre":
        p.add_argument(
            "--initial-speed-kmh", type=float, default=80.0, help="speed held before the ramp"
        )
        p.add_argument("--initial-pedal-pct", type=float, default=0.0, help="pedal before it")
        p.add_argument("--final-pedal-pct", type=float, default=100.0, help="pedal after it")
        p.add_argument("--ramp-s", type=float, default=1.0, help="the ramp's duration")
    if scenario == "grid":
        p.add_argument(
            "--range-t",
            type=int,
            choices=(1, 2, 3, 4),
            default=4,
            help="mass range R_i, the profile's i-th (class2-rigid: [curb, curb + i] t, "
            "class5-tractor: [curb, curb + 6 i] t); 9 masses x 440 manoeuvres",
        )
        p.add_argument("--format", default="log", help="log suffix for grid runs (log, blf, ...)")


def _road_and_wind(
    args: argparse.Namespace, seed: int
) -> tuple[Callable[[float], float] | None, float, Callable[[float], float] | None]:
    """(grade of distance, constant head wind, varying head wind) from --road/--wind or the
    older --grade-pct/--wind-mps."""
    for flag, spec, older, value in (
        ("--road", args.road, "--grade-pct", args.grade_pct),
        ("--wind", args.wind, "--wind-mps", args.wind_mps),
    ):
        if spec is not None and value:
            raise UsageError(
                f"{flag}: expected either {flag} or {older}, but got both ({spec!r} and {value:g})"
            )
    grade: Callable[[float], float] | None = None
    if args.road is not None:
        grade = _parsed("--road", parse_road, args.road, seed)
    elif args.grade_pct:
        grade_rad = math.atan(args.grade_pct / 100.0)
        grade = lambda _d: grade_rad  # noqa: E731
    if args.wind is None:
        return grade, args.wind_mps, None
    wind = _parsed("--wind", parse_wind, args.wind, seed)
    return (grade, wind, None) if isinstance(wind, float) else (grade, 0.0, wind)


def _parsed(flag: str, parse: Callable[[str, int], T], spec: str, seed: int) -> T:
    """`parse(spec, seed)`, its ValueError a usage error naming `flag`."""
    try:
        return parse(spec, seed)
    except ValueError as exc:
        raise UsageError(f"{flag}: {exc}") from None


def _spec(args: argparse.Namespace, truck: TruckProfile, mass_kg: float, seed: int) -> RunSpec:
    grade, wind_mps, wind = _road_and_wind(args, seed)
    quirks = tuple(q for q in args.quirks.split(",") if q)
    unknown = [q for q in quirks if q not in QUIRKS]
    if unknown:
        raise UsageError(f"--quirks: expected among {', '.join(QUIRKS)}, but got {unknown[0]}")
    if not -50.0 <= args.torque_error_pct <= 50.0:
        raise UsageError(
            f"--torque-error-pct: expected -50..50 %, but got {args.torque_error_pct:g}"
        )
    try:
        sensors = SensorConfig(
            torque_gain=1.0 + args.torque_error_pct / 100.0,
            gearbox=args.gearbox or truck.gearbox,
            vdc2=not args.no_vdc2,
            accs=not args.no_accs,
            ec1_length=args.ec1_length,
            quirks=quirks,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        Truck(truck.params, mass_kg)
    except ValueError as exc:
        raise UsageError(f"--mass-kg: {exc}") from None
    try:
        Truck(truck.params, mass_kg, wind_mps=wind_mps)
    except ValueError as exc:
        raise UsageError(f"{'--wind' if args.wind else '--wind-mps'}: {exc}") from None
    return RunSpec(
        mass_kg=mass_kg,
        seed=seed,
        params=truck.params,
        sensors=sensors,
        background=args.background,
        grade=grade,
        wind_mps=wind_mps,
        wind=wind,
    )


def _do_simulate(args: argparse.Namespace) -> int:
    if args.scenario == "fleet":
        from vlsd.fleet.simulate import write_fleet

        truck = load_profile(args.truck)
        return write_fleet(args.output, args.trucks, args.days, args.seed, truck)
    truck = load_profile(args.truck)
    if args.scenario == "grid":
        return _do_grid(args, truck)
    if args.mass_kg is None:
        raise UsageError("--mass-kg is required: expected the vehicle mass in kg, e.g. 9000")
    mf4 = Path((args.output or "").lower().removesuffix(".gz")).suffix == ".mf4"
    if mf4 and not args.interface:
        require_extra("asammdf", f"writing {args.output} (MF4)")
    spec = _spec(args, truck, args.mass_kg, args.seed)
    run: Run
    if args.scenario == "cycle":
        run = CycleRun(spec)
    else:
        m = Manoeuvre(
            args.initial_speed_kmh,
            args.initial_pedal_pct / 100.0,
            args.final_pedal_pct / 100.0,
            args.ramp_s,
        )
        run = ManoeuvreRun(spec, m)
    if args.interface:
        if args.rate <= 0:
            raise UsageError(f"--rate: expected a positive speed factor, but got {args.rate}")
        with open_bus(args.interface, args.channel, args.bitrate) as bus:
            n = play(bus, run.frames(), args.rate)
        print(f"sent {n} frames to {args.interface} {args.channel}", file=sys.stderr)
        return 0
    if not args.output:
        raise UsageError("expected -o FILE.log or --interface/--channel for a bus")
    supported_suffix(args.output)
    check_writable(args.output)
    n = write_log(args.output, run.frames(), run.truth, TRUTH_COLUMNS)
    print(f"wrote {n} frames to {args.output}", file=sys.stderr)
    return 0


def _do_grid(args: argparse.Namespace, truck: TruckProfile) -> int:
    if not args.output:
        raise UsageError("grid: expected -o FOLDER for the runs")
    if args.format.lower().lstrip(".") == "mf4":
        require_extra("asammdf", "--format mf4")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(str(out / "index.csv"))
    manoeuvres = training_grid()
    # the paper's 9 masses over the profile's R_i (class-2: [6.8, 6.8 + i] t, as the paper's)
    load_t = truck.protocol_ranges()[args.range_t - 1]
    masses = range_masses(load_t, curb_kg=truck.params.curb_mass_kg)
    rows = []
    with Progress(len(masses) * len(manoeuvres), f"R{args.range_t} grid") as bar:
        for i, mass in enumerate(masses):
            for j, m in enumerate(manoeuvres):
                seed = args.seed * 1_000_003 + i * 1000 + j
                run = ManoeuvreRun(_spec(args, truck, mass, seed), m)
                name = f"m{i}_{j:03d}.{args.format}"
                write_log(out / name, run.frames(), run.truth, TRUTH_COLUMNS)
                rows.append(
                    (
                        name,
                        mass,
                        seed,
                        m.initial_speed_kmh,
                        m.initial_pedal,
                        m.final_pedal,
                        m.ramp_s,
                    )
                )
                bar.update()
    with open(out / "index.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            (
                "file",
                "mass_kg",
                "seed",
                "initial_speed_kmh",
                "initial_pedal",
                "final_pedal",
                "ramp_s",
            )
        )
        w.writerows(rows)
    print(f"wrote {len(rows)} runs to {out}", file=sys.stderr)
    return 0
