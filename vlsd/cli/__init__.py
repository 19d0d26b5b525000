"""The `vlsd` command line. Each subcommand is one module with `add_subparser`, imported only
when it is the one chosen: `vlsd run` never loads the simulator, training or plotting."""

from __future__ import annotations

import argparse
import copy
import importlib
import importlib.util
import logging
import os
import sys
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlsd import __version__
from vlsd.errors import DataError, UsageError, VlsdError

if TYPE_CHECKING:
    from vlsd.aggregate import AggregateConfig

# name -> (module under vlsd.cli, the line `vlsd --help` shows for it)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("simulate", "simulate a truck and write its J1939 traffic"),
    "replay": ("replay", "replay a CAN log through the estimator"),
    "run": ("run", "run the load-sensor daemon on a CAN bus"),
    "train": ("train", "train the mass network on a simulated training grid"),
    "evaluate": ("evaluate", "judge models on the tailored WLTC test cycle (T1-T6, 21 masses)"),
    "demo": ("demo", "simulated truck + daemon on a virtual bus, estimate beside the truth"),
    "fleet": ("fleet", "replay a fleet's logs into one table of trips (Parquet, CSV; Ray)"),
    "calibrate": ("calibrate", "fit a truck's correction on its own trips of known mass"),
    "ensemble": ("ensemble", "merge networks (e.g. one per training seed) into one model file"),
}


# 128 + SIGPIPE, what a shell reports for a tool stopped by a closed pipe (`vlsd replay X | head`)
EX_BROKEN_PIPE = 141

# The optional extras (pyproject's optional-dependencies): module -> extra
EXTRAS = {"matplotlib": "plot", "asammdf": "mf4"}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help (an option without help gets "default: X"), unless it
    has none (None, False) or the help already says it."""

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and action.option_strings and _has_default(action):
            action = copy.copy(action)
            action.help = "default: %(default)s"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if not _has_default(action) or "default" in text:
            return text
        return super()._get_help_string(action)


def _has_default(action: argparse.Action) -> bool:
    default = action.default
    return not (default is None or default is False or default == argparse.SUPPRESS)


class Parser(argparse.ArgumentParser):
    """argparse's parser with `HelpFormatter`; the subcommands' parsers are made of it too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def require_extra(module: str, what: str) -> None:
    """Refuse, before any work, what needs an optional extra that is not installed."""
    if module in sys.modules:
        present = sys.modules[module] is not None
    else:
        present = importlib.util.find_spec(module) is not None
    if not present:
        extra = EXTRAS[module]
        raise UsageError(
            f"{what} needs {module}, which is not installed: pip install 'vlsd[{extra}]'"
        )


def add_command(
    sub: argparse._SubParsersAction, name: str, description: str | None
) -> argparse.ArgumentParser:
    """The parser of subcommand `name`, with its `vlsd --help` line from COMMANDS."""
    parser: argparse.ArgumentParser = sub.add_parser(
        name, help=COMMANDS[name][1], description=description
    )
    return parser


def add_truck_option(parser: argparse.ArgumentParser, from_config: bool = False) -> None:
    """`--truck PROFILE`: a shipped truck profile's name or a profile file (docs/trucks.md).
    `from_config`: by default the --config file's truck.profile (None until `log_config`)."""
    default = "--config's truck.profile, else class2-rigid" if from_config else "class2-rigid"
    parser.add_argument(
        "--truck",
        metavar="PROFILE",
        default=None if from_config else "class2-rigid",
        help=f"truck profile: class2-rigid, class5-tractor, or a profile file (default: {default})",
    )


def chosen_model(given: str | None, truck: str = "class2-rigid") -> str:
    """`--model`'s path, or when none is given the model vlsd ships for truck profile `truck`
    (--truck: a shipped profile's name or a profile file)."""
    if given is not None:
        from vlsd.models import resolve

        return str(resolve(given))
    from vlsd.config import packaged_model_path

    path = packaged_model_path(truck)
    if not path.is_file():
        raise DataError(
            f"no model: expected the packaged model {path}, but it is not installed; "
            "give --model PATH"
        )
    return str(path)


@dataclass(frozen=True)
class LogConfig:
    """What a log is replayed with: the daemon's configuration file's (`--config`), the
    command's flags over it (`log_config`)."""

    settings: dict[str, Any]  # the truck section's pipeline settings (TruckConfig.log_settings)
    aggregate: AggregateConfig
    truck: str  # the truck profile
    model: str | None  # a file or a shipped model's name; None: the profile's shipped model
    grade_model: str | None
    calibration: str | None  # the truck's correction (a file)


def log_config(
    config_file: str | None,
    published_from: str | None = None,
    *,
    truck: str | None = None,
    model: str | None = None,
    grade_model: str | None = None,
    calibration: str | None = None,
) -> LogConfig:
    """What replaying a log takes from the daemon's configuration file (`--config`): the truck
    section's pipeline settings (sources, gearbox, driveline, reference torque), profile and
    calibration, the model and grade model, and the aggregation section; each argument given
    (not None) over the file's. Without a file, the defaults."""
    from vlsd.config import DaemonConfig, load_config

    daemon = DaemonConfig() if config_file is None else load_config(config_file)
    settings = daemon.truck.log_settings() if config_file is not None else {}
    aggregate = daemon.aggregate_config()
    if published_from is not None:
        aggregate = replace(aggregate, published_from=published_from)
    configured = daemon.truck.calibration
    if configured is not None and not Path(configured).exists():  # to be written (the daemon's
        configured = None  # calibrate_when_empty): none yet, as the daemon has none
    return LogConfig(
        settings,
        aggregate,
        daemon.truck.profile if truck is None else truck,
        daemon.model if model is None else model,
        daemon.grade_model if grade_model is None else grade_model,
        configured if calibration is None else calibration,
    )


def chosen_command(argv: list[str]) -> str:
    """The subcommand named in `argv` ("" when none): the first argument not an option."""
    return next((a for a in argv if not a.startswith("-")), "")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the full options of `command` only (the others are listed by name and
    help, their modules not imported); None: every command in full."""
    parser = Parser(prog="vlsd", description="Virtual load sensor for heavy trucks (J1939).")
    parser.add_argument("--version", action="version", version=f"vlsd {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="debug logging; errors with their traceback"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        if command is None or name == command:
            module = importlib.import_module(f"vlsd.cli.{module_name}")
            module.add_subparser(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


# Commands that run the estimator on a small box: numpy's BLAS threads only fight over the cores
# there (a 100-step LSTM on 16 cells gains nothing from them), and python-can's MF4 reader would
# import asammdf (and pandas, sympy: ~80 MB, 1.4 s) that the daemon never uses.
LEAN = ("run", "demo")


def main(argv: list[str] | None = None) -> int:
    try:
        try:
            code = _main(argv)
        finally:
            sys.stdout.flush()  # a closed pipe is found here, not at the interpreter's exit
        return code
    except BrokenPipeError:
        return _stdout_closed()


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = chosen_command(argv)
    if command in (*LEAN, "replay", "evaluate", "fleet"):
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if command in LEAN:
        sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]
    parser = build_parser(command if command in COMMANDS else "")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # libraries' INFO (matplotlib's fonts and axes, numexpr's thread count) is noise to the user
    for library in ("matplotlib", "numexpr"):
        logging.getLogger(library).setLevel(logging.WARNING)
    try:
        return int(args.func(args) or 0)
    except VlsdError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


def _stdout_closed() -> int:
    """The reader of standard output went away (`| head`): stop quietly, as a tool stopped by
    SIGPIPE would. Standard output is pointed at /dev/null so that the interpreter's last flush
    does not fail again at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EX_BROKEN_PIPE
