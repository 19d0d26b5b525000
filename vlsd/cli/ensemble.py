"""`vlsd ensemble`: several trained networks as one model file whose mass is their mean
(vlsd.model.ensemble); the daemon, replay and evaluate load it as any model."""

from __future__ import annotations

import argparse
import shlex
import sys

from vlsd.cli import add_command
from vlsd.errors import DataError, UsageError, check_writable
from vlsd.model import load_model, save_model
from vlsd.model.ensemble import merge
from vlsd.models import resolve


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "ensemble",
        "Merge networks trained for the same inputs, windows, gate, mass range and "
        "truck profile (e.g. one per training seed: vlsd train --seeds ...) into one model "
        "file: their layers side by side, block-diagonal, the head their mean.",
    )
    p.add_argument("models", nargs="+", metavar="MODEL", help="model files (or shipped names)")
    p.add_argument("-o", "--output", required=True, help="the model file to write (.npz)")
    p.set_defaults(func=_do_ensemble)


def _do_ensemble(args: argparse.Namespace) -> int:
    if len(args.models) < 2:
        raise UsageError(f"expected at least two models to merge, but got {len(args.models)}")
    check_writable(args.output)
    paths = [str(resolve(given)) for given in args.models]
    models = [load_model(path) for path in paths]
    try:
        weights, metadata = merge(models, names=paths)
    except ValueError as exc:
        raise DataError(str(exc)) from None
    metadata["command"] = shlex.join(["vlsd", "ensemble", *args.models, "-o", args.output])
    save_model(args.output, weights, metadata)
    sizes = "x".join(map(str, metadata["architecture"]["hidden_sizes"]))
    print(f"wrote {args.output}: {len(models)} networks as one of {sizes} cells", file=sys.stderr)
    return 0
