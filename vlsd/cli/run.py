"""`vlsd run`: the load-sensor daemon on a CAN bus (systemd service, or by hand)."""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from dataclasses import replace

from vlsd.cli import add_command
from vlsd.config import DaemonConfig, check_state_file, load_config, parse_config
from vlsd.errors import ConfigError, VlsdError

# What to do on a machine that is not the truck's box, in one line.
ON_A_DEV_MACHINE = "on a development machine: -i virtual -c test --state-file none, or vlsd demo"


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "run",
        "Listen to a truck's J1939 bus, estimate the vehicle mass and broadcast it "
        "(CVW, PGN 65136, and VLSD_STATUS). Settings come from --config only (no "
        "/etc/can.conf, no CAN_* variables); the options below override them for quick use.",
    )
    p.add_argument("--config", metavar="FILE", help="YAML configuration (see systemd/vlsd.yaml)")
    p.add_argument("-i", "--interface", help="python-can interface (socketcan, virtual, ...)")
    p.add_argument("-c", "--channel", help="bus channel, e.g. can0 or vcan0")
    p.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s (not for socketcan)")
    p.add_argument("--model", metavar="FILE", help="model file (default: the packaged model)")
    p.add_argument(
        "--state-file", metavar="FILE", help="where the last estimate is kept ('none': nowhere)"
    )
    p.add_argument(
        "--print",
        dest="print_estimates",
        action="store_true",
        help="print each published estimate to stdout as one key=value line",
    )
    p.set_defaults(func=_do_run)


def _config(args: argparse.Namespace) -> DaemonConfig:
    cfg = load_config(args.config) if args.config else DaemonConfig()
    bus = cfg.bus
    if args.interface or args.channel or args.bitrate is not None:
        # the same checks as the file's, on the overridden values
        checked = parse_config(
            {
                "bus": {
                    "interface": args.interface or bus.interface,
                    "channel": args.channel or bus.channel,
                    "bitrate": args.bitrate if args.bitrate is not None else bus.bitrate,
                }
            }
        )
        bus = checked.bus
    state_file = cfg.state_file
    if args.state_file is not None:
        state_file = None if args.state_file.lower() == "none" else args.state_file
    model = args.model if args.model is not None else cfg.model
    return replace(cfg, bus=bus, state_file=state_file, model=model)


def _do_run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    _check_this_machine(cfg)
    if not args.debug:
        logging.getLogger().setLevel(cfg.log_level.upper())
    from vlsd.daemon import Daemon  # after the configuration is known good

    return Daemon(cfg, out=sys.stdout if args.print_estimates else None).run()


def _check_this_machine(cfg: DaemonConfig) -> None:
    """The two things a box has and a development machine lacks, checked before any work: the
    state file's folder, and SocketCAN in the kernel. Each refusal says what to do instead."""
    try:
        check_state_file(cfg.state_file)
    except ConfigError as exc:
        raise ConfigError(f"{exc}; {ON_A_DEV_MACHINE}") from None
    if cfg.bus.interface == "socketcan":
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        except (OSError, AttributeError) as exc:  # AttributeError: a Python without AF_CAN
            text = getattr(exc, "strerror", None) or "no AF_CAN"
            raise VlsdError(
                f"cannot open socketcan bus {cfg.bus.channel!r}: this kernel has no SocketCAN "
                f"({text}); {ON_A_DEV_MACHINE}"
            ) from None
