"""`vlsd demo`: the product at work without hardware. A simulated truck with a random load drives
the tailored WLTC onto python-can's `virtual` bus (faster than real time); the daemon listens on
the same bus and publishes its estimate, printed beside the truth as it converges."""

# The drive and the daemon's threads live in vlsd.demo; this module prints what they report.

from __future__ import annotations

import argparse
import logging
import logging.handlers
import sys
from typing import TYPE_CHECKING

from vlsd.cli import add_command, add_truck_option

if TYPE_CHECKING:
    from vlsd.aggregate import Published


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "demo", __doc__)
    p.add_argument("--mass-kg", type=float, help="truck mass (default: a random load)")
    p.add_argument("--seed", type=int, help="seed for the load and the simulation")
    p.add_argument("--rate", type=float, default=25.0, help="speed factor against real time")
    p.add_argument("--model", help="model file (default: the shipped N4)")
    add_truck_option(p)
    p.set_defaults(func=_do_demo)


def _do_demo(args: argparse.Namespace) -> int:
    from vlsd.demo import Demo

    demo = Demo(args.mass_kg, args.seed, args.rate, args.model, args.truck)
    mass = demo.mass_kg
    gate = demo.config.truck
    below = [f"{g}th" for g in gate.gated_gears if g != gate.top_gear]
    gears = f"top gear ({gate.top_gear}th)" + "".join(f" and {g}" for g in below)
    print(
        f"truck: {mass:.0f} kg (seed {demo.seed}) drives the tailored WLTC "
        f"({demo.run.duration_s():.0f} s) at {args.rate:g}x onto virtual bus {demo.channel!r}; "
        f"the daemon estimates its mass from the driving in {gears} at "
        "60-95 km/h, and says why while it has none.",
        flush=True,
    )
    held = _HeldLog(enabled=not args.debug)
    try:
        with held:
            demo.start()
            print(
                f"{'truck time':>10}  {'truth':>8}  {'published':>10}  {'spread':>7}  state",
                flush=True,
            )
            for t_s, p in demo.watch():
                print(f"{t_s:9.0f}s  {mass:6.0f}kg  {_line(p, demo.reason())}", flush=True)
            final = demo.stop()
    finally:
        demo.close()
    if final is not None and final.mass_kg is not None:
        err = 100.0 * (final.mass_kg - mass) / mass
        print(
            f"final: {final.mass_kg:.0f} kg for a {mass:.0f} kg truck ({err:+.1f} %), {final.state}"
        )
    else:
        print("final: no estimate converged on this drive", file=sys.stderr)
    return 0


def _line(p: Published, reason: str) -> str:
    m = f"{p.mass_kg:8.0f}kg" if p.mass_kg is not None else "       n/a"
    s = f"±{p.spread_kg:4.0f}kg" if p.spread_kg is not None and p.mass_kg is not None else "       "
    if p.windows_used == 0 and reason:
        return f"{m}  {s}  {p.state}: {reason.removeprefix('no estimate: ')}"
    return f"{m}  {s}  {p.state} ({p.windows_used} windows)"


class _HeldLog:
    """The daemon's log held while the table prints, then printed after it (warnings and
    errors at once, with what was held before them)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.logger = logging.getLogger("vlsd")
        self.handler = logging.handlers.MemoryHandler(
            capacity=100_000, flushLevel=logging.WARNING, flushOnClose=True
        )

    def __enter__(self) -> None:
        if self.enabled and logging.getLogger().handlers:
            self.handler.setTarget(logging.getLogger().handlers[0])
            self.logger.addHandler(self.handler)
            self.logger.propagate = False

    def __exit__(self, *exc: object) -> None:
        if self.logger.propagate is False:
            self.logger.removeHandler(self.handler)
            self.logger.propagate = True
            sys.stdout.flush()
            self.handler.close()  # prints what was held
