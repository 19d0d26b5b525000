"""`vlsd train`: build the paper's training set for one mass range from simulated CAN traffic and
train the LSTM on it (needs the `train` extra: torch)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from vlsd.cli import add_truck_option, reference_truck_only
from vlsd.errors import UsageError, check_writable

if TYPE_CHECKING:
    from vlsd.train.loop import TrainConfig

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
        "[6.8, 6.8 + i] t), run its CAN traffic through the pipeline, and train the LSTM.",
    )
    p.add_argument("--range-t", type=float, default=4.0, help="load range in tonnes (R_i)")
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
    p.add_argument("--workers", type=int, default=None, help="simulation processes")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_do_train)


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


def _do_train(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UsageError(
            "training needs torch: expected `pip install -e '.[train]'` (torch==2.13.0)"
        ) from None
    from vlsd.dataset import DatasetSpec, build, range_masses
    from vlsd.pipeline import FEATURES, PipelineConfig
    from vlsd.train.loop import train
    from vlsd.truck import REFERENCE_TRUCK
    from vlsd.truck.profile import METADATA_KEY

    truck = reference_truck_only(args.truck, "train")
    if not 0 < args.range_t <= 10:
        raise UsageError(f"--range-t: expected a load range in (0, 10] t, but got {args.range_t}")
    if not args.output.endswith(".npz"):
        raise UsageError(f"--output: expected a .npz model file, but got {args.output}")
    check_writable(args.output)
    config = PipelineConfig(accel_source=args.accel_source)
    spec = DatasetSpec(
        range_t=args.range_t,
        seed=args.seed,
        manoeuvre_stride=args.stride,
        conditions=args.conditions,
    )
    progress = None if not args.no_progress else False
    ds = build(spec, config, workers=args.workers, progress=progress)
    xt, yt, xv, yv = ds.split()
    if len(xt) == 0 or len(xv) == 0:
        raise UsageError(f"the grid gave {len(xt)} training and {len(xv)} validation windows")
    print(f"dataset {ds.digest}: {len(xt)} training, {len(xv)} validation windows", file=sys.stderr)
    masses = range_masses(args.range_t)
    metadata = {
        **config.spec(),
        "feature_units": [f.rsplit("_", 1)[-1] for f in FEATURES],
        "mass_range_kg": [masses[0], masses[-1]],
        METADATA_KEY: truck.metadata(),
        "truck": {
            "name": "reference truck (VECTO class 2 rigid 4x2, docs/simulator.md)",
            "curb_mass_kg": REFERENCE_TRUCK.curb_mass_kg,
            "top_gear": REFERENCE_TRUCK.top_gear,
            "reference_torque_nm": REFERENCE_TRUCK.reference_torque_nm,
        },
        "dataset": {
            "digest": ds.digest,
            "range_t": args.range_t,
            "stride": args.stride,
            "seed": args.seed,
            "conditions": args.conditions,
            "windows_train": len(xt),
            "windows_val": len(xv),
        },  # fmt: skip
        "command": "vlsd " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        if Path(sys.argv[0]).name == "vlsd"
        else " ".join(shlex.quote(a) for a in sys.argv),
    }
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
