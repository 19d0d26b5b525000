"""Training speed and convergence on a SYNTHETIC toy set (vlsd.train.toy), not the real dataset.

    .venv/bin/python bench/training.py --epochs 60 --batch-size 128 --json out/bench-training.json

Prints seconds per epoch (wall, and CPU time: on a shared machine the CPU time of a one-thread run
is what an epoch costs on a core of its own) and the validation RMSE (kg), and writes the history.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from vlsd.cli.train import add_training_options, train_config
from vlsd.train import toy, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=3500)
    parser.add_argument("--n-val", type=int, default=500)
    parser.add_argument("--window-len", type=int, default=100)
    add_training_options(
        parser,
        epochs=20,
        batch_size=128,
        dropout=0.5,
        lr_drop_every=0,
        lr_drop_factor=0.1,
        threads=1,
    )
    parser.add_argument("--json", default="out/bench-training.json")
    args = parser.parse_args()

    x_train, y_train = toy.make_windows(args.n_train, window_len=args.window_len, seed=1)
    x_val, y_val = toy.make_windows(args.n_val, window_len=args.window_len, seed=2)
    config = train_config(args)
    t0, cpu0 = time.monotonic(), time.process_time()
    result = train(
        x_train, y_train, x_val, y_val, config, toy.toy_metadata(args.window_len), progress=True
    )
    wall_s = time.monotonic() - t0
    cpu_s_per_epoch = (time.process_time() - cpu0) / len(result.history["val_loss"])
    h = result.history
    step = max(1, args.epochs // 15)
    summary = result.metadata["training"]
    print(
        f"SYNTHETIC toy set (vlsd.train.toy); parameters: {summary['trainable_parameters']} "
        f"trained by torch, {result.model().parameter_count} in the model file"
    )
    print("epoch  train_loss  val_loss  val_rmse_kg  epoch_s")
    for e in range(0, len(h["val_loss"]), step):
        print(
            f"{e + 1:5d}  {h['train_loss'][e]:10.4f}  {h['val_loss'][e]:8.4f}  "
            f"{h['val_rmse_kg'][e]:11.0f}  {h['epoch_s'][e]:7.2f}"
        )
    s_per_epoch = float(np.median(h["epoch_s"]))
    best_kg = min(h["val_rmse_kg"])
    print(
        f"batch {args.batch_size} dropout {args.dropout}: {s_per_epoch:.2f} s/epoch (median wall), "
        f"{cpu_s_per_epoch:.2f} CPU s/epoch, "
        f"best val RMSE {best_kg:.0f} kg at epoch {result.best_epoch}, wall {wall_s:.0f} s"
    )
    report = {
        "dataset": "SYNTHETIC vlsd.train.toy",
        "args": vars(args),
        "s_per_epoch_median": s_per_epoch,
        "cpu_s_per_epoch": cpu_s_per_epoch,
        "loadavg_1min_end": os.getloadavg()[0],
        "best_epoch": result.best_epoch,
        "best_val_rmse_kg": best_kg,
        "wall_s": wall_s,
        "history": h,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as out:
        json.dump(report, out, indent=1)


if __name__ == "__main__":
    main()
