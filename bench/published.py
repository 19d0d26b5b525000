"""The published estimate under several publishing rules, on the tailored WLTC under road and
wind conditions: how the defaults of `vlsd.aggregate.AggregateConfig` (published_from, the trip
fit's thresholds, the grade rule) were chosen, on seeds the evaluation does not use.

    .venv/bin/python bench/published.py --seed 12 --masses 6800,8400,10000 -o /tmp/published.json
        [--truck PROFILE] [--no-vdc2] [--rule NAME ...]

prints, per rule and condition, the worst |error| % after the first published value over the
masses and (in brackets) the latest first estimate in seconds of gated driving; "none k" when k
cycles never published. `vlsd evaluate --conditions` then judges the chosen defaults on its own
seed (0) at the 21 masses.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Mapping
from dataclasses import replace
from multiprocessing import Pool
from typing import Any

from vlsd.aggregate import ActivationRule, AggregateConfig
from vlsd.dataset import road_and_wind_spec
from vlsd.evaluate import CONDITIONS, ROAD_SEED_OFFSET, Condition, PublishedWatch
from vlsd.model import load_model
from vlsd.models import default_for
from vlsd.pipeline import PipelineConfig
from vlsd.session import Session
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun
from vlsd.truck.profile import DEFAULT_PROFILE, load_profile

DEFAULT = AggregateConfig()
RULES: Mapping[str, AggregateConfig] = {
    "fused (default)": DEFAULT,
    "fused, no grade rule": replace(
        DEFAULT, activation=replace(DEFAULT.activation, max_grade_pct=math.inf)
    ),
    # the fit alone the moment the two stop agreeing (the default before the taper)
    "fused, no taper": replace(DEFAULT, agreement_taper_sigmas=0.0),
    "fused, 2 sigmas": replace(DEFAULT, agreement_sigmas=2.0),
    "fused, 2 sigmas, fit floor 3 %": replace(DEFAULT, agreement_sigmas=2.0, fit_floor_pct=3.0),
    # the fit sure at 1 % / 0.7 % of standard error (1 % was the default before the fit's own
    # gate took in the lower gears)
    "fused, fit sure at 1 %": replace(DEFAULT, fit=replace(DEFAULT.fit, max_se_pct=1.0)),
    "fused, fit sure at 0.7 %": replace(DEFAULT, fit=replace(DEFAULT.fit, max_se_pct=0.7)),
    # the fit published from its own seconds at once and not carried over stops, as before
    # min_gated_seconds (with every accelerometer frame it is sure in the city, 1-1.6 % off)
    "fused, fit at once, not carried": replace(
        DEFAULT, fit=replace(DEFAULT.fit, min_gated_seconds=0, carry_sigmas=0.0)
    ),
    "fused, fit after 20 s gated, not carried": replace(
        DEFAULT, fit=replace(DEFAULT.fit, min_gated_seconds=20, carry_sigmas=0.0)
    ),
    "fused, fit after 20 s gated": replace(DEFAULT, fit=replace(DEFAULT.fit, min_gated_seconds=20)),
    "fused, fit sure at 0.5 %": replace(DEFAULT, fit=replace(DEFAULT.fit, max_se_pct=0.5)),
    # the fit alone waits for a network taking the road's windows: not at all (the default
    # before), up to 20 gated s (the default), up to 25
    "fused, fit does not wait for the network": replace(DEFAULT, network_wait_gated_s=0.0),
    "fused, fit waits for the network 25 s": replace(DEFAULT, network_wait_gated_s=25.0),
    "fit": replace(DEFAULT, published_from="fit"),
    "fused, intercept only": replace(DEFAULT, fit=replace(DEFAULT.fit, speed_term=False)),
    "fit, intercept only": replace(
        DEFAULT, published_from="fit", fit=replace(DEFAULT.fit, speed_term=False)
    ),
    # agreement once the fit's standard error is within 6 % (not 3 %), from 10 s: measured no
    # earlier (61 s against 63 s on the flat) and it let the network's -5 % in a tail wind through
    "fused, agreement from 6 % SE, 10 s": replace(
        DEFAULT, agreement_max_se_pct=6.0, fit=replace(DEFAULT.fit, min_seconds=10)
    ),
    # a truck without VDC2: its wheel speed's fit published at a wider standard error (it never
    # reaches the default 1 % on hills, where the grade it cannot measure is a disturbance)
    "fused, wheel fit sure at 2 %": replace(
        DEFAULT, fit=replace(DEFAULT.fit, wheel_max_se_pct=2.0)
    ),
    "fused, wheel fit sure at 3 %": replace(
        DEFAULT, fit=replace(DEFAULT.fit, wheel_max_se_pct=3.0)
    ),
    "network": replace(DEFAULT, published_from="network"),
    "network, no grade rule (the paper's)": AggregateConfig(
        published_from="network", activation=ActivationRule(max_grade_pct=math.inf)
    ),
}


def one_cycle(
    args: tuple[str, float, str, int, bool, tuple[str, ...], str],
) -> tuple[str, float, dict[str, Any]]:
    model_path, mass, condition, seed, vdc2, names, profile = args
    truck = load_profile(profile)
    model = load_model(model_path)
    road_seed = seed + ROAD_SEED_OFFSET
    road, wind = Condition(condition).specs(road_seed)
    sensors = SensorConfig(vdc2=vdc2, gearbox=truck.gearbox)
    spec = road_and_wind_spec(
        mass, seed, road, wind, road_seed, sensors=sensors, params=truck.params
    )
    config = PipelineConfig.for_model(model.metadata)
    sessions = {name: Session(model, config, RULES[name], truck=truck.params) for name in names}
    watch = PublishedWatch(mass, sessions, spec.start_s)
    for frame in CycleRun(spec).frames():
        watch.feed(to_message(frame))
    runs = watch.runs
    return condition, mass, {n: [r.worst_pct, r.first_gated_s, r.final_kg] for n, r in runs.items()}


def summary(
    results: list[tuple[str, float, dict[str, Any]]], names: list[str]
) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        per: dict[str, Any] = {}
        for condition, _mass, runs in results:
            worst, first, _final = runs[name]
            cell = per.setdefault(condition, {"worst_pct": 0.0, "latest_first_s": 0.0, "none": 0})
            if worst is None:
                cell["none"] += 1
            else:
                cell["worst_pct"] = max(cell["worst_pct"], worst)
                cell["latest_first_s"] = max(cell["latest_first_s"], first)
        out[name] = per
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="default: the shipped N4 of the profile")
    ap.add_argument("--truck", default=DEFAULT_PROFILE, help="truck profile (name or file)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--masses", default="6800,8400,10000")
    ap.add_argument("--seed", type=int, default=12, help="cycle k's seed: seed * 1000 + k")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--no-vdc2", action="store_true", help="a truck without VDC2: the fit on wheel speed only"
    )
    ap.add_argument(
        "--rule",
        action="append",
        choices=list(RULES),
        metavar="NAME",
        help="only this rule (repeatable; default: every rule of RULES)",
    )
    ap.add_argument("-o", "--output", default="published-rules.json")
    args = ap.parse_args()
    names = args.rule or list(RULES)
    if args.model is None:
        args.model = str(default_for(load_profile(args.truck).name))
    masses = [float(m) for m in args.masses.split(",")]
    conditions = args.conditions.split(",")
    jobs = [
        (args.model, m, c, args.seed * 1000 + k, not args.no_vdc2, tuple(names), args.truck)
        for c in conditions
        for k, m in enumerate(masses)
    ]
    t0 = time.time()
    with Pool(args.workers) as pool:
        results = list(pool.imap_unordered(one_cycle, jobs))
    table = summary(results, names)
    print(f"{len(jobs)} cycles in {time.time() - t0:.0f} s; worst |error| % (latest first, s)")
    print("| rule | " + " | ".join(conditions) + " |")
    print("|---" * (len(conditions) + 1) + "|")
    for name, per in table.items():
        cells = []
        for c in conditions:
            cell = per.get(c, {})
            text = f"{cell.get('worst_pct', 0):.2f} ({cell.get('latest_first_s', 0):.0f} s)"
            if cell.get("none") == len(masses):
                text = "–"
            if cell.get("none"):
                text += f", none {cell['none']}"
            cells.append(text)
        print(f"| {name} | " + " | ".join(cells) + " |")
    with open(args.output, "w") as f:
        json.dump({"args": vars(args), "summary": table, "cycles": results}, f, indent=1)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
