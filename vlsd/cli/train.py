"""`vlsd train`: build the paper's training set for one mass range from simulated CAN traffic and
train the LSTM on it (needs the `train` extra: torch)."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from vlsd.cli import add_truck_option
from vlsd.errors import UsageError, check_writable

if TYPE_CHECKING:
    from vlsd.train.loop import TrainConfig
    from vlsd.truck.profile import TruckProfile

T = TypeVar("T")

# Measured on the R4 grid (README, "Training"): dropout 0.5 as in the paper's Table 1 left the
# validation RMSE at 387 kg after 60 epochs, dropout 0 at 283 kg; 400 epochs with the learning
# rate halved every 100 reached 115 kg. The defaults are the schedule of the shipped N2 and N4;
# N1 and N3 ship 900-epoch networks (--epochs 900 --lr-drop-every 225; scripts/train-models).
DEFAULT_EPOCHS = 300
DEFAULT_BATCH = 32
DEFAULT_DROPOUT = 0.0
DEFAULT_LR_DROP_EVERY = 75


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the mass network on a simulated training grid",
        description="Simulate the paper's grid (9 masses x 440 manoeuvres over R_i = "
        "[curb, curb + i] t; [6.8, 6.8 + i] t for the class-2 truck) of the truck profile "
        "(--truck), run its CAN traffic through the pipeline, and train the LSTM.",
    )
    p.add_argument(
        "--range-t",
        type=float,
        default=None,
        help="load range in tonnes above curb mass (R_i; default: the profile's widest "
        "protocol range, 4 for class2-rigid, 24 for class5-tractor)",
    )
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    add_training_options(p)
    p.add_argument("--stride", type=int, default=1, help="use every n-th manoeuvre (quick runs)")
    p.add_argument("--accel-source", choices=("vdc2", "accs", "wheel"), default="wheel")
    add_truck_option(p)
    p.add_argument(
        "--conditions",
        choices=("flat", "random", "roads"),
        default="flat",
        help="flat: the paper's flat road in still air; random: every run on its own random "
        "grade, hills and wind (vlsd.dataset.DatasetSpec.run_conditions); roads: random "
        "grades and hills in still air",
    )
    p.add_argument(
        "--grade-input",
        action="store_true",
        help="a sixth input: the grade the accelerometer (VDC2) senses, less its offset "
        "(vlsd.pipeline.grade); for --conditions roads or random",
    )
    p.add_argument("--workers", type=int, default=None, help="simulation processes")
    p.add_argument("--no-progress", action="store_true")
    add_sweep_options(p)
    p.set_defaults(func=_do_train)


def add_sweep_options(p: argparse.ArgumentParser) -> None:
    """The engine and the sweep: several networks (--seeds, --hidden, --lrs), one per task, the
    one written to --output picked among them (vlsd.train.sweep)."""
    g = p.add_argument_group("engine and sweep")
    g.add_argument(
        "--engine",
        choices=("pool", "ray"),
        default=None,
        help="pool: simulate in --workers processes here; ray: simulate (and train a "
        "sweep's networks) as Ray tasks, local on --workers CPUs or on the cluster at "
        "--address (default: ray for a sweep, pool otherwise)",
    )
    g.add_argument("--address", default=None, help="join the Ray cluster there (implies ray)")
    g.add_argument(
        "--seeds",
        type=_ints,
        default=None,
        metavar="LIST",
        help="a sweep: one network per training seed (e.g. 0,1,2), all on the dataset of --seed",
    )
    g.add_argument(
        "--hidden",
        type=_sizes,
        default=None,
        metavar="LIST",
        help="a sweep: one network per set of LSTM layer sizes (e.g. 16x16,32x32)",
    )
    g.add_argument(
        "--lrs",
        type=_floats,
        default=None,
        metavar="LIST",
        help="a sweep: one network per initial learning rate (default: --lr)",
    )
    g.add_argument(
        "--pick",
        choices=("heldout", "val", "ensemble"),
        default="heldout",
        help="the network written to --output: the lowest RMSE on the held-out "
        "cycles, or on the validation runs (never the test cycle), or every network as one "
        "model file whose mass is their mean (vlsd ensemble)",
    )
    g.add_argument(
        "--heldout-cycles",
        type=_count,
        default=6,
        metavar="N",
        help="held-out cycles a sweep judges its networks on (0: --pick val)",
    )
    g.add_argument(
        "--test-step-kg",
        type=_kg,
        default=200.0,
        metavar="KG",
        help="a sweep reports each network on the test cycle at the test masses of "
        "its range this far apart (0: not at all)",
    )
    g.add_argument(
        "--sweep-dir",
        default=None,
        metavar="DIR",
        help="where a sweep writes every network and its summary.{json,md} "
        "(default: --output without .npz, plus .sweep)",
    )


def _list(text: str, kind: Callable[[str], T], what: str) -> list[T]:
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:
        raise argparse.ArgumentTypeError(f"expected {what}, but got {text!r}")
    return values


def _ints(text: str) -> list[int]:
    return _list(text, int, "comma-separated integers (e.g. 0,1,2)")


def _floats(text: str) -> list[float]:
    return _list(text, float, "comma-separated numbers (e.g. 0.0025,0.001)")


def _count(text: str) -> int:
    value = _ints(text)
    if len(value) != 1 or value[0] < 0:
        raise argparse.ArgumentTypeError(f"expected a count >= 0, but got {text!r}")
    return value[0]


def _kg(text: str) -> float:
    value = _floats(text)
    if len(value) != 1 or value[0] < 0:
        raise argparse.ArgumentTypeError(f"expected a mass >= 0 kg, but got {text!r}")
    return value[0]


def _sizes(text: str) -> list[tuple[int, ...]]:
    def layers(v: str) -> tuple[int, ...]:
        sizes = tuple(int(n) for n in v.strip().split("x"))
        if not all(n >= 1 for n in sizes):
            raise ValueError(v)
        return sizes

    return _list(text, layers, "comma-separated layer sizes (e.g. 16x16,32x32)")


def sweeping(args: argparse.Namespace) -> bool:
    """Whether `vlsd train` trains a sweep of networks rather than one."""
    return any(v is not None for v in (args.seeds, args.hidden, args.lrs))


def run_map(args: argparse.Namespace) -> Callable[..., Any] | None:
    """How `vlsd train` maps its jobs (simulated runs, a sweep's networks): None (`dataset.build`'s
    process pool) or `map_tasks` on Ray, local on --workers CPUs or the cluster at --address.
    Ray is started here once for the whole command (ray.init shuts it down at exit)."""
    engine = args.engine or ("ray" if sweeping(args) or args.address else "pool")
    if engine == "pool" and args.address is None:
        return None
    from vlsd.fleet.engine import map_tasks, start_ray

    workers = args.workers or os.cpu_count() or 1
    if workers > 1 or args.address is not None:
        start_ray(workers, args.address)
    return partial(map_tasks, workers=workers, address=args.address)


def add_training_options(
    p: argparse.ArgumentParser,
    *,
    epochs: int = DEFAULT_EPOCHS,
    batch_size: int = DEFAULT_BATCH,
    dropout: float = DEFAULT_DROPOUT,
    lr_drop_every: int = DEFAULT_LR_DROP_EVERY,
    lr_drop_factor: float = 0.5,
    threads: int = 2,
) -> None:
    """The training loop's options (`train_config` reads them); `vlsd train` and
    bench/training.py share them, each with its own defaults."""
    p.add_argument("--epochs", type=int, default=epochs)
    p.add_argument("--batch-size", type=int, default=batch_size)
    p.add_argument("--lr", type=float, default=0.0025)
    p.add_argument("--dropout", type=float, default=dropout)
    p.add_argument("--lr-drop-every", type=int, default=lr_drop_every,
                   help="multiply the learning rate by --lr-drop-factor every N epochs "
                   "(0: constant)")  # fmt: skip
    p.add_argument("--lr-drop-factor", type=float, default=lr_drop_factor)
    p.add_argument("--clip-mode", choices=("per_parameter", "global"), default="per_parameter",
                   help="gradient clipping: each parameter's norm (MATLAB's l2norm) or all "
                   "together")  # fmt: skip
    p.add_argument("--threads", type=int, default=threads, help="torch threads")
    p.add_argument("--patience", type=int, default=None, help="stop after N epochs w/o gain")
    p.add_argument("--seed", type=int, default=0)


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The `TrainConfig` of options added by `add_training_options`."""
    from vlsd.train.loop import TrainConfig

    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        dropout=args.dropout,
        grad_clip_mode=args.clip_mode,
        seed=args.seed,
        patience=args.patience,
        lr_drop_every=args.lr_drop_every or None,
        lr_drop_factor=args.lr_drop_factor,
        threads=args.threads,
    )


def range_limit_t(truck: TruckProfile) -> float:
    """The widest load range `vlsd train` takes for a truck, in tonnes: up to its maximum laden
    mass, and at least 10 t (the class-2 truck's limit) within the simulator's mass bound."""
    p = truck.params
    load_t = (p.max_laden_mass_kg - p.curb_mass_kg) / 1000.0
    return min(max(10.0, load_t), (p.max_mass_kg - p.curb_mass_kg) / 1000.0)


def _do_train(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UsageError(
            "training needs torch: expected `pip install -e '.[train]'` (torch==2.13.0)"
        ) from None
    from vlsd.dataset import DatasetSpec, build, range_masses
    from vlsd.pipeline import PipelineConfig
    from vlsd.sim.ecu import SensorConfig
    from vlsd.train.loop import train
    from vlsd.truck.profile import DEFAULT_PROFILE, METADATA_KEY, load_profile

    truck = load_profile(args.truck)
    params = truck.params
    range_t = truck.protocol_ranges()[-1] if args.range_t is None else args.range_t
    limit_t = range_limit_t(truck)
    if not 0 < range_t <= limit_t:
        raise UsageError(
            f"--range-t: expected a load range in (0, {limit_t:g}] t, but got {range_t}"
        )
    if not args.output.endswith(".npz"):
        raise UsageError(f"--output: expected a .npz model file, but got {args.output}")
    check_writable(args.output)
    if args.grade_input and args.accel_source != "wheel":
        raise UsageError(
            "--grade-input: expected --accel-source wheel (the grade is the accelerometer "
            f"less the wheel speed's slope), but got {args.accel_source}"
        )
    config = PipelineConfig(
        accel_source=args.accel_source,
        top_gear=params.top_gear,
        gears=truck.gated_gears,
        grade_input=args.grade_input,
    )
    spec = DatasetSpec(
        range_t=range_t,
        seed=args.seed,
        manoeuvre_stride=args.stride,
        conditions=args.conditions,
        sensors=SensorConfig(gearbox=truck.gearbox),
        params=params,
        gears=truck.gated_gears,
    )
    progress = None if not args.no_progress else False
    ds = build(spec, config, workers=args.workers, progress=progress, map_runs=run_map(args))
    xt, yt, xv, yv = ds.split()
    if len(xt) == 0 or len(xv) == 0:
        raise UsageError(f"the grid gave {len(xt)} training and {len(xv)} validation windows")
    print(f"dataset {ds.digest}: {len(xt)} training, {len(xv)} validation windows", file=sys.stderr)
    masses = range_masses(range_t, curb_kg=params.curb_mass_kg)
    metadata = {
        **config.spec(),
        "feature_units": [f.rsplit("_", 1)[-1] for f in config.features],
        "mass_range_kg": [masses[0], masses[-1]],
        METADATA_KEY: truck.metadata(),
        "truck": {
            "name": "reference truck (VECTO class 2 rigid 4x2, docs/simulator.md)"
            if truck.name == DEFAULT_PROFILE
            else truck.description,
            "curb_mass_kg": params.curb_mass_kg,
            "top_gear": params.top_gear,
            "reference_torque_nm": params.reference_torque_nm,
        },
        "dataset": {
            "digest": ds.digest,
            "range_t": range_t,
            "stride": args.stride,
            "seed": args.seed,
            "conditions": args.conditions,
            "grade_offset_error_mps2": spec.grade_offset_error_mps2 if args.grade_input else None,
            "windows_train": len(xt),
            "windows_val": len(xv),
        },  # fmt: skip
        "command": "vlsd " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        if Path(sys.argv[0]).name == "vlsd"
        else " ".join(shlex.quote(a) for a in sys.argv),
    }
    if sweeping(args):
        from vlsd.train.sweep import run_sweep

        return run_sweep(args, ds, spec, config, metadata)
    tc = train_config(args)
    result = train(xt, yt, xv, yv, tc, metadata, progress=not args.no_progress)
    result.save(args.output)
    t = result.metadata["training"]
    print(
        f"wrote {args.output}: best epoch {t['best_epoch']} of {t['epochs_run']}, "
        f"validation RMSE {t['best_val_rmse_kg']:.0f} kg, {t['wall_s']:.0f} s",
        file=sys.stderr,
    )
    return 0
