"""`vlsd calibrate`: fit a truck's correction on its own trips of known mass (vlsd.calibration)
and write the file the daemon loads (`truck.calibration`) and `vlsd replay --calibration` takes."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from vlsd.calibration import (
    DEFAULT_FIT,
    FITS,
    MIN_MASS_SPAN,
    Calibration,
    Trip,
    collect,
    file_digest,
    fit,
    save_calibration,
)
from vlsd.cli import COMMANDS, add_truck_option, chosen_model
from vlsd.errors import DataError, UsageError, check_writable
from vlsd.logs import log_format
from vlsd.model import load_model
from vlsd.pipeline.config import PipelineConfig
from vlsd.truck.profile import check_model_profile, load_profile


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help=COMMANDS["calibrate"][1],
        description="Replay logs of one truck whose masses are known (a CSV of log,mass_kg, or "
        "logs run empty at the profile's curb mass) and fit a correction of the network's "
        "inputs (torque gain, acceleration offset) or output; print the fit with its standard "
        "errors and each log's error before and after, and write it for truck.calibration.",
    )
    p.add_argument("logs", nargs="*", metavar="LOG", help="logs whose masses --masses gives")
    p.add_argument("--masses", metavar="CSV", help="log,mass_kg per line (header optional)")
    p.add_argument("--empty", nargs="+", default=[], metavar="LOG", help="logs run empty")
    p.add_argument("-o", "--output", required=True, help="the calibration file to write")
    p.add_argument("--model", help="model file (default: the one vlsd ships for --truck)")
    add_truck_option(p)
    p.add_argument(
        "--fit",
        choices=tuple(FITS),
        default=None,
        help=f"what to fit: input (torque gain and acceleration offset), gain (torque gain "
        f"alone), output (mass gain and offset); default {DEFAULT_FIT}, or gain when all "
        "trips are at one mass",
    )
    p.add_argument(
        "--reference-torque-nm", type=float, help="engine reference torque when a log holds no EC1"
    )
    p.set_defaults(func=_do_calibrate)


def read_masses(path: str) -> dict[str, float]:
    """log -> mass_kg from a CSV (paths relative to the CSV's folder); one-line errors."""
    out: dict[str, float] = {}
    base = Path(path).parent
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise DataError(f"--masses {path}: cannot read it: {exc.strerror or exc}") from None
    for number, row in enumerate(rows, 1):
        if not row or row[0].startswith("#") or (number == 1 and row[0].strip() == "log"):
            continue
        try:
            log, mass = row[0].strip(), float(row[1])
        except (IndexError, ValueError):
            raise DataError(
                f"--masses {path}: line {number}: expected log,mass_kg, but got {','.join(row)!r}"
            ) from None
        if not 0 < mass < 1e6:
            raise DataError(f"--masses {path}: line {number}: expected a mass in kg, got {mass}")
        where = Path(log) if Path(log).is_absolute() or Path(log).exists() else base / log
        out[str(where)] = mass
    return out


def _trips_wanted(args: argparse.Namespace, curb_mass_kg: float) -> list[tuple[str, float]]:
    masses = read_masses(args.masses) if args.masses else {}
    if args.logs and not args.masses:
        raise UsageError("calibrate: expected --masses CSV for the logs given, but got none")
    wanted: list[tuple[str, float]] = []
    for log in args.logs or list(masses):
        key = next((k for k in masses if Path(k).resolve() == Path(log).resolve()), None)
        if key is None:
            raise DataError(f"calibrate: log {log}: expected its mass in {args.masses}, not found")
        wanted.append((log, masses[key]))
    wanted += [(log, curb_mass_kg) for log in args.empty]
    if not wanted:
        raise UsageError("calibrate: expected logs with --masses CSV or --empty, but got none")
    for log, _ in wanted:
        log_format(log)  # an unknown format refused before any work
        if not Path(log).is_file():
            raise DataError(f"calibrate: log {log}: no such file")
    return wanted


def _do_calibrate(args: argparse.Namespace) -> int:

    check_writable(args.output)
    profile = load_profile(args.truck)
    model_path = chosen_model(args.model, args.truck)
    model = load_model(model_path)
    check_model_profile(model.metadata, profile, f"model {model_path}")
    config = PipelineConfig.for_model(model.metadata, reference_torque_nm=args.reference_torque_nm)
    wanted = _trips_wanted(args, profile.params.curb_mass_kg)
    trips: list[Trip] = []
    for log, mass in wanted:
        trip = collect(log, mass, model, config, None)
        print(f"{log}: {mass:.0f} kg, {len(trip.windows)} used windows ({trip.distinct} distinct)")
        trips.append(trip)
    kind = args.fit or _default_fit(trips)
    result = fit(trips, model, kind)
    figures = result.figures()
    calibration = Calibration(
        **result.calibration.values(),
        model={"name": Path(model_path).name, "digest": file_digest(model_path)},
        truck_profile=profile.metadata(),
        fit=figures,
        fit_gain=result.calibration.fit_gain,
    )
    save_calibration(args.output, calibration)
    print(f"fit: {kind} on {len(trips)} logs")
    for name, value, se in zip(result.names, result.values, result.standard_errors, strict=True):
        print(f"  {name} = {value:.4f} +- {se:.4f} (standard error)")
    with_fit = sum(1 for t in trips if t.fit_mass_kg)
    if calibration.fit_gain is not None:
        print(f"  trip fit: mass gain {calibration.fit_gain:.4f} from {with_fit} logs")
    else:
        print(f"  trip fit: no gain of its own ({with_fit} logs with a fit); the terms above apply")
    print(f"  {'log':<40} {'mass kg':>8} {'before %':>9} {'after %':>8}")
    for row in result.trips:
        print(
            f"  {row['log']:<40} {row['mass_kg']:8.0f} {row['error_before_pct']:+9.2f}"
            f" {row['error_after_pct']:+8.2f}"
        )
    print(
        f"  rms error of the logs' median window: {result.rms_before_pct:.2f} % before, "
        f"{result.rms_after_pct:.2f} % after"
    )
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def _default_fit(trips: list[Trip]) -> str:
    masses = np.array([t.mass_kg for t in trips])
    one_mass = (masses.max() - masses.min()) / masses.mean() < MIN_MASS_SPAN
    return "gain" if one_mass else DEFAULT_FIT
