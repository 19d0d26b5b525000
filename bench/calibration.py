"""Calibration on held-out simulated trucks: the published error before and after `vlsd calibrate`.

Each truck differs from its profile (class2-rigid) as a real one would: drag area and both axles'
rolling-resistance coefficients scaled by factors drawn in [0.8, 1.2], and its engine's torque
estimate (SPN 513) off by a gain drawn in [0.95, 1.05]. Seeds start at 7001 (never used to
choose anything). Per truck: three calibration trips (the tailored WLTC at the curb mass, at mid
range and at the top of the model's range), each kind of vlsd.calibration.FITS fitted (and
"gain" on the empty trip alone; "gain+accel": the input correction without its torque offset;
a refused fit is recorded), then a fourth trip at another mass replayed through the
daemon's session with each calibration. Figures: the fourth trip's published error (worst after
the first estimate, and final), before and after. Prints a table, writes out/calibration.json.

    .venv/bin/python bench/calibration.py [--trucks 8] [--workers N] [--gain-error-pct 5]

`--gain-error-pct 0` keeps the engine's torque estimate exact (the same drag and rolling
resistance per seed): what is left before calibration is then the profile's other errors.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vlsd import models
from vlsd.calibration import FITS, Calibration, fit, recording_session, trip_of
from vlsd.errors import DataError
from vlsd.model import load_model
from vlsd.pipeline.config import PipelineConfig
from vlsd.session import Session
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun, RunSpec
from vlsd.truck import REFERENCE_TRUCK, TruckParams

FIRST_SEED = 7001
# What is fitted: vlsd calibrate's kinds, and the input correction without the torque offset.
VARIANTS: dict[str, tuple[str, ...]] = {
    **FITS,
    "gain+accel": ("torque_gain", "accel_offset_mps2"),
}


def held_out_truck(
    seed: int, gain_error: float = 0.05
) -> tuple[TruckParams, float, dict[str, float]]:
    """A truck around the profile, and its engine's torque-estimate gain (drawn within
    1 +- `gain_error`; the same drag and rolling resistance for a seed whatever that is)."""
    rng = random.Random(seed)
    drag, rolling = rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2)
    gain = rng.uniform(1.0 - gain_error, 1.0 + gain_error)
    p = REFERENCE_TRUCK
    params = replace(
        p,
        cda_m2=p.cda_m2 * drag,
        tyre_rrc_front=p.tyre_rrc_front * rolling,
        tyre_rrc_rear=p.tyre_rrc_rear * rolling,
    )
    return params, gain, {"drag": drag, "rolling": rolling, "torque_gain_error": gain}


def _run(params: TruckParams, gain: float, mass_kg: float, seed: int) -> CycleRun:
    run = CycleRun(RunSpec(mass_kg=mass_kg, seed=seed, params=params))
    run.ecus.torque_gain = gain  # the engine's estimate off by this gain, all trip long
    return run


def _published_errors(
    windows: list[tuple[Any, Any]], mass_kg: float
) -> tuple[float | None, float | None]:
    """(worst published error after the first estimate, final), in %."""
    errs = [100.0 * (p.mass_kg - mass_kg) / mass_kg for _, p in windows if p.mass_kg is not None]
    if not errs:
        return None, None
    return max(errs, key=abs), errs[-1]


def one_truck(job: tuple[int, str, float]) -> dict[str, Any]:
    seed, model_path, gain_error = job
    model = load_model(model_path)
    config = PipelineConfig.for_model(model.metadata)
    lo, hi = (float(m) for m in model.metadata["mass_range_kg"])
    params, gain, drawn = held_out_truck(seed, gain_error)
    rng = random.Random(seed + 1)
    masses = [lo, (lo + hi) / 2, hi]
    test_mass = rng.choice([lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo)])
    trips = []
    for k, mass in enumerate(masses):
        session = recording_session(model, config, None)
        run = _run(params, gain, mass, seed * 10 + k)
        windows = [w for f in run.frames() for w in session.feed(to_message(f))]
        trips.append(trip_of(f"trip{k + 1}", mass, session, windows))
    calibrations: dict[str, Calibration | None] = {"none": None}
    fits: dict[str, Any] = {}
    for kind, names in VARIANTS.items():
        chosen = trips[:1] if kind == "gain" else trips  # gain: the empty trip alone
        try:
            result = fit(chosen, model, kind, names=names)
        except DataError as exc:  # refused: recorded, the trip replayed without it
            fits[kind] = {"refused": str(exc)}
            continue
        calibrations[kind] = result.calibration
        fits[kind] = result.figures()
    sessions = {k: Session(model, config, calibration=c) for k, c in calibrations.items()}
    series: dict[str, list[Any]] = {k: [] for k in sessions}
    for frame in _run(params, gain, test_mass, seed * 10 + 9).frames():
        msg = to_message(frame)
        for kind, session in sessions.items():
            series[kind].extend(session.feed(msg))
    test = {kind: {"worst_pct": None, "final_pct": None} for kind in ["none", *VARIANTS]}
    for kind, windows in series.items():
        worst, final = _published_errors(windows, test_mass)
        test[kind] = {"worst_pct": worst, "final_pct": final}
    return {
        "seed": seed,
        "truck": drawn,
        "calibration_masses_kg": masses,
        "test_mass_kg": test_mass,
        "fits": fits,
        "test": test,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trucks", type=int, default=8)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--model", default=str(models.shipped()))
    parser.add_argument(
        "--gain-error-pct",
        type=float,
        default=5.0,
        help="the torque estimate's gain is drawn within 100 +- this %% (0: exact)",
    )
    parser.add_argument("--out", default="out/calibration.json")
    args = parser.parse_args()
    if not 0 <= args.gain_error_pct < 50:
        parser.error(f"expected --gain-error-pct in [0, 50), but got {args.gain_error_pct}")
    gain_error = args.gain_error_pct / 100.0
    jobs = [(FIRST_SEED + i, args.model, gain_error) for i in range(args.trucks)]
    start = time.perf_counter()
    if args.workers > 1:
        from multiprocessing import Pool

        with Pool(min(args.workers, len(jobs))) as pool:
            rows = pool.map(one_truck, jobs)
    else:
        rows = [one_truck(j) for j in jobs]
    kinds = list(rows[0]["test"])
    print(f"model {Path(args.model).name}, {len(rows)} held-out trucks (seeds {jobs[0][0]}..)")
    head = f"{'seed':>5} {'drag':>5} {'rr':>5} {'gain':>6} {'test kg':>8}"
    print(head + "".join(f" {k + ' worst/final %':>24}" for k in kinds))
    for r in rows:
        t = r["truck"]
        line = f"{r['seed']:>5} {t['drag']:5.2f} {t['rolling']:5.2f} {t['torque_gain_error']:6.3f}"
        line += f" {r['test_mass_kg']:8.0f}"
        for k in kinds:
            e = r["test"][k]
            line += f" {_fmt(e['worst_pct']):>12}{_fmt(e['final_pct']):>12}"
        print(line)
    summary = {}
    for k in kinds:
        worst = [
            abs(r["test"][k]["worst_pct"]) for r in rows if r["test"][k]["worst_pct"] is not None
        ]
        final = [
            abs(r["test"][k]["final_pct"]) for r in rows if r["test"][k]["final_pct"] is not None
        ]
        missing = len(rows) - len(final)  # fit refused, or nothing published
        summary[k] = {
            "max_abs_worst_pct": max(worst, default=None),
            "max_abs_final_pct": max(final, default=None),
            "mean_abs_final_pct": float(np.mean(final)) if final else None,
            "trucks_without": missing,
        }
        if not final:
            print(f"{k:>10}: no figures ({missing} trucks refused or unpublished)")
            continue
        print(
            f"{k:>10}: worst published error {max(worst):.2f} % (max over trucks), final "
            f"{max(final):.2f} % (max), {np.mean(final):.2f} % (mean); {missing} trucks without"
        )
    wall = time.perf_counter() - start
    print(f"{wall:.0f} s wall on {args.workers} workers", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"model": Path(args.model).name, "summary": summary, "trucks": rows, "wall_s": wall}
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:+.2f}"


if __name__ == "__main__":
    sys.exit(main())
