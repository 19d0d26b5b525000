"""`vlsd evaluate`: the paper's test protocol on the tailored WLTC (networks and RLS baseline)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vlsd.cli import COMMANDS
from vlsd.errors import UsageError


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help=COMMANDS["evaluate"][1],
        description="Simulate the tailored WLTC class 2 at 21 masses (curb + 0..4000 kg), cut "
        "the windows T1-T6 and report, per network, the max |error| in each window over its "
        "mass range, for the LSTM and the RLS baseline. Writes evaluation.{md,json,png}.",
    )
    p.add_argument("models", nargs="*", help="model files (default: the shipped N1-N4)")
    p.add_argument("-o", "--output", default="out/evaluation", help="folder for md/json/png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mass-step-kg", type=float, default=200.0, help="test mass spacing")
    p.add_argument("--no-rls", action="store_true", help="skip the RLS baseline")
    p.add_argument("--workers", type=int, default=None)
    p.set_defaults(func=_do_evaluate)


def _do_evaluate(args: argparse.Namespace) -> int:
    from vlsd import models as shipped
    from vlsd.evaluate import evaluate, markdown, test_set, write
    from vlsd.model.file import load_model
    from vlsd.pipeline import PipelineConfig
    from vlsd.rls import RlsMassEstimator
    from vlsd.truck import REFERENCE_TRUCK

    paths = {Path(m).stem: Path(m) for m in args.models} or shipped.available()
    if not paths:
        raise UsageError("no models: expected model files, or the shipped vlsd/models/N*.npz")
    models = {name: load_model(str(p)) for name, p in paths.items()}
    if args.mass_step_kg <= 0:
        raise UsageError(f"--mass-step-kg: expected > 0, but got {args.mass_step_kg}")
    curb = REFERENCE_TRUCK.curb_mass_kg
    masses = [curb + k * args.mass_step_kg for k in range(int(4000 / args.mass_step_kg) + 1)]
    by_config: dict[str, list[str]] = {}
    configs: dict[str, PipelineConfig] = {}
    for name, m in models.items():
        cfg = PipelineConfig.for_model(m.metadata)
        key = repr(cfg.spec())
        by_config.setdefault(key, []).append(name)
        configs[key] = cfg
    result: dict[str, dict[str, object]] = {"table": {}, "estimates": {}, "gate": {}}
    for key, names in by_config.items():
        windows = test_set(configs[key], masses, seed=args.seed, workers=args.workers)
        part = evaluate(
            {n: models[n] for n in names}, windows, None if args.no_rls else RlsMassEstimator()
        )
        for k in result:
            result[k].update(part[k])
    paths_out = write(result, args.output)
    print(markdown(result))
    print(f"wrote {', '.join(str(p) for p in paths_out.values())}", file=sys.stderr)
    return 0
