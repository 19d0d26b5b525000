"""`vlsd evaluate`: the paper's test protocol on the tailored WLTC (networks and RLS baseline)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from vlsd.cli import add_command, add_truck_option, require_extra
from vlsd.errors import UsageError

if TYPE_CHECKING:
    from vlsd.truck.profile import TruckProfile


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "evaluate",
        "Simulate the tailored WLTC class 2 at 21 masses (curb + 0..4000 kg for the class-2 "
        "truck, another profile's curb + 0..its protocol_load_kg, --truck), cut the windows "
        "T1-T6 and report, per network, the max |error| in each window over its mass range, "
        "for the LSTM and the RLS baselines, and the published estimate's worst error, on each "
        "road and wind condition. Writes evaluation.{md,json,png}.",
    )
    p.add_argument(
        "models", nargs="*", help="model files (default: the shipped N1-N4 of class2-rigid)"
    )
    p.add_argument("-o", "--output", default="out/evaluation", help="folder for md/json/png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--mass-step-kg",
        type=float,
        default=None,
        help="test mass spacing (default: 21 masses, 200 kg for class2-rigid, 1,200 kg for "
        "class5-tractor)",
    )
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
        "--grade-model",
        default=None,
        metavar="MODEL",
        help="a model that reads the grade (a file, or a shipped name: N4g): each published "
        "model trained on flat roads is also simulated paired with it (N4+N4g: its windows on "
        "grades go to MODEL)",
    )
    p.add_argument(
        "--carried-offset",
        action="store_true",
        help="the published estimates that read the grade start each cycle from the "
        "accelerometer's offset of a previous trip of the same truck (the daemon's state file "
        "carries it); default: learned from nothing in the cycle",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the daemon's configuration: its aggregation section (activation, trip fit, "
        "publishing thresholds) applies to the published estimates; each publishing rule is "
        "still simulated",
    )
    p.add_argument(
        "--conditions",
        default=None,
        help="comma-separated roads and winds: flat, hillsA (rolling hills, amplitude A %%), "
        "gradeG (constant, e.g. grade+2), headV, tailV (m/s), gustsV (default: all of "
        "vlsd.evaluate.CONDITIONS: flat, hills 1.5 and 3 %%, grade +-2 %%, 5 m/s head and tail)",
    )
    p.set_defaults(func=_do_evaluate)


def test_masses(truck: TruckProfile, step_kg: float | None = None) -> list[float]:
    """The protocol's test masses for `truck`: curb + 0, step, ... up to its `protocol_load_kg`
    (default step: 21 masses, the class-2 truck's 200 kg)."""
    if step_kg is None:
        return list(truck.test_masses())
    curb = truck.params.curb_mass_kg
    return [curb + k * step_kg for k in range(int(truck.protocol_load_kg / step_kg) + 1)]


def _do_evaluate(args: argparse.Namespace) -> int:
    require_extra("matplotlib", "vlsd evaluate (its evaluation.png)")
    from vlsd import models as shipped
    from vlsd.evaluate import CONDITIONS, Condition, evaluate_conditions, markdown, write
    from vlsd.model.file import load_model
    from vlsd.truck.profile import DEFAULT_PROFILE, check_model_profile, load_profile

    truck = load_profile(args.truck)
    paths = {Path(m).stem: Path(m) for m in args.models}
    if not paths:
        mine = shipped.available(None if truck.name == DEFAULT_PROFILE else truck.name)
        paths = {Path(name).name: path for name, path in mine.items()}
    if not paths:
        raise UsageError(
            "no models: expected model files, or the shipped vlsd/models/N*.npz"
            if truck.name == DEFAULT_PROFILE
            else f"no models: expected model files made for truck profile {truck.name}"
        )
    models = {name: load_model(str(p)) for name, p in paths.items()}
    for name, m in models.items():
        check_model_profile(m.metadata, truck, f"model {paths[name]}")
    if args.mass_step_kg is not None and args.mass_step_kg <= 0:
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
    grade_model = None
    if args.grade_model is not None:
        grade_path = shipped.resolve(args.grade_model)
        grade_model = (grade_path.stem, shipped.load_grade_model(str(grade_path), truck))
    aggregate = None
    if args.config is not None:
        from vlsd.config import load_config

        aggregate = load_config(args.config).aggregation
    masses = test_masses(truck, args.mass_step_kg)
    result = evaluate_conditions(
        models,
        conditions,
        masses,
        seed=args.seed,
        rls=not args.no_rls,
        workers=args.workers,
        published=published,
        truck=truck,
        grade_model=grade_model,
        carried_offset=args.carried_offset,
        aggregate=aggregate,
    )
    paths_out = write(result, args.output)
    print(markdown(result))
    print(f"wrote {', '.join(str(p) for p in paths_out.values())}", file=sys.stderr)
    return 0
