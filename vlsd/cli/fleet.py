"""`vlsd fleet replay`: many logs through the estimator, one table of trips (vlsd.fleet).

Contract (outside checks call exactly this): `vlsd fleet replay PATH... -o OUT.parquet
[--workers N] [--address ADDR]` writes a Parquet table (and OUT.csv beside it) with one row per
trip and at least the columns `log` (the path as given), `trip`, `mass_kg` (null where there is
none), `status` (ok/failed) and `reason`. Exit 0 when the batch ran, whatever single logs did;
non-zero only when the batch itself cannot run. pyarrow and Ray are imported here, never by
`vlsd run`.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from typing import Any

from vlsd import models
from vlsd.aggregate import PUBLISHED_FROM
from vlsd.cli import COMMANDS, add_truck_option, chosen_model, log_config
from vlsd.errors import UsageError, check_writable

FLUSH_S = 30.0  # wall time between rewrites of the table while the batch runs


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fleet",
        help=COMMANDS["fleet"][1],
        description="Batch work on a fleet's logs.",
    )
    fleet_sub = p.add_subparsers(dest="fleet_command", metavar="COMMAND")
    fleet_sub.required = True
    r = fleet_sub.add_parser(
        "replay",
        help="replay many logs into one table of trips (Parquet and CSV)",
        description="Replay logs (candump, ASC, BLF, TRC, MF4, compressed too) through the "
        "daemon's pipeline, one row per trip (a power cycle or loading stop to the next), into "
        "a Parquet table with a CSV beside it. Logs already in the table (by content digest) are "
        "skipped, so an interrupted batch resumes.",
    )
    r.add_argument("paths", nargs="+", metavar="PATH", help="a log, folder, glob or list file")
    r.add_argument("-o", "--output", required=True, metavar="OUT.parquet", help="the table")
    r.add_argument(
        "--workers", type=_workers, default=1, help="parallel tasks (1: in this process)"
    )
    r.add_argument(
        "--address",
        help="join the Ray cluster at ADDR (host:port of `ray start --head`, e.g. head:6379)",
    )
    r.add_argument("--masses", metavar="CSV", help="log,trip,truck,mass_kg,max_laden_mass_kg")
    r.add_argument(
        "--max-laden-kg",
        type=float,
        default=None,
        help="maximum laden mass where --masses gives none (default: the --truck profile's)",
    )
    r.add_argument("--plots", metavar="DIR", help="a PNG per truck (mass per trip over time)")
    r.add_argument(
        "--model",
        help="model file (default: --config's model, else the one vlsd ships for --truck)",
    )
    r.add_argument(
        "--grade-model",
        metavar="MODEL",
        help=f"a model that reads the grade ({models.GRADE}, or a file) for the windows the "
        "model refuses on grades, as vlsd replay --grade-model",
    )
    r.add_argument(
        "--reader",
        choices=("bulk", "stream"),
        default="bulk",
        help="bulk: each log read and decoded whole, as arrays (the same rows, faster); stream: "
        "frame by frame, as vlsd replay (default: bulk)",
    )
    r.add_argument(
        "--published-from",
        choices=PUBLISHED_FROM,
        default=None,
        help="what the published mass comes from, as vlsd replay (default: fused)",
    )
    r.add_argument(
        "--config",
        metavar="FILE",
        help="the daemon's configuration, as vlsd replay --config: its model and grade_model, "
        "its truck section's profile, sources, gearbox, driveline and reference torque, and its "
        "aggregation section, for every log (not its truck.calibration: one truck's "
        "correction); each flag goes over what it names",
    )
    add_truck_option(r, from_config=True)
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_do_replay)


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a number of workers >= 1, but got {text!r}")
    return n


def _job(
    model: str | None,
    published_from: str | None = None,
    truck: str | None = None,
    grade_model: str | None = None,
    config_file: str | None = None,
) -> Any:
    """What every task needs: the model (checked against the truck profile), the pipeline's
    settings, the publishing rule, the profile's truck and the grade model paired with the
    model (checked here, once, as each task's session will: DataError, one line); with
    `config_file`, the daemon's truck and aggregation sections (`published_from` over it)."""
    from vlsd.fleet.trips import FleetJob
    from vlsd.model.file import read_metadata
    from vlsd.pipeline.config import PipelineConfig
    from vlsd.truck.profile import check_model_profile, load_profile

    chosen = log_config(
        config_file, published_from, truck=truck, model=model, grade_model=grade_model
    )
    path = chosen_model(chosen.model, chosen.truck)
    profile = load_profile(chosen.truck)
    metadata = read_metadata(path)
    check_model_profile(metadata, profile, f"model {path}")
    settings = {"reference_torque_nm": None, **chosen.settings}
    try:
        config = PipelineConfig.for_model(metadata, **settings)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    grade_path = None
    if chosen.grade_model is not None:  # the pair's own check, as each task's session makes it
        from vlsd.model import load_model
        from vlsd.session import paired_config

        grade_path = str(models.resolve(chosen.grade_model))
        grade = models.load_grade_model(grade_path, profile)
        paired_config(load_model(str(path)), grade, config)
    return FleetJob(path, config, chosen.aggregate, profile.params, grade_path)


def _task(reader: str) -> Any:
    """The per-log task of the reader chosen."""
    if reader == "bulk":
        from vlsd.bulk.trips import bulk_log_trips

        return bulk_log_trips
    from vlsd.fleet.trips import log_trips

    return log_trips


def _require_pyarrow() -> None:
    from vlsd.fleet.engine import INSTALL_HINT

    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise UsageError(f"the fleet table needs pyarrow: {INSTALL_HINT}") from None


def _do_replay(args: argparse.Namespace) -> int:
    from vlsd.fleet.engine import import_ray, inputs, run_batch
    from vlsd.fleet.report import summary
    from vlsd.fleet.table import Masses, complete_row, csv_path, read_table, sha256_of, write_table
    from vlsd.progress import Progress

    _require_pyarrow()
    if args.workers > 1 or args.address:
        import_ray()
    for path in (args.output, str(csv_path(args.output))):
        check_writable(path)
    if args.plots and importlib.util.find_spec("matplotlib") is None:
        raise UsageError("--plots needs matplotlib: pip install 'vlsd[plot]'")
    logs = inputs(args.paths)
    if not logs:
        raise UsageError(f"expected logs, but {' '.join(args.paths)} names none")
    masses = Masses(args.masses)
    job = _job(args.model, args.published_from, args.truck, args.grade_model, args.config)
    max_laden_kg = args.max_laden_kg
    if max_laden_kg is None:  # the profile's
        max_laden_kg = job.truck.max_laden_mass_kg
    rows = read_table(args.output)
    done = {r["log_sha256"] for r in rows if r.get("log_sha256")}
    digests: dict[str, str | None] = {}
    for log in logs:
        digest = sha256_of(log)
        if digest is None or digest not in done:
            digests[log] = digest
            if digest is not None:
                done.add(digest)
    todo = list(digests)
    skipped = len(logs) - len(todo)
    order = {log: i for i, log in enumerate(todo)}
    new: dict[str, list[dict[str, Any]]] = {}
    start = time.perf_counter()
    last_flush = start
    enabled = False if args.no_progress else None
    where: list[str] = []  # where the tasks ran, in words
    try:
        with Progress(len(todo), "fleet replay", enabled=enabled) as bar:
            batch = run_batch(
                todo, job, args.workers, args.address, _task(args.reader), where.append
            )
            for log, trips in batch:
                new[log] = [complete_row(t, log, digests[log], masses, max_laden_kg) for t in trips]
                bar.update(suffix=f"{sum(len(v) for v in new.values())} trips")
                if time.perf_counter() - last_flush > FLUSH_S:
                    write_table(args.output, rows + _in_order(new, order))
                    last_flush = time.perf_counter()
    finally:  # interrupted too: what is done stays done, the next run resumes after it
        rows += _in_order(new, order)
        if new:
            write_table(args.output, rows)
    wall_s = time.perf_counter() - start
    frames = sum(r.get("frames") or 0 for trips in new.values() for r in trips)
    for line in summary(rows):
        print(line)
    rate = f", {frames / wall_s:,.0f} frames/s" if wall_s > 0 and frames else ""
    print(
        f"replayed {len(todo)} logs ({skipped} skipped: already in the table) in {wall_s:.1f} s"
        f"{rate}{' ' + where[0] if where else ''}; wrote {args.output} and {csv_path(args.output)}"
    )
    if args.plots:
        from vlsd.fleet.report import plot_trucks

        written = plot_trucks(rows, args.plots)
        print(f"wrote {len(written)} plots to {args.plots}")
    return 0


def _in_order(new: dict[str, list[dict[str, Any]]], order: dict[str, int]) -> list[dict[str, Any]]:
    """The rows of the logs done, in the order the logs were given (so runs compare equal)."""
    return [row for log in sorted(new, key=order.__getitem__) for row in new[log]]
