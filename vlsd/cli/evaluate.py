"""`vlsd evaluate`: the paper's test protocol on the tailored WLTC (networks and RLS baseline)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vlsd.cli import add_command, add_truck_option, reference_truck_only, require_extra
from vlsd.errors import UsageError


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "evaluate",
        "Simulate the tailored WLTC class 2 at 21 masses (curb + 0..4000 kg), cut "
        "the windows T1-T6 and report, per network, the max |error| in each window over its "
        "mass range, for the LSTM and the RLS baselines, and the published estimate's worst "
        "error, on each road and wind condition. Writes evaluation.{md,json,png}.",
    )
    p.add_argument("models", nargs="*", help="model files (default: the shipped N1-N4)")
    p.add_argument("-o", "--output", default="out/evaluation", help="folder for md/json/png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mass-step-kg", type=float, default=200.0, help="test mass spacing")
    p.add_argument("--no-rls", action="store_true", help="skip the RLS baseline")
    p.add_argument("--workers", type=int, default=None)
    add_truck_option(p)
    p.add_argument(
        "--published",
        default=None,
        help="comma-separated model names (file stems) whose published estimate is simulated "
        "through the daemon's session (default: every model)",
    )
    p.add_argument(
        "--conditions",
        default=None,
        help="comma-separated roads and winds: flat, hillsA (rolling hills, amplitude A %%), "
        "gradeG (constant, e.g. grade+2), headV, tailV (m/s), gustsV (default: all of "
        "vlsd.evaluate.CONDITIONS: flat, hills 1.5 and 3 %%, grade +-2 %%, 5 m/s head and tail)",
    )
    p.set_defaults(func=_do_evaluate)


def _do_evaluate(args: argparse.Namespace) -> int:
    require_extra("matplotlib", "vlsd evaluate (its evaluation.png)")
    from vlsd import models as shipped
    from vlsd.evaluate import CONDITIONS, Condition, evaluate_conditions, markdown, write
    from vlsd.model.file import load_model
    from vlsd.truck import REFERENCE_TRUCK
    from vlsd.truck.profile import check_model_profile

    truck = reference_truck_only(args.truck, "evaluate")
    paths = {Path(m).stem: Path(m) for m in args.models} or shipped.available()
    if not paths:
        raise UsageError("no models: expected model files, or the shipped vlsd/models/N*.npz")
    models = {name: load_model(str(p)) for name, p in paths.items()}
    for name, m in models.items():
        check_model_profile(m.metadata, truck, f"model {paths[name]}")
    if args.mass_step_kg <= 0:
        raise UsageError(f"--mass-step-kg: expected > 0, but got {args.mass_step_kg}")
    try:
        names = CONDITIONS if args.conditions is None else args.conditions.split(",")
        conditions = [Condition(c.strip()) for c in names if c.strip()]
    except ValueError as exc:
        raise UsageError(f"--conditions: {exc}") from None
    if not conditions:
        raise UsageError(f"--conditions: expected at least one, but got {args.conditions!r}")
    published = list(models) if args.published is None else args.published.split(",")
    unknown = [n for n in published if n not in models]
    if unknown:
        raise UsageError(
            f"--published: expected names among {', '.join(models)}, but got {unknown}"
        )
    curb = REFERENCE_TRUCK.curb_mass_kg
    masses = [curb + k * args.mass_step_kg for k in range(int(4000 / args.mass_step_kg) + 1)]
    result = evaluate_conditions(
        models,
        conditions,
        masses,
        seed=args.seed,
        rls=not args.no_rls,
        workers=args.workers,
        published=published,
    )
    paths_out = write(result, args.output)
    print(markdown(result))
    print(f"wrote {', '.join(str(p) for p in paths_out.values())}", file=sys.stderr)
    return 0
