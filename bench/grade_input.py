"""Does a flat-road network read hills right when its acceleration input carries the grade,
or when the grade's force is taken off its torque input?

    .venv/bin/python bench/grade_input.py --seed 5 --masses 7200,9000,10600 \
        --conditions flat,hills1.5,hills3 [--model vlsd/models/N4.npz] [--json out/grade.json]

A network trained on flat roads learns torque against m * (a + g * c_r) plus drag. On a grade the
truck's force balance has m * (a + g * sin(theta) + g * c_r): the same relation, if the network's
acceleration input were a + g * sin(theta) instead of the wheel speed's slope a. An accelerometer
(VDC2) senses a + g * sin(theta) plus its mounting offset, so its difference from the wheel
slope is the grade plus that offset. This bench cuts the paper's T1-T3 windows of the tailored
WLTC (the evaluation's pipeline and roads, on seeds of its own) and prints the network's error
with the acceleration column replaced by:

- `base`: the wheel slope, as shipped;
- `window`: the wheel slope plus the window's mean of (accelerometer - wheel slope) less the
  run's true offset (the simulator's, which no truck knows: an upper bound);
- `trip`: the same less the mean of that difference over the gated samples so far (an offset a
  truck could estimate);
- `raw`: the same with no offset removed;
- `smooth1` / `smooth3`: the wheel slope plus (accelerometer - wheel slope) averaged over 1 s /
  3 s around each sample, less the true offset.

Measured (issue 9, seed 5 at 7,200 / 9,000 / 10,600 kg, worst |error| % over T1-T3 and masses):
base flat 1.17, hills +-1.5 % 51.33, +-3 % 52.96; window 4.25 / 5.37 / 22.46; smooth3 3.53 /
7.59 / 10.29. The grade comes out of the hills' error, but the flat gets worse and none is near
the 2 % of the issue: the flat-trained network does not take a grade-carrying input as it takes
the wheel slope (the slope lags the accelerometer by half a second, which a window's mean turns
into a false grade when the acceleration changes, and the accelerometer's noise enters).

The torque input instead (`torque_corrected`: the grade's force m g sin(theta) taken off each
sample's torque, m the network's own by a fixed point), the grade per sample the accelerometer
less the speed's centred slope (no lag) less:

- `torque`: the pipeline's own offset estimate (vlsd.pipeline.grade.AccelOffset, what a truck
  has after 5 km);
- `torque_true`: the simulator's offset (an upper bound);
- `torque_wheel`: the pipeline's estimate, the grade from the lagging wheel slope instead.

Measured on 2026-12-21, worst |error| % over T1-T3 and masses, flat / hills +-1.5 % / +-3 %:
seed 5 (3 masses as above): base 1.17 / 51.33 / 52.96, torque 1.55 / 2.59 / 26.06,
torque_true 1.48 / 2.98 / 26.09, torque_wheel 2.85 / 2.74 / 19.26; held out, seed 31 at 6,900,
7,700, 8,500, 9,300, 10,100 and 10,700 kg: base 2.01 / 38.42 / 51.67, torque 1.40 / 4.42 /
31.39, torque_true 1.38 / 3.15 / 25.93. The best input correction on +-1.5 % hills, not the
issue's 2 %; on +-3 % the corrected torque leaves pulls at full pedal with little torque, which
the flat-trained network never saw (-26 % at 9 t). Not adopted.

The fixed point swings apart where g sin(theta) passes a + g c_r: `torque_secant` solves the
same equation by the secant method. `--torque-model` adds a network trained on corrected torque
(bench/grade_torque.py, N4t), `--grade-model` N4g with its sixth input, each with the offset the
pipeline estimates and with the offset a previous trip carried (`*_carried`). The summary also
gives the worst error over the windows whose excitation (the accelerometer less the offset,
plus g c_r: the force per kg that tells the mass) is at least 0.1 m/s^2; on hills of +-3 % some
of the paper's pulls are on a descent, where the truck is pulled by the grade and the wheel force
is near nought at any mass. Measured on 2026-12-21 (`--torque-model out/N4t.npz --grade-model
vlsd/models/N4g.npz`), worst |error| % over T1-T3 and masses, flat / +-1.5 % / +-3 % / +-3 % on
the windows of excitation >= 0.1 m/s^2 (seed 31: 14 of 18 windows; seed 47: 13 of 15):

- seed 31 (6 masses as above): base 2.01 / 38.42 / 51.67 / 51.67, torque_secant 1.40 / 4.26 /
  30.28 / 11.38, trained 1.91 / 6.05 / 56.30 / 4.54, trained_carried 2.94 / 3.35 / 56.25 / 3.94,
  grade_input 2.57 / 5.88 / 24.20 / 3.30, grade_input_carried 2.36 / 2.54 / 21.89 / 2.74;
- seed 47 at 7,000, 7,900, 8,800, 9,700 and 10,500 kg (a seed no variant was tuned on): base
  1.75 / 37.94 / 48.99 / 48.99, torque_secant 2.00 / 4.52 / 6.92 / 6.92, trained 2.25 / 2.64 /
  3.08 / 2.93, trained_carried 2.82 / 2.66 / 2.77 / 2.77, grade_input 3.15 / 2.01 / 37.05 / 2.58,
  grade_input_carried 3.58 / 2.15 / 34.98 / 1.31;
- seed 5 (the tuning seed of bench/grade_torque.py): trained 1.75 / 1.52 / 3.81, torque_secant
  1.55 / 2.64 / 26.06.

The six windows below 0.1 m/s^2 had -0.002 .. 0.098 m/s^2 (a pull at 0.2 m/s^2 on the flat
has about 0.28); on them the variants were off by up to 56 % (trained) and 37 % (grade_input).

`grade_input_true` is N4g with the simulator's offset (no truck knows it: a bound on what a
better offset estimate could give), and each row keeps each offset's error (`offset_error_mps2`:
the pipeline's and the carried one, less the simulator's). Measured on 2026-12-21 with the
ensemble N4g, before and after the offset became H's least-squares slope over every moving tick
(vlsd.pipeline.grade; commit e74ec1d, which also had the simulator's accelerometer feel the
clutch), worst |error| % over T1-T3 on +-1.5 % hills, the pipeline's offset / a previous trip's /
the simulator's (the masses as above; seed 59 at 7,100, 8,000, 8,900, 9,800, 10,600 kg):

- seed 31: 5.33 / 2.73 / 3.01 before, 3.18 / 2.68 / 3.01 after;
- seed 47: 1.79 / 2.25 / 2.18 before, 2.29 / 2.45 / 2.18 after;
- seed 59: 3.73 / 1.71 / 1.54 before, 1.47 / 1.68 / 1.54 after; on +-3 %, the windows of
  excitation >= 0.1 m/s^2: 5.49 / 2.89 / 2.60 before, 2.68 / 2.73 / 2.60 after;
- seed 83 (never used before; 6,800, 7,600, 8,700, 9,600, 10,400 kg): 1.50 / 2.02 / 1.02
  before, 1.04 / 1.12 / 1.02 after; on +-3 %, every window: 9.41 / 1.84 / 3.02 before, 3.10 /
  3.21 / 3.02 after; those of excitation >= 0.1 m/s^2 (13 of 15): 3.17 / 1.20 / 1.18 before,
  1.28 / 1.22 / 1.18 after.

The offsets' errors at T1-T3 after: within 1.3 mm/s^2 (up to 6.9 before). What is left on
seeds 31 and 47 is the network's own error at weak pulls (excitation 0.15-0.17 m/s^2), which
the simulator's offset leaves too.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from grade_torque import driveline_slope

from vlsd.dataset import road_and_wind_spec
from vlsd.evaluate import (
    ROAD_SEED_OFFSET,
    TEST_WINDOWS,
    Condition,
    _window_pipeline,
    previous_trip_offset,
)
from vlsd.model import LstmModel, load_model
from vlsd.models import shipped
from vlsd.pipeline import PipelineConfig
from vlsd.pipeline.config import FEATURES
from vlsd.pipeline.grade import grade_column
from vlsd.rls import DrivelineModel
from vlsd.sim.scenario import CycleRun
from vlsd.truck import REFERENCE_TRUCK

ACCEL_VARIANTS = ("base", "window", "trip", "raw", "smooth1", "smooth3")
# the grade taken off the torque input instead (`torque_corrected`): the grade from the speed's
# centred slope, less the pipeline's offset estimate (AccelOffset) or the true offset; and from
# the wheel slope less the pipeline's estimate
TORQUE_VARIANTS = ("torque", "torque_true", "torque_wheel", "torque_secant")
# a network trained on corrected torque (--torque-model, bench/grade_torque.py): the grade as it
# was trained on (the averaged accelerometer less the wheel slope less the pipeline's offset
# estimate; `trained_true`: less the simulator's offset), mass = f(mass) by secant, and
# `trained_fp` by the fixed point; `trained_carried`: less the offset a previous trip of the
# same truck left in the daemon's state file (vlsd.evaluate.previous_trip_offset, as
# `vlsd evaluate --carried-offset`: another seed, rolling hills of +-1.5 %)
TRAINED_VARIANTS = ("trained", "trained_true", "trained_fp", "trained_carried")
# a network that reads the grade as a sixth input (--grade-model, N4g): its windows as the
# pipeline gives them (the offset estimate) and with the carried offset
GRADE_VARIANTS = ("grade_input", "grade_input_carried", "grade_input_true")
VARIANTS = ACCEL_VARIANTS + TORQUE_VARIANTS + TRAINED_VARIANTS + GRADE_VARIANTS
SPEED_COLUMN, ACCEL_COLUMN, RPM_COLUMN, TORQUE_COLUMN = 0, 1, 2, 3  # FEATURES' order
SLOPE_HALF_SPAN = 5  # samples either side of the speed's centred slope
FIXED_POINT_PASSES = 6
SOLVE_KG = (2000.0, 30000.0)  # the secant's steps are kept within
# A window's excitation: the force per kg the mass is told by, besides the air's, as a truck
# with VDC2 knows it (its accelerometer less the offset estimate, a + g sin(theta), plus
# g c_r). Where it is near nought (a pull down a hill: the grade accelerates the truck) the
# wheel force is near nought at any mass, and no estimator can tell the mass; the summary also
# gives the worst error over the windows of at least MIN_EXCITATION_MPS2.
EXCITATION_MASS_KG = 8800.0  # c_r's mass (it moves c_r by a few percent over the range)
MIN_EXCITATION_MPS2 = 0.1


def centred_mean(values: np.ndarray, width: int) -> np.ndarray:
    """Each sample's mean over `width` samples centred on it (fewer at the window's ends)."""
    kernel = np.ones(width)
    total = np.convolve(np.nan_to_num(values), kernel, mode="same")
    count = np.convolve(np.isfinite(values).astype(float), kernel, mode="same")
    return total / np.maximum(count, 1.0)


def variants(
    x: np.ndarray, aux: np.ndarray, true_offset: float, trip_offset: float
) -> dict[str, np.ndarray]:
    """The window's features under each acceleration input of VARIANTS."""
    wheel, sensed = aux[:, 0], aux[:, 1]
    grade = sensed - wheel  # the grade's specific force plus the accelerometer's offset
    mean = float(np.nanmean(grade))
    added = {
        "base": 0.0,
        "window": mean - true_offset,
        "trip": mean - trip_offset,
        "raw": mean,
        "smooth1": centred_mean(grade, 11) - true_offset,
        "smooth3": centred_mean(grade, 31) - true_offset,
    }
    out = {}
    for name, extra in added.items():
        features = x.copy()
        features[:, ACCEL_COLUMN] = x[:, ACCEL_COLUMN] + extra
        out[name] = features
    return out


def speed_slope(speed: np.ndarray, dt: float) -> np.ndarray:
    """The speed's slope centred on each sample (SLOPE_HALF_SPAN samples either side, fewer at
    the window's ends): no lag, unlike the pipeline's wheel slope (half a second behind)."""
    n = len(speed)
    k = np.arange(n)
    lo, hi = np.maximum(k - SLOPE_HALF_SPAN, 0), np.minimum(k + SLOPE_HALF_SPAN, n - 1)
    return np.asarray((speed[hi] - speed[lo]) / ((hi - lo) * dt))


def torque_corrected(
    model: LstmModel,
    x: np.ndarray,
    grade_mps2: np.ndarray,
    driveline: DrivelineModel,
    secant: bool = False,
) -> float:
    """The network's mass with the grade's share of the wheel force, m g sin(theta) per sample,
    taken off the torque input (through the top gear's driveline, its slope dF/dT at each
    sample's torque), so the window reads as on a flat road with the same acceleration; m is
    the network's own: each pass's mass sets the next pass's correction (on a 1.5 % grade a
    pass shrinks the error by about g sin(theta) / (a + g c_r), a third). That factor passes 1
    on steeper grades, where the passes swing apart: `secant` solves mass = f(mass) by the
    secant method instead, the same number of network calls."""
    torque = x[:, TORQUE_COLUMN]
    per_kg = grade_mps2 / driveline_slope(driveline, x)  # N*m of torque per kg of mass

    def f(mass: float) -> float:
        features = x.copy()
        features[:, TORQUE_COLUMN] = torque - mass * per_kg
        return model.predict_one(features)

    mass = model.predict_one(x)
    if not secant:
        for _ in range(FIXED_POINT_PASSES):
            mass = f(mass)
        return mass
    before, after = mass, f(mass)  # h(m) = f(m) - m at two points, then secant steps
    h_before = after - before
    for _ in range(FIXED_POINT_PASSES - 1):
        h_after = f(after) - after
        if h_after == h_before or not math.isfinite(h_after):
            break
        step = after - h_after * (after - before) / (h_after - h_before)
        before, h_before = after, h_after
        after = min(max(step, SOLVE_KG[0]), SOLVE_KG[1])
    return after


def cycle(
    model: LstmModel,
    mass_kg: float,
    seed: int,
    condition: str,
    trained: LstmModel | None = None,
    grade_models: dict[str, LstmModel] | None = None,
) -> dict[str, Any]:
    """T1-T3 of one test cycle: the network's error % per variant and window."""
    # with the grade input, so each window carries the pipeline's offset estimate
    # (vlsd.pipeline.grade.AccelOffset: NaN until 5 km are driven); the network reads its
    # first five columns
    config = replace(PipelineConfig.for_model(model.metadata), grade_input=True)
    road_seed = seed + ROAD_SEED_OFFSET
    road, wind = Condition(condition).specs(road_seed)
    spec = road_and_wind_spec(mass_kg, seed, road, wind, road_seed)
    run = CycleRun(spec)
    pipeline = _window_pipeline(config)
    rate = config.sample_rate_hz
    wanted = {round(w.start_s * rate): w.name for w in TEST_WINDOWS[:3]}
    differences: list[float] = []  # each gated sample's accelerometer - wheel slope, in order
    found: dict[str, tuple[np.ndarray, np.ndarray, int, float]] = {}
    for t_s, can_id, data in run.frames():
        for w in pipeline.feed(t_s, can_id, data):
            if w.aux is not None and math.isfinite(d := float(w.aux[-1, 1] - w.aux[-1, 0])):
                differences.append(d)
            k = round((w.t_start_s - spec.start_s) * rate)
            if k in wanted and w.aux is not None:
                x = w.x[:, : len(FEATURES)].copy()
                found[wanted[k]] = (x, w.aux.copy(), len(differences), w.offset_mps2)
    errors: dict[str, dict[str, float]] = {}
    excitation: dict[str, float] = {}
    offset_error: dict[str, dict[str, float]] = {}  # each offset used less the true one
    driveline = DrivelineModel.of(REFERENCE_TRUCK, REFERENCE_TRUCK.top_gear)
    truck = REFERENCE_TRUCK
    rolling = truck.gravity_mps2 * truck.rolling_resistance_coefficient(EXCITATION_MASS_KG)
    carried = math.nan  # the previous trip's offset, where a trained or grade model needs it
    grade_models = grade_models or {}
    if trained is not None or grade_models:
        bias = run.ecus.accel_bias
        carried = previous_trip_offset(mass_kg, seed, bias, {}, config)["offset_mps2"]
    for name, (x, aux, n, estimated_offset) in found.items():
        excitation[name] = round(float(np.nanmean(aux[:, 2])) - estimated_offset + rolling, 4)
        trip_offset = float(np.mean(differences[:n])) if n else 0.0
        feats = variants(x, aux, run.ecus.accel_bias, trip_offset)
        found_kg = {v: model.predict_one(f) for v, f in feats.items()}
        sensed = aux[:, 1]
        centred = sensed - speed_slope(x[:, SPEED_COLUMN], 1.0 / rate)
        grades = {
            "torque": centred - estimated_offset,
            "torque_true": centred - run.ecus.accel_bias,
            "torque_wheel": sensed - aux[:, 0] - estimated_offset,
        }
        for v, grade in grades.items():
            found_kg[v] = torque_corrected(model, x, grade, driveline)
        found_kg["torque_secant"] = torque_corrected(model, x, grades["torque"], driveline, True)
        for suffix, grade_model in grade_models.items():
            for v, offset in (
                ("grade_input", estimated_offset),
                ("grade_input_carried", carried),
                ("grade_input_true", run.ecus.accel_bias),
            ):
                found_kg[v + suffix] = grade_model.predict_one(grade_column(x, aux, offset))
        if trained is not None:  # the grade as N4g reads it (grade_column's last column)
            for v, offset, secant in (
                ("trained", estimated_offset, True),
                ("trained_true", run.ecus.accel_bias, True),
                ("trained_fp", estimated_offset, False),
                ("trained_carried", carried, True),
            ):
                grade = grade_column(x, aux, offset)[:, -1]
                found_kg[v] = torque_corrected(trained, x, grade, driveline, secant)
        errors[name] = {v: round(100.0 * (m / mass_kg - 1.0), 2) for v, m in found_kg.items()}
        offset_error[name] = {
            "pipeline": round(estimated_offset - run.ecus.accel_bias, 5),
            "carried": round(carried - run.ecus.accel_bias, 5),
        }
    return {
        "mass_kg": mass_kg,
        "condition": condition,
        "offset_mps2": run.ecus.accel_bias,
        "errors": errors,
        "excitation_mps2": excitation,
        "offset_error_mps2": offset_error,
    }


def summary(
    rows: list[dict[str, Any]], conditions: list[str], shown: tuple[str, ...], least: float
) -> None:
    """Per condition, each variant's worst |error| over the windows of excitation >= `least`."""
    for condition in conditions:
        these = [r for r in rows if r["condition"] == condition]
        kept = [
            errs
            for r in these
            for w, errs in r["errors"].items()
            if r["excitation_mps2"][w] >= least
        ]
        total = sum(len(r["errors"]) for r in these)
        cells = []
        for v in shown:
            found = [e[v] for e in kept]
            worst = max((abs(e) for e in found if math.isfinite(e)), default=math.nan)
            missing = sum(not math.isfinite(e) for e in found)
            cells.append(f"{v} {worst:.2f}" + (f" (none at {missing})" if missing else ""))
        print(f"  {condition} ({len(kept)} of {total} windows): " + ", ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(shipped()))
    parser.add_argument("--seed", type=int, default=5, help="cycle k's seed is seed * 1000 + k")
    parser.add_argument("--masses", default="7200,9000,10600")
    parser.add_argument("--conditions", default="flat,hills1.5,hills3")
    parser.add_argument("--json", default="out/bench-grade-input.json")
    parser.add_argument(
        "--torque-model", help="a network trained on corrected torque (bench/grade_torque.py)"
    )
    parser.add_argument(
        "--grade-model",
        action="append",
        default=[],
        help="a network that reads the grade (N4g); given more than once, each on the same "
        "windows, its variants named grade_input:FILE-STEM",
    )
    args = parser.parse_args()
    model = load_model(args.model)
    trained = load_model(args.torque_model) if args.torque_model else None
    suffixes = (
        [""] if len(args.grade_model) == 1 else [f":{Path(p).stem}" for p in args.grade_model]
    )
    if len(set(suffixes)) != len(suffixes):
        parser.error(f"expected grade models of distinct file names, but got {args.grade_model}")
    grade_models = {s: load_model(p) for s, p in zip(suffixes, args.grade_model, strict=True)}
    shown: tuple[str, ...] = ACCEL_VARIANTS + TORQUE_VARIANTS
    shown += TRAINED_VARIANTS if trained is not None else ()
    shown += tuple(v + s for s in grade_models for v in GRADE_VARIANTS)
    masses = [float(m) for m in args.masses.split(",")]
    rows = []
    for condition in args.conditions.split(","):
        for k, mass in enumerate(masses):
            row = cycle(model, mass, args.seed * 1000 + k, condition, trained, grade_models)
            rows.append(row)
            cells = " | ".join(
                f"{w} " + " ".join(f"{v} {e:+.2f}" for v, e in errs.items())
                for w, errs in row["errors"].items()
            )
            print(f"{condition} {mass:.0f} kg (offset {row['offset_mps2']:+.4f}): {cells}")
    conditions = args.conditions.split(",")
    print("worst |error| % over T1-T3 and masses:")
    summary(rows, conditions, shown, -math.inf)
    print(f"the same over the windows of excitation >= {MIN_EXCITATION_MPS2} m/s^2:")
    summary(rows, conditions, shown, MIN_EXCITATION_MPS2)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"model": args.model, "seed": args.seed, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
