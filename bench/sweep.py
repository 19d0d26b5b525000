"""A small training sweep on the engine: serially (1 worker, this process) against local Ray on 2
workers, wall and CPU seconds; with --steadiness, an ensemble of seeds against a selection on
held-out cycles, judged on the test cycle.

    .venv/bin/python bench/sweep.py --seeds 0,1,2 --epochs 3 --json out/bench-sweep.json
    .venv/bin/python bench/sweep.py --steadiness --groups 3 --per-group 2 --range-t 1 \\
        --stride 4 --epochs 40 --workers 2 --json out/bench-sweep-steadiness.json

CPU seconds are those of this process plus, on Ray, the tasks' own (each measures its work);
the Ray daemons' CPU is not in them. On a shared machine the CPU figures are what the work costs,
the wall figures what it took here (the load average is in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from vlsd.dataset import Dataset, DatasetSpec, build
from vlsd.evaluate import evaluate
from vlsd.fleet.engine import map_tasks, start_ray
from vlsd.model.runtime import LstmModel
from vlsd.pipeline import FEATURES, PipelineConfig
from vlsd.train.loop import TrainConfig, TrainResult
from vlsd.train.sweep import (
    TEST_WINDOWS_JUDGED,
    Member,
    heldout_set,
    pick,
    test_cycle_windows,
    train_member,
)

CONFIG = PipelineConfig(accel_source="wheel")


def _timed(call: tuple[Callable[..., Any], tuple[Any, ...]]) -> tuple[Any, float]:
    """One task: (fn(*args), its CPU seconds in the worker)."""
    fn, args = call
    cpu0 = time.process_time()
    return fn(*args), time.process_time() - cpu0


class Meter:
    """A mapper like `map_tasks` that adds up the CPU seconds its tasks report."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.task_cpu_s = 0.0

    def __call__(
        self, fn: Callable[..., Any], items: Sequence[Any], shared: Any = None, **kw: Any
    ) -> Iterator[Any]:
        head = () if shared is None else (shared,)
        calls = [(fn, (*head, item)) for item in items]
        for result, cpu_s in map_tasks(_timed, calls, workers=self.workers, **kw):
            self.task_cpu_s += cpu_s
            yield result


def metadata_of(spec: DatasetSpec) -> dict[str, Any]:
    curb = spec.params.curb_mass_kg
    return {
        **CONFIG.spec(),
        "feature_units": [f.rsplit("_", 1)[-1] for f in FEATURES],
        "mass_range_kg": [curb, curb + spec.range_t * 1000.0],
    }


def timed_sweep(
    spec: DatasetSpec, grid: list[Member], workers: int
) -> tuple[dict[str, float], Dataset, list[TrainResult]]:
    """Build the dataset and train `grid` on `workers` (1: this process; else local Ray)."""
    meter = Meter(workers)
    t0, cpu0 = time.monotonic(), time.process_time()
    started = workers > 1 and start_ray(workers, None)
    t_ready = time.monotonic()
    ds = build(spec, CONFIG, workers=1, cache=False, progress=False, map_runs=meter)
    t_data, data_cpu = time.monotonic(), meter.task_cpu_s
    xt, yt, xv, yv = ds.split()
    shared = (xt, yt, xv, yv, metadata_of(spec))
    results = list(meter(train_member, grid, shared=shared))
    t_end = time.monotonic()
    if started:
        import ray

        ray.shutdown()
    driver_cpu = time.process_time() - cpu0
    own = meter.task_cpu_s if workers > 1 else 0.0  # serial: the tasks are this process's CPU
    return (
        {
            "workers": workers,
            "ray_start_s": round(t_ready - t0, 2),
            "dataset_wall_s": round(t_data - t_ready, 2),
            "train_wall_s": round(t_end - t_data, 2),
            "wall_s": round(time.monotonic() - t0, 2),
            "dataset_task_cpu_s": round(data_cpu, 2),
            "train_task_cpu_s": round(meter.task_cpu_s - data_cpu, 2),
            "cpu_s": round(driver_cpu + own, 2),
            "loadavg_1min_end": os.getloadavg()[0],
        },
        ds,
        results,
    )


def t13(table_row: dict[str, Any]) -> float:
    return max(table_row[w]["max_abs_error_pct"] for w in TEST_WINDOWS_JUDGED)


class MeanOf:
    """An ensemble's estimate: the mean of its networks' (what a K-network file would run)."""

    def __init__(self, models: Sequence[LstmModel]) -> None:
        self.models = list(models)
        self.metadata = self.models[0].metadata

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.mean([m.predict(x) for m in self.models], axis=0)


def steadiness(args: argparse.Namespace, spec: DatasetSpec, base: TrainConfig) -> dict[str, Any]:
    """G groups of K seeds: per group the network picked on held-out cycles and the ensemble of
    its K, both judged on the test cycle; the spread over groups says which is steadier."""
    k, g = args.per_group, args.groups
    grid = [Member(f"seed{s}", replace(base, seed=s)) for s in range(k * g)]
    meter = Meter(args.workers)
    if args.workers > 1:
        start_ray(args.workers, None)
    t0 = time.monotonic()
    ds = build(spec, CONFIG, progress=False, map_runs=meter)
    xt, yt, xv, yv = ds.split()
    results = list(meter(train_member, grid, shared=(xt, yt, xv, yv, metadata_of(spec))))
    hx, hy = heldout_set(spec, CONFIG, args.heldout_cycles, meter)
    windows = test_cycle_windows(spec, CONFIG, args.test_step_kg, meter)
    models = [r.model() for r in results]
    singles = [t13(evaluate({"m": m}, windows)["table"]["m"]) for m in models]
    rows = [
        {
            "val_rmse_kg": float(r.metadata["training"]["best_val_rmse_kg"]),
            "heldout": {"rmse_kg": float(np.sqrt(np.mean((m.predict(hx) - hy) ** 2)))},
        }
        for r, m in zip(results, models, strict=True)
    ]
    groups = []
    for j in range(g):
        idx = list(range(j * k, (j + 1) * k))
        chosen = idx[pick([rows[i] for i in idx], "heldout")]
        by_val = idx[pick([rows[i] for i in idx], "val")]
        ensemble = MeanOf([models[i] for i in idx])
        table = evaluate({"e": ensemble}, windows)["table"]["e"]  # type: ignore[dict-item]
        groups.append(
            {
                "seeds": idx,
                "picked_heldout_t13_pct": singles[chosen],
                "picked_val_t13_pct": singles[by_val],
                "ensemble_t13_pct": t13(table),
                "ensemble_heldout_rmse_kg": round(
                    float(np.sqrt(np.mean((ensemble.predict(hx) - hy) ** 2))), 1
                ),
            }
        )
    window = windows[0].x if windows[0].x is not None else hx[0]
    one_us, ensemble_us = _inference_us(models[:1], window), _inference_us(models[:k], window)

    def spread(values: list[float]) -> dict[str, float]:
        sd = statistics.stdev(values) if len(values) > 1 else 0.0
        return {
            "mean": round(statistics.mean(values), 3),
            "sd": round(sd, 3),
            "min": min(values),
            "max": max(values),
        }

    return {
        "networks": len(grid),
        "per_group": k,
        "groups": groups,
        "single_t13_pct": singles,
        "single_val_rmse_kg": [round(r["val_rmse_kg"], 1) for r in rows],
        "single_heldout_rmse_kg": [round(r["heldout"]["rmse_kg"], 1) for r in rows],
        "spread_t13_pct": {
            "single": spread(singles),
            "picked_heldout": spread([x["picked_heldout_t13_pct"] for x in groups]),
            "picked_val": spread([x["picked_val_t13_pct"] for x in groups]),
            "ensemble": spread([x["ensemble_t13_pct"] for x in groups]),
        },
        "inference_us_per_window": {"one": one_us, "ensemble": ensemble_us},
        "heldout_windows": len(hy),
        "wall_s": round(time.monotonic() - t0, 1),
        "task_cpu_s": round(meter.task_cpu_s, 1),
    }


def _inference_us(models: Sequence[LstmModel], window: np.ndarray) -> float:
    """Median µs for the K networks of an ensemble to estimate one window (the daemon's case)."""
    times = []
    for _ in range(200):
        t = time.perf_counter()
        for m in models:
            m.predict_one(window)
        times.append(time.perf_counter() - t)
    return round(float(np.median(times)) * 1e6, 1)


def report_inference(k: int, path: str) -> None:
    """One window (drawn within the normalisation's range) through N1 and through N1..Nk."""
    from vlsd import models
    from vlsd.model.file import load_model

    shipped = [load_model(str(models.shipped(f"N{i}"))) for i in range(1, k + 1)]
    norm = shipped[0].metadata["normalisation"]
    lo, hi = np.asarray(norm["feature_min"]), np.asarray(norm["feature_max"])
    u = np.random.default_rng(0).uniform(size=(shipped[0].window_len, len(lo)))
    window = lo + u * (hi - lo)
    figures = {
        "one_us": _inference_us(shipped[:1], window),
        "k": k,
        "k_us": _inference_us(shipped, window),
        "loadavg_1min": os.getloadavg()[0],
    }
    print(
        f"one window: 1 network {figures['one_us']} µs, {k} one after another "
        f"{figures['k_us']} µs (median of 200; load {figures['loadavg_1min']:.1f})"
    )
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as out:
        json.dump(figures, out, indent=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--range-t", type=float, default=4.0)
    parser.add_argument("--masses", type=int, default=3, help="masses of the grid (9: paper)")
    parser.add_argument("--stride", type=int, default=20, help="every n-th manoeuvre")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2, help="Ray workers of the second run")
    parser.add_argument("--steadiness", action="store_true", help="ensemble against selection")
    parser.add_argument("--groups", type=int, default=3)
    parser.add_argument("--per-group", type=int, default=2)
    parser.add_argument("--heldout-cycles", type=int, default=6)
    parser.add_argument("--test-step-kg", type=float, default=200.0)
    parser.add_argument(
        "--inference",
        type=int,
        default=0,
        metavar="K",
        help="only time one window through 1 and K (<= 4) shipped networks",
    )
    parser.add_argument("--json", default="out/bench-sweep.json")
    args = parser.parse_args()
    if args.inference:
        report_inference(args.inference, args.json)
        return
    masses = 9 if args.steadiness else args.masses
    spec = DatasetSpec(range_t=args.range_t, masses=masses, manoeuvre_stride=args.stride)
    base = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, dropout=0.0, threads=1)
    base = replace(base, lr_drop_every=None, lr_drop_factor=0.5)
    report: dict[str, Any] = {
        "args": vars(args),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    if args.steadiness:
        report["steadiness"] = steadiness(args, spec, base)
        s = report["steadiness"]
        print(
            f"{s['networks']} networks in {args.groups} groups of {args.per_group}, "
            f"test T1-T3 worst % over the groups (mean, sd):"
        )
        for name, v in s["spread_t13_pct"].items():
            print(
                f"  {name:15s} mean {v['mean']:6.2f}  sd {v['sd']:5.2f}  "
                f"[{v['min']:.2f}, {v['max']:.2f}]"
            )
        us = s["inference_us_per_window"]
        print(
            f"one window, one network: {us['one']} µs; the ensemble of {args.per_group} "
            f"(one after another): {us['ensemble']} µs"
        )
    else:
        grid = [Member(f"seed{s}", replace(base, seed=int(s))) for s in args.seeds.split(",")]
        runs = []
        weights = []
        for workers in (1, args.workers):
            figures, ds, results = timed_sweep(spec, grid, workers)
            runs.append(figures)
            weights.append([r.weights for r in results])
            print(
                f"{workers} worker(s): {len(ds.x)} windows from {len(spec.runs())} runs, "
                f"{len(grid)} networks x {args.epochs} epochs: wall {figures['wall_s']} s "
                f"(Ray start {figures['ray_start_s']}, dataset {figures['dataset_wall_s']}, "
                f"training {figures['train_wall_s']}), CPU {figures['cpu_s']} s"
            )
        pairs = zip(weights[0], weights[1], strict=True)
        same = all(np.array_equal(a[key], b[key]) for a, b in pairs for key in a)
        print(f"same weights on 1 and {args.workers} workers: {same}")
        report["runs"] = runs
        report["same_weights"] = same
        report["speedup_wall"] = round(runs[0]["wall_s"] / runs[1]["wall_s"], 2)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as out:
        json.dump(report, out, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
