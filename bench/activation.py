"""Derive the activation rule from measured errors, then show it on the test cycle.

1. Simulates the tailored WLTC at several masses, runs it through the daemon's pipeline (the real
   gate), estimates every accepted window with the model, and relates each window's error to what
   the rule can see (mean pedal, mean acceleration, largest pedal release).
2. Scans rule thresholds: for each, the share of windows kept and the 95th-percentile and maximum
   |error| of what is kept; picks the rule with the lowest maximum error that keeps >= --min-keep
   of the windows.
3. Replays each cycle through the session (pipeline + model + aggregation with that rule): the
   published estimate's worst error after convergence, and when the first estimate came (cycle
   time, and seconds of gated top-gear driving by then).
4. Scans the convergence rule (`min_windows` x `min_separation_s`) with that activation rule: the
   worst published error over the cycles and the latest first estimate. `--rule` fixes the
   activation rule, so the scan can be judged on seeds and masses it was not derived on.
   `--conditions` drives every mass under each road and wind (`vlsd.evaluate.Condition`, e.g.
   flat,hills1.5,grade+2,head5; the hills and gusts drawn from the seed as in `vlsd evaluate`).

    .venv/bin/python bench/activation.py [--model vlsd/models/N4.npz] [--masses 6800,8800,10800]
    .venv/bin/python bench/activation.py --seed 300 --rule 0,0.15,40 \
        --masses 7000,7400,7600,8000,8400,8600,9000,9400,9600,10000,10400
    .venv/bin/python bench/activation.py --conditions flat,hills1.5,hills3,grade+2,grade-2,head5
"""

from __future__ import annotations

import argparse
import itertools
import json
from multiprocessing import get_context
from pathlib import Path
from typing import cast

import numpy as np

from vlsd.aggregate import ActivationRule, AggregateConfig, Aggregator
from vlsd.dataset import road_and_wind_spec
from vlsd.evaluate import ROAD_SEED_OFFSET, Condition
from vlsd.model.file import load_model
from vlsd.models import shipped
from vlsd.pipeline import FEATURES, Pipeline, PipelineConfig
from vlsd.sim.scenario import CycleRun

PEDAL, ACCEL, SPEED = (FEATURES.index(f) for f in ("pedal_pct", "accel_mps2", "speed_mps"))


Windows = list[tuple[float, float, np.ndarray]]


def cycle(
    job: tuple[float, int, dict[str, object], str],
) -> tuple[float, Windows, float, list[int]]:
    """(mass, [(t_end from cycle start, t_start, window x)], first top-gear time, gated samples
    accepted by the end of each window), on the road and in the wind of the condition."""
    mass, seed, cfg, condition = job
    road_seed = seed + ROAD_SEED_OFFSET
    road, wind = Condition(condition).specs(road_seed)
    spec = road_and_wind_spec(mass, seed, road, wind, road_seed)
    run = CycleRun(spec)
    p = Pipeline(PipelineConfig(**cfg))  # type: ignore[arg-type]
    out = []
    gated = []
    first_top = None
    for t, cid, data in run.frames():
        for w in p.feed(t, cid, data):
            out.append((w.t_end_s - spec.start_s, w.t_start_s - spec.start_s, w.x))
            gated.append(p.stats().samples_accepted)
    for row in run.truth:  # first time in top gear, clutch closed, >= 60 km/h
        t_run, v, gear, engaged = (cast(float, row[i]) for i in (1, 3, 5, 11))
        if first_top is None and gear == 6 and engaged and v * 3.6 >= 60:
            first_top = t_run
    return mass, out, first_top or float("nan"), gated


def features(x: np.ndarray) -> tuple[float, float, float]:
    pedal = x[:, PEDAL]
    release = float(np.max(np.maximum.accumulate(pedal) - pedal))
    return float(pedal.mean()), float(x[:, ACCEL].mean()), release


def replay_cycle(
    c: tuple[float, Windows, float, list[int]],
    est: np.ndarray,
    agg_cfg: AggregateConfig,
    rate_hz: float,
) -> dict[str, object]:
    """One cycle's windows through the aggregation: when the first estimate came (cycle time,
    and seconds of gated top-gear driving by then) and the worst error published after it."""
    mass, windows, first_top, gated = c
    agg = Aggregator(agg_cfg)
    first = first_gated = None
    worst = 0.0
    for (t_end, _t0, x), e, n in zip(windows, est, gated, strict=True):
        agg.add_window(t_end, float(e), x)
        p = agg.current()
        if p.mass_kg is not None:
            if first is None:
                first, first_gated = t_end, round(n / rate_hz, 1)
            worst = max(worst, abs(100 * (p.mass_kg - mass) / mass))
    return {
        "mass_kg": mass, "first_estimate_s": first, "first_estimate_gated_s": first_gated,
        "first_top_gear_s": first_top, "final_kg": agg.current().mass_kg,
        "worst_after_convergence_pct": round(worst, 2),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(shipped()))
    ap.add_argument("--masses", default="6800,7800,8800,9800,10800")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--min-keep", type=float, default=0.3)
    ap.add_argument("--json", default="out/bench-activation.json")
    ap.add_argument("--conditions", default="flat", help="roads and winds, comma-separated")
    ap.add_argument(
        "--rule",
        help="PEDAL,ACCEL,RELEASE: judge this activation rule (e.g. the shipped 0,0.15,40 on "
        "other seeds and masses) instead of choosing one from these cycles",
    )
    args = ap.parse_args()
    model = load_model(args.model)
    cfg = PipelineConfig.for_model(model.metadata)
    masses = [float(m) for m in args.masses.split(",")]
    conditions = args.conditions.split(",")
    jobs = [
        (m, args.seed + k + 1000 * j, cfg.to_dict(), c)
        for j, c in enumerate(conditions)
        for k, m in enumerate(masses)
    ]
    with get_context("fork").Pool(2) as pool:
        cycles = pool.map(cycle, jobs)
    estimates = [
        model.predict(np.stack([x for *_t, x in c[1]])) if c[1] else np.zeros(0) for c in cycles
    ]
    rows = []
    for (mass, windows, _first, _gated), est in zip(cycles, estimates, strict=True):
        if not windows:
            continue
        for (t_end, _t0, x), e in zip(windows, est, strict=True):
            rows.append((mass, t_end, 100 * (e - mass) / mass, *features(x)))
    r = np.array(rows)
    err, mp, ma, rel = np.abs(r[:, 2]), r[:, 3], r[:, 4], r[:, 5]
    print(f"{len(r)} gated windows over {len(masses)} cycles; all: p95 |e| "
          f"{np.percentile(err, 95):.2f} %, max {err.max():.2f} %")  # fmt: skip

    def judge(p_min: float, a_min: float, rel_max: float) -> dict[str, float] | None:
        """A rule's share of windows kept and the p95 and worst |error| of those (None: < 5)."""
        keep = (mp >= p_min) & (ma >= a_min) & (rel <= rel_max)
        if keep.sum() < 5:
            return None
        return {
            "min_mean_pedal_pct": p_min, "min_mean_accel_mps2": a_min,
            "max_pedal_release_pct": rel_max, "keep": round(float(keep.mean()), 3),
            "p95_pct": round(float(np.percentile(err[keep], 95)), 2),
            "max_pct": round(float(err[keep].max()), 2),
        }  # fmt: skip

    grid = itertools.product(
        (0, 10, 20, 30, 40, 50, 60, 70),
        (-0.3, -0.1, 0.0, 0.05, 0.1, 0.15, 0.2),
        (5, 10, 20, 40, 100),
    )
    scan = [j for rule in grid if (j := judge(*rule)) is not None]
    if args.rule:
        given = judge(*(float(v) for v in args.rule.split(",")))
        if given is None:
            raise SystemExit(
                f"Expected --rule to keep at least 5 windows, but {args.rule} keeps fewer."
            )
        best = {**given, "given": True}
    else:
        ok = [s for s in scan if s["keep"] >= args.min_keep]
        best = min(ok, key=lambda s: (s["max_pct"], -s["keep"]))
    print("chosen rule:", best)
    rule = ActivationRule(best["min_mean_pedal_pct"], best["min_mean_accel_mps2"],
                          best["max_pedal_release_pct"])  # fmt: skip
    rate_hz = cfg.sample_rate_hz
    cycle_results = [
        {"condition": job[3], **replay_cycle(c, e, AggregateConfig(activation=rule), rate_hz)}
        for c, e, job in zip(cycles, estimates, jobs, strict=True)
    ]
    for row in cycle_results:
        print(row)
    convergence = []
    for min_windows, share in itertools.product((1, 2, 3, 4), (1.0, 0.8, 0.6, 0.5, 0.4, 0.3)):
        agg_cfg = AggregateConfig(
            activation=rule, min_windows=min_windows, min_separation_s=share * cfg.window_s
        )
        res = [replay_cycle(c, e, agg_cfg, rate_hz) for c, e in zip(cycles, estimates, strict=True)]
        convergence.append({
            "min_windows": min_windows, "min_separation_s": share * cfg.window_s,
            "worst_after_convergence_pct": max(r["worst_after_convergence_pct"] for r in res),
            "latest_first_estimate_gated_s": max(r["first_estimate_gated_s"] or 1e9 for r in res),
            "cycles_never_published": sum(r["first_estimate_s"] is None for r in res),
        })  # fmt: skip
        print("convergence rule:", convergence[-1])
    out = {"model": args.model, "windows": len(r), "chosen": best, "cycles": cycle_results,
           "convergence_scan": convergence, "scan": scan}  # fmt: skip
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
