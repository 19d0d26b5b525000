"""The trip fit and the published mass through one tailored WLTC cycle, every 20 s of cycle
time: how sure the fit is, how far off, and when it is published.

    .venv/bin/python bench/fit_trace.py MASS_KG CONDITION SEED [--config FILE]

CONDITION as `vlsd evaluate --conditions` (flat, hills1.5, grade-2, head5, ...); SEED the
cycle's own (`vlsd evaluate --seed S` gives its k-th mass the seed S * 1000 + k). `--config`:
the daemon's configuration, whose aggregation section the session publishes under. Prints a line
per 20 s (s of gated driving, the network's median, the fit: error %, standard error %, seconds,
publishable) and the first published value with the worst error after it.
"""

from __future__ import annotations

import argparse
import math

from vlsd.aggregate import AggregateConfig
from vlsd.dataset import road_and_wind_spec
from vlsd.evaluate import ROAD_SEED_OFFSET, Condition
from vlsd.model import load_model
from vlsd.models import shipped
from vlsd.pipeline import PipelineConfig
from vlsd.session import Session
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun


def _pct(value: float, mass: float) -> str:
    return f"{100 * (value / mass - 1):+.2f} %"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mass_kg", type=float)
    ap.add_argument("condition")
    ap.add_argument("seed", type=int)
    ap.add_argument("--config", help="the daemon's configuration (its aggregation section)")
    args = ap.parse_args()
    aggregate = AggregateConfig()
    if args.config:
        from vlsd.config import load_config

        aggregate = load_config(args.config).aggregate_config()
    model = load_model(str(shipped()))
    road_seed = args.seed + ROAD_SEED_OFFSET
    road, wind = Condition(args.condition).specs(road_seed)
    spec = road_and_wind_spec(args.mass_kg, args.seed, road, wind, road_seed)
    session = Session(model, PipelineConfig.for_model(model.metadata), aggregate)
    mass = args.mass_kg
    look_s, first, worst = -1.0, None, 0.0
    for frame in CycleRun(spec).frames():
        msg = to_message(frame)
        session.feed(msg)
        t = msg.timestamp - spec.start_s
        if t < look_s:
            continue
        look_s = math.floor(t) + 1.0
        gated = session.stats().samples_accepted / session.config.sample_rate_hz
        published = session.current().mass_kg
        if published is not None:
            first = first or (round(t), gated, _pct(published, mass))
            worst = max(worst, abs(100 * (published / mass - 1)))
        if int(t) % 20:
            continue
        agg = session._aggregator
        median, spread, distinct = agg._combine()
        fit = agg._fit
        net = "-" if median is None else f"{_pct(median, mass)} ({distinct} distinct)"
        fitted = "-"
        if fit is not None:
            fitted = f"{_pct(fit.mass_kg, mass)} +- {fit.se_pct:.2f} % over {fit.seconds} s"
            fitted += f" ({fit.gated_seconds} gated), publishable {agg._fit_ok}"
        shown = "-" if published is None else _pct(published, mass)
        print(f"{t:6.0f} s  gated {gated:5.1f} s  network {net}  fit {fitted}  published {shown}")
    if first is None:
        print("nothing published")
    else:
        print(f"first published at {first[0]} s ({first[1]:.1f} s gated): {first[2]}; "
              f"worst after it {worst:.2f} %")  # fmt: skip


if __name__ == "__main__":
    main()
