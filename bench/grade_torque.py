"""Train the paper's 2x16 network on roads with the grade's force taken off its torque input
(issue 9, option (b'') trained): does a network that has seen corrected pulls read hills right?

    .venv/bin/python bench/grade_torque.py -o out/N4t.npz [--epochs 300] [--threads 1]
    .venv/bin/python bench/grade_input.py --torque-model out/N4t.npz --seed 5 ...

The flat-trained N4 with its torque input corrected (`bench/grade_input.py`, variant `torque`)
came within 2.59 % on hills of +-1.5 % (seed 5) but 26 % on +-3 %: a pull at full pedal keeps
little torque once corrected, which no flat training run shows. Here the network is trained on
the windows N4g is trained on (`vlsd train --range-t 4 --conditions roads --grade-input`: the
paper's grid, each run on a random constant grade, rolling hills or the flat, in still air),
with each sample's torque less the grade's share of the wheel force,

    T' = T - m g sin(theta) / (dF/dT),

m the run's true mass, g sin(theta) the window's grade input (the averaged accelerometer less
the wheel speed's slope less the run's offset with an error of sigma 0.003 m/s^2, as N4g reads
it), dF/dT the top gear's driveline at the sample's torque (`vlsd.rls.DrivelineModel`). The
grade column is then dropped: the network reads N4's five inputs. On the road the mass is not
known, so `bench/grade_input.py --torque-model` finds it as the network's own fixed point.

Same hyper-parameters as N4g (300 epochs, lr 0.0025 halved every 75, batch 32, no dropout,
seed 0, one thread).

Measured on 2026-12-21 (`-o out/N4t.npz`): 6,736 training and 993 validation windows, the
dataset simulated in 213 s on 2 workers, 537 s of training, best epoch 299 of 300, validation
RMSE 270 kg (N4g: 257 kg; N4 on flat runs: 147 kg); `--epochs 450` gave the same network (best
epoch 299). Its T1-T3 figures held out, beside N4g's on the same windows, are in
bench/grade_input.py: on hills of +-1.5 % 6.05 % (seed 31) and 2.64 % (seed 47), not the
issue's 2 %; on +-3 % 4.54 % and 2.93 % over the windows that tell the mass (excitation >= 0.1
m/s^2), but up to 56 % on a pull down a hill. No better than N4g (5.88 / 2.01 %; 3.30 / 2.58 %)
off the flat, better on it (1.91 / 2.25 % against 2.57 / 3.15 %). Not shipped.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from vlsd.dataset import DatasetSpec, build, range_masses
from vlsd.pipeline import PipelineConfig
from vlsd.pipeline.config import FEATURES
from vlsd.rls import DrivelineModel
from vlsd.truck import REFERENCE_TRUCK

SPEED, RPM, TORQUE = 0, 2, 3  # FEATURES' columns


def driveline_slope(driveline: DrivelineModel, x: np.ndarray) -> np.ndarray:
    """dF/dT (N per N*m) of the wheel force at each sample's torque, in the top gear."""
    speed, rpm, torque = x[..., SPEED], x[..., RPM], x[..., TORQUE]
    return driveline.net_force_n(speed, rpm, torque + 1.0) - driveline.net_force_n(
        speed, rpm, torque
    )


def corrected(x: np.ndarray, mass_kg: np.ndarray, driveline: DrivelineModel) -> np.ndarray:
    """Windows (N, T, 6: FEATURES then the grade) as (N, T, 5), each sample's torque less
    m g sin(theta) through the driveline."""
    n = len(FEATURES)
    out = x[..., :n].copy()
    grade = x[..., n]
    out[..., TORQUE] -= mass_kg[:, None] * grade / driveline_slope(driveline, x[..., :n])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", required=True)
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    from vlsd.train.loop import TrainConfig, train

    t0 = time.monotonic()
    config = PipelineConfig(grade_input=True)
    spec = DatasetSpec(range_t=4.0, conditions="roads")
    ds = build(spec, config, workers=args.workers, progress=False)
    driveline = DrivelineModel.of(REFERENCE_TRUCK, REFERENCE_TRUCK.top_gear)
    xt, yt, xv, yv = ds.split()
    xt, xv = corrected(xt, yt, driveline), corrected(xv, yv, driveline)
    built_s = time.monotonic() - t0
    print(
        f"dataset {ds.digest}: {len(xt)} training, {len(xv)} validation windows ({built_s:.0f} s)",
        file=sys.stderr,
    )
    masses = range_masses(4.0, curb_kg=REFERENCE_TRUCK.curb_mass_kg)
    plain = PipelineConfig()
    metadata: dict[str, Any] = {
        **plain.spec(),
        "feature_units": [f.rsplit("_", 1)[-1] for f in plain.features],
        "mass_range_kg": [masses[0], masses[-1]],
        "torque_input": "less the grade's force m g sin(theta) (bench/grade_torque.py)",
        "dataset": {"digest": ds.digest, "range_t": 4.0, "conditions": "roads",
                    "windows_train": len(xt), "windows_val": len(xv)},
        "command": " ".join(sys.argv),
    }  # fmt: skip
    tc = TrainConfig(
        epochs=args.epochs,
        batch_size=32,
        lr=0.0025,
        dropout=0.0,
        lr_drop_every=75,
        lr_drop_factor=0.5,
        threads=args.threads,
    )
    result = train(xt, yt, xv, yv, tc, metadata, progress=False)
    result.save(args.output)
    t = result.metadata["training"]
    print(
        f"wrote {args.output}: best epoch {t['best_epoch']} of {t['epochs_run']}, validation "
        f"RMSE {t['best_val_rmse_kg']:.0f} kg, {t['wall_s']:.0f} s of training, "
        f"{time.monotonic() - t0:.0f} s in all"
    )


if __name__ == "__main__":
    main()
