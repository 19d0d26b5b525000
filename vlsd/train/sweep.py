"""Training sweeps: several networks on one dataset, one per task, one of them picked.

`vlsd train --seeds 0,1,2 [--hidden 16x16,32x32] [--lrs 0.0025,0.001]` trains the grid of their
values (`members`), each network a task of `vlsd.fleet.engine.map_tasks`: in this process with
`--workers 1`, else on Ray (local, or the cluster at `--address`), the dataset put in Ray's
object store once. A member trains exactly as `vlsd train` with its settings would (same seed,
same weights, with `--threads 1`).

Each network is then judged, in this process, on
- its validation runs (the training loop's best validation RMSE);
- held-out cycles (`heldout_trace`): drives none of the networks saw, neither the training grid
  nor the test cycle: pulls, cruises and slow-downs at seeded rates between 60 and 90 km/h, each
  at its own mass within the range. RMSE and worst |error| % over their gated windows;
- the test cycle (the paper's tailored WLTC, T1-T6, `vlsd.evaluate`) at the test masses of its
  range, reported only: a network picked on the test cycle would make its figures optimistic.
`--pick heldout` (or `val`) writes the network with the lowest RMSE there to `--output`;
`--pick ensemble` writes every member as one model file whose mass is their mean
(`vlsd.model.ensemble`), judged as a row of its own. Every network and `summary.json` /
`summary.md` go to `--sweep-dir`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import random
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vlsd.dataset import Dataset, DatasetSpec, road_and_wind_spec, windows_of
from vlsd.errors import UsageError
from vlsd.fleet.engine import map_tasks
from vlsd.model.ensemble import merge
from vlsd.model.runtime import LstmModel
from vlsd.pipeline import PipelineConfig
from vlsd.sim.cycle import SpeedTrace
from vlsd.train.loop import TrainConfig, TrainResult, train

if TYPE_CHECKING:
    from vlsd.truck.profile import TruckProfile

# Held-out cycles: seeds far above any training run's (dataset seed * 1,000,003 + run) and the
# test cycle's (0..20), so none shares its sensor noise or jitter.
HELDOUT_SEED_OFFSET = 7_777_777_777
HELDOUT_DURATION_S = 400.0
TEST_WINDOWS_JUDGED = ("T1", "T2", "T3")  # accelerations: the windows the gate passes
ENSEMBLE = "ensemble"  # the row and the pick of --pick ensemble: every member as one model

Mapper = Callable[..., Iterable[Any]]  # map_tasks(fn, items, shared=..., cpus_per_task=...)


@dataclass(frozen=True)
class Member:
    """One network of a sweep: a name for its file and its training settings."""

    name: str
    config: TrainConfig


def members(base: TrainConfig, args: argparse.Namespace) -> list[Member]:
    """The grid of --seeds x --hidden x --lrs (each defaulting to `base`'s one value)."""
    seeds = args.seeds or [base.seed]
    hidden = args.hidden or [base.hidden_sizes]
    lrs = args.lrs or [base.lr]
    out = []
    for seed, sizes, lr in itertools.product(seeds, hidden, lrs):
        name = f"seed{seed}-h{'x'.join(map(str, sizes))}-lr{lr:g}"
        out.append(Member(name, replace(base, seed=seed, hidden_sizes=tuple(sizes), lr=lr)))
    names = [m.name for m in out]
    if len(set(names)) != len(names):
        raise UsageError(f"expected distinct networks in the sweep, but got {', '.join(names)}")
    return out


def train_member(
    data: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]], member: Member
) -> TrainResult:
    """One task: train one network (quietly: many run at once)."""
    xt, yt, xv, yv, metadata = data
    return train(xt, yt, xv, yv, member.config, metadata, progress=False)


def train_members(
    ds: Dataset, metadata: dict[str, Any], grid: Sequence[Member], mapper: Mapper
) -> list[TrainResult]:
    """Every member trained on `ds`, as tasks of `mapper`, in the order of `grid`."""
    xt, yt, xv, yv = ds.split()
    cpus = max(m.config.threads for m in grid)
    return list(mapper(train_member, grid, shared=(xt, yt, xv, yv, metadata), cpus_per_task=cpus))


def heldout_trace(seed: int, duration_s: float = HELDOUT_DURATION_S) -> SpeedTrace:
    """A seeded drive of `duration_s` at 1 Hz from 62-75 km/h: in turn a pull at 0.1-0.5 m/s² up
    to 70-90 km/h and a slow-down at 0.1-0.4 m/s² down to 60-75 km/h, each followed by a cruise
    of 5-25 s."""
    rng = random.Random(f"heldout:{seed}")
    v = [rng.uniform(62.0, 75.0)]  # km/h
    pulling = True
    while len(v) <= duration_s:
        if pulling:
            target, rate = rng.uniform(max(70.0, v[-1] + 5.0), 90.0), rng.uniform(0.1, 0.5) * 3.6
        else:
            target, rate = rng.uniform(60.0, min(75.0, v[-1] - 5.0)), rng.uniform(0.1, 0.4) * 3.6
        while abs(target - v[-1]) > 1e-9:
            v.append(v[-1] + float(np.clip(target - v[-1], -rate, rate)))
        v += [v[-1]] * rng.randint(5, 25)
        pulling = not pulling
    speed_kmh = np.asarray(v[: int(duration_s) + 1])
    return SpeedTrace(np.arange(len(speed_kmh), dtype=float), speed_kmh / 3.6)


def heldout_masses(spec: DatasetSpec, n: int) -> list[float]:
    """`n` masses spread over the range, each in the middle of its n-th of it."""
    curb = spec.params.curb_mass_kg
    return [curb + (c + 0.5) / n * spec.range_t * 1000.0 for c in range(n)]


def _heldout_cycle(context: tuple[DatasetSpec, PipelineConfig], item: tuple[int, float]) -> Any:
    from vlsd.sim.scenario import CycleRun

    spec, config = context
    c, mass = item
    seed = HELDOUT_SEED_OFFSET + c
    run = CycleRun(
        road_and_wind_spec(mass, seed, "flat", "calm", sensors=spec.sensors, params=spec.params),
        heldout_trace(seed),
    )
    windows, _ = windows_of(run.frames(), config)
    return [w.x for w in windows]


def heldout_set(
    spec: DatasetSpec, config: PipelineConfig, n: int, mapper: Mapper
) -> tuple[np.ndarray, np.ndarray]:
    """The gated windows (N, T, F) of `n` held-out cycles and their masses (N,)."""
    masses = heldout_masses(spec, n)
    per_cycle = mapper(_heldout_cycle, list(enumerate(masses)), shared=(spec, config))
    xs, ys = [], []
    for mass, windows in zip(masses, per_cycle, strict=True):
        # a network reading the grade has none (NaN) until the accelerometer's offset is known
        finite = [x for x in windows if np.all(np.isfinite(x))]
        xs += finite
        ys += [mass] * len(finite)
    if not xs:
        raise UsageError(f"the {n} held-out cycles gave no gated window")
    return np.stack(xs), np.asarray(ys)


def _test_cycle(
    context: tuple[PipelineConfig, TruckProfile | None], item: tuple[int, float]
) -> Any:
    from vlsd.evaluate import condition_cycle

    config, truck = context
    k, mass = item
    return condition_cycle(mass, {"": config}, seed=k, truck=truck).windows[""]


def test_cycle_windows(
    spec: DatasetSpec,
    config: PipelineConfig,
    step_kg: float,
    mapper: Mapper,
    truck: TruckProfile | None = None,
) -> list[Any]:
    """The tailored WLTC's T1-T6 windows at curb + 0, step, ... over the range, the k-th with
    seed k, as `vlsd evaluate --mass-step-kg STEP` cuts them; the truck of profile `truck`
    (default: the class-2 reference truck, whose `params` `spec` must then have)."""
    curb = spec.params.curb_mass_kg
    masses = [curb + k * step_kg for k in range(int(spec.range_t * 1000.0 / step_kg + 1e-9) + 1)]
    per_mass = mapper(_test_cycle, list(enumerate(masses)), shared=(config, truck))
    return [w for windows in per_mass for w in windows]


def _rmse_and_worst(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
    return {
        "rmse_kg": round(float(np.sqrt(np.mean((pred - y) ** 2))), 1),
        "worst_pct": round(float(np.max(np.abs(pred - y) / y)) * 100.0, 2),
    }


def judge(
    name: str,
    model: LstmModel,
    heldout: tuple[np.ndarray, np.ndarray] | None,
    test_windows: Sequence[Any],
) -> dict[str, Any]:
    """A member's figures: validation, held-out cycles, the test cycle's T1-T6 max |error| %."""
    from vlsd.evaluate import evaluate

    t = model.metadata["training"]
    row: dict[str, Any] = {
        "name": name,
        "val_rmse_kg": round(float(t["best_val_rmse_kg"]), 1),
        "best_epoch": t.get("best_epoch"),  # none for an ensemble
        "wall_s": t["wall_s"],
    }
    if heldout is not None:
        x, y = heldout
        row["heldout"] = _rmse_and_worst(model.predict(x), y)
    if test_windows:
        table = evaluate({name: model}, test_windows)["table"][name]
        row["test"] = {w: v["max_abs_error_pct"] for w, v in table.items()}
        judged = [row["test"][w] for w in TEST_WINDOWS_JUDGED if row["test"][w] is not None]
        row["test_t13_worst_pct"] = max(judged) if judged else None
    return row


def pick(rows: Sequence[dict[str, Any]], by: str) -> int:
    """The index of the row with the lowest RMSE on `by` ("heldout" or "val"); the first of
    equals."""
    key = (lambda r: r["heldout"]["rmse_kg"]) if by == "heldout" else (lambda r: r["val_rmse_kg"])
    return min(range(len(rows)), key=lambda i: key(rows[i]))


def markdown(summary: dict[str, Any]) -> str:
    rows = summary["members"]
    lines = [
        f"# Sweep: {len(rows)} networks, R = {summary['range_t']:g} t, "
        f"picked by {summary['picked_by']}: {summary['picked']}",
        "",
        f"`{summary['command']}`",
        "",
        "| network | val RMSE kg | held-out RMSE kg | held-out worst % | test T1-T3 worst % "
        "| test T4 | T5 | best epoch | wall s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        h, t = r.get("heldout", {}), r.get("test", {})
        cells = [
            f"**{r['name']}**" if r["name"] == summary["picked"] else r["name"],
            r["val_rmse_kg"],
            h.get("rmse_kg", "-"),
            h.get("worst_pct", "-"),
            r.get("test_t13_worst_pct", "-"),
            t.get("T4", "-"),
            t.get("T5", "-"),
            "-" if r["best_epoch"] is None else r["best_epoch"],
            round(r["wall_s"]),
        ]
        lines.append("| " + " | ".join("-" if c is None else str(c) for c in cells) + " |")
    lines += ["", "The test cycle is reported, never used to pick (README, Training)."]
    return "\n".join(lines) + "\n"


def _steadiness(values: list[float | None]) -> dict[str, float] | None:
    vals = [v for v in values if v is not None]
    if len(vals) < 2:
        return None
    return {"min": min(vals), "max": max(vals), "sd": round(float(np.std(vals, ddof=1)), 3)}


def ensemble_of(ds: Dataset, grid: Sequence[Member], results: Sequence[TrainResult]) -> TrainResult:
    """Every member as one model file (`vlsd.model.ensemble`), its validation RMSE measured on
    the members' validation runs."""
    weights, metadata = merge([r.model() for r in results], names=[m.name for m in grid])
    _, _, xv, yv = ds.split()
    rmse = float(np.sqrt(np.mean((LstmModel(weights, metadata).predict(xv) - yv) ** 2)))
    metadata["training"] = {**metadata["training"], "best_val_rmse_kg": rmse}
    return TrainResult(weights, metadata)


def run_sweep(
    args: argparse.Namespace,
    ds: Dataset,
    spec: DatasetSpec,
    config: PipelineConfig,
    metadata: dict[str, Any],
) -> int:
    """`vlsd train` with --seeds / --hidden / --lrs: train, judge and pick; write the networks,
    the summary and the picked network."""
    from vlsd.cli.train import run_map, train_config
    from vlsd.truck.profile import load_profile

    pick_by = args.pick if args.heldout_cycles else "val"
    out_dir = Path(args.sweep_dir or args.output[: -len(".npz")] + ".sweep")
    out_dir.mkdir(parents=True, exist_ok=True)
    grid = members(train_config(args), args)
    mapper: Mapper = run_map(args) or partial(map_tasks, workers=1)
    say = partial(print, file=sys.stderr)
    say(f"sweep: {len(grid)} networks")
    results = train_members(ds, metadata, grid, mapper)
    for member, result in zip(grid, results, strict=True):  # saved before anything can fail
        result.save(str(out_dir / f"{member.name}.npz"))
    heldout = None
    if args.heldout_cycles:
        heldout = heldout_set(spec, config, args.heldout_cycles, mapper)
    test_windows = []
    if args.test_step_kg:
        truck = load_profile(args.truck)
        test_windows = test_cycle_windows(spec, config, args.test_step_kg, mapper, truck)
    judged = [(member.name, result) for member, result in zip(grid, results, strict=True)]
    if args.pick == "ensemble":  # judged as a row of its own, after the members
        judged.append((ENSEMBLE, ensemble_of(ds, grid, results)))
    rows = []
    for name, result in judged:
        rows.append(judge(name, result.model(), heldout, test_windows))
        say(f"  {name}: {json.dumps({k: v for k, v in rows[-1].items() if k != 'name'})}")
    singles = rows[: len(grid)]
    if args.pick == "ensemble":
        (chosen_name, picked), pick_by = judged[-1], "ensemble"
    else:
        chosen = pick(singles, pick_by)
        picked, chosen_name = results[chosen], grid[chosen].name
    picked.metadata["sweep"] = {
        "picked": chosen_name,
        "picked_by": pick_by,
        "members": [m.name for m in grid],
        "summary": str(out_dir / "summary.json"),
    }
    picked.save(args.output)
    summary = {
        "command": metadata["command"],
        "range_t": spec.range_t,
        "dataset": metadata["dataset"],
        "picked_by": pick_by,
        "picked": chosen_name,
        "heldout_cycles": args.heldout_cycles,
        "heldout_windows": 0 if heldout is None else len(heldout[1]),
        "test_step_kg": args.test_step_kg,
        "members": rows,
        "steadiness": {  # over the members (not the ensemble's row)
            "val_rmse_kg": _steadiness([r["val_rmse_kg"] for r in singles]),
            "heldout_rmse_kg": _steadiness([r.get("heldout", {}).get("rmse_kg") for r in singles]),
            "test_t13_worst_pct": _steadiness([r.get("test_t13_worst_pct") for r in singles]),
        },
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out_dir / "summary.md").write_text(markdown(summary))
    say(f"wrote {args.output} ({chosen_name}, picked by {pick_by}) and {out_dir}/")
    return 0


__all__ = [
    "ENSEMBLE",
    "Member",
    "ensemble_of",
    "heldout_set",
    "heldout_trace",
    "judge",
    "members",
    "pick",
    "run_sweep",
    "test_cycle_windows",
    "train_member",
    "train_members",
]
