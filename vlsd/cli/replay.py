"""`vlsd replay`: a recorded log through the daemon's own session, as fast as it reads
(the engine: vlsd.replay; this module prints the report and plots it).

Contract (acceptance checks call exactly this): `vlsd replay FILE --json` prints one JSON object
per line, one per window the pipeline completed (`t_s`, `mass_kg` null while nothing is
published, ...), then one with `"summary": true` (frames read, windows accepted and used, the
rejection counts by reason, the final `mass_kg`, and `reason`, a sentence saying why there is or
is no estimate). Exit status 0 whether or not an estimate came.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import replace
from typing import Any

import can

from vlsd import models
from vlsd.aggregate import PUBLISHED_FROM, ActivationRule, AggregateConfig, Published
from vlsd.calibration import calibration_for
from vlsd.cli import add_command, add_truck_option, chosen_model, log_config, require_extra
from vlsd.errors import UsageError, check_writable
from vlsd.logs import log_format
from vlsd.model.file import read_metadata
from vlsd.pipeline.config import ACCEL_SOURCES, GEARBOXES, PipelineConfig
from vlsd.pipeline.signals import SOURCE_GROUPS, SOURCE_SIGNALS
from vlsd.replay import Replay, read_truth, replay_log, window_record
from vlsd.replay_plot import Trace, plot
from vlsd.session import Session, WindowEstimate
from vlsd.truck.profile import check_model_profile, load_profile


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "replay",
        "Feed a recorded log (candump, ASC, BLF, TRC, MF4) through the daemon's "
        "pipeline, model and aggregation, as fast as it reads, and report every published "
        "estimate and why there is or is no estimate.",
    )
    p.add_argument("file", help="the log (format by suffix; .log/.txt by content)")
    p.add_argument(
        "--model",
        help=f"model file (default: --config's model, else the one vlsd ships for --truck; "
        f"{models.DEFAULT})",
    )
    p.add_argument(
        "--grade-model",
        metavar="MODEL",
        help=f"a model that reads the grade ({models.GRADE}, or a file) for the windows the "
        "model refuses on grades; it takes them once the accelerometer's offset is known (5 km; "
        "default: --config's grade_model, else none)",
    )
    add_truck_option(p, from_config=True)
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="the truck's correction (vlsd calibrate -o FILE; default: --config's "
        "truck.calibration)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--plot", metavar="FILE.png", help="plot the estimate (and the truth, if any)")
    p.add_argument(
        "--send",
        action="store_true",
        help="also play the log onto a bus at its recorded speed (like canplayer)",
    )
    p.add_argument("-i", "--interface", help="python-can interface for --send (socketcan, ...)")
    p.add_argument("-c", "--channel", help="bus channel for --send, e.g. vcan0")
    p.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s for --send")
    p.add_argument(
        "--accel-source",
        choices=ACCEL_SOURCES,
        default=None,
        help="acceleration source (default: the one the model was trained with)",
    )
    p.add_argument(
        "--reference-torque-nm",
        type=float,
        help="engine reference torque when the log holds no EC1",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the daemon's configuration: its model and grade_model, its truck section's "
        "profile, calibration, sources, gearbox, driveline and reference torque, and its "
        "aggregation section (activation, trip fit, what is published); each flag goes over "
        "what it names",
    )
    p.add_argument(
        "--source",
        action="append",
        default=[],
        metavar="SIGNAL=SA",
        help="read SIGNAL (or a whole group, or reference_torque) from this source address "
        "only, e.g. speed_mps=0x00; repeatable",
    )
    p.add_argument("--gearbox", choices=GEARBOXES, help="the gate's driveline rule (auto)")
    p.add_argument(
        "--published-from",
        choices=PUBLISHED_FROM,
        default=None,
        help="what the published mass comes from: the network's windows, the trip fit, or "
        f"the fit with the network where they agree (vlsd.aggregate; default "
        f"{AggregateConfig().published_from})",
    )
    p.add_argument(
        "--max-grade-pct",
        type=float,
        default=None,
        help="windows sensing more grade are not used by a network trained on flat roads "
        f"(inf: none refused; the daemon's aggregation.activation.max_grade_pct, default "
        f"{ActivationRule().max_grade_pct})",
    )
    p.set_defaults(func=_do_replay)


def _truck_settings(args: argparse.Namespace, out: dict[str, Any]) -> dict[str, Any]:
    """Sources, gearbox and reference torque from the daemon's truck section (`out`, from
    --config), then --source and --gearbox over them."""
    if args.reference_torque_nm is not None:
        out["reference_torque_nm"] = args.reference_torque_nm
    sources: dict[str, int] = out.get("sources", {})
    for item in args.source:
        name, _, sa = item.partition("=")
        if name not in SOURCE_GROUPS and name not in SOURCE_SIGNALS:
            raise UsageError(
                f"--source: expected SIGNAL=SA with a signal ({', '.join(SOURCE_SIGNALS)}) or a "
                f"group ({', '.join(SOURCE_GROUPS)}), but got {item!r}"
            )
        try:
            address = int(sa, 0)
        except ValueError:
            address = -1
        if not 0 <= address <= 253:
            raise UsageError(f"--source: expected a source address 0..253, but got {item!r}")
        sources[name] = address
    out["sources"] = sources
    if args.gearbox is not None:
        out["gearbox"] = args.gearbox
    return out


def _aggregate(args: argparse.Namespace, aggregate: AggregateConfig) -> AggregateConfig:
    """The daemon's aggregation settings (from --config, --published-from over them) with
    --max-grade-pct over them."""
    if args.max_grade_pct is not None:
        try:
            activation = replace(aggregate.activation, max_grade_pct=args.max_grade_pct)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        aggregate = replace(aggregate, activation=activation)
    return aggregate


def _text_line(estimate: WindowEstimate, published: Published, t0: float) -> str:
    used = "used" if estimate.reason is None else f"refused: {estimate.reason}"
    if published.mass_kg is None:
        shown = "no estimate"
    else:
        spread = f" +- {published.spread_kg:.0f}" if published.spread_kg is not None else ""
        shown = f"{published.mass_kg:.0f}{spread} kg"
    return (
        f"{estimate.t_end_s - t0:9.1f} s  window {estimate.mass_kg:7.0f} kg  {used:<24}"
        f"published {shown} ({published.state}, {published.windows_used} used)"
    )


def _do_replay(args: argparse.Namespace) -> int:
    if args.send and not args.interface:
        raise UsageError("--send: expected -i INTERFACE (and -c CHANNEL), but got none")
    if args.plot:
        require_extra("matplotlib", "--plot")
        check_writable(args.plot)
    fmt = log_format(args.file)
    if fmt == ".mf4":
        require_extra("asammdf", f"log {args.file}: reading MF4")
    with ExitStack() as stack:
        chosen = log_config(
            args.config,
            args.published_from,
            truck=args.truck,
            model=args.model,
            grade_model=args.grade_model,
            calibration=args.calibration,
        )
        model_path = chosen_model(chosen.model, chosen.truck)
        overrides: dict[str, Any] = {"reference_torque_nm": args.reference_torque_nm}
        if args.accel_source is not None:
            overrides["accel_source"] = args.accel_source
        overrides.update(_truck_settings(args, chosen.settings))
        metadata = read_metadata(model_path)
        profile = load_profile(chosen.truck)
        check_model_profile(metadata, profile, f"model {model_path}")
        calibration = None
        if chosen.calibration is not None:
            calibration = calibration_for(chosen.calibration, model_path, profile)
        try:
            config = PipelineConfig.for_model(metadata, **overrides)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        aggregate = _aggregate(args, chosen.aggregate)
        grade_model = None
        if chosen.grade_model is not None:
            grade_model = models.load_grade_model(chosen.grade_model, profile)
        session = Session.from_path(
            model_path,
            config,
            aggregate,
            calibration=calibration,
            truck=profile.params,
            grade_model=grade_model,
        )
        report = Replay(args.file, fmt, config)
        bus = None
        if args.send:
            from vlsd.bus import open_bus

            bus = stack.enter_context(open_bus(args.interface, args.channel, args.bitrate))
        trace = Trace() if args.plot else None

        def through(messages: Iterator[can.Message]) -> Iterator[can.Message]:
            if bus is not None:
                from vlsd.bus import paced

                messages = paced(bus, messages)
            return messages if trace is None else trace.follow(session, messages)

        start = time.perf_counter()
        out = sys.stdout
        for estimate, published in replay_log(report, session, through):
            if args.json:
                print(json.dumps(window_record(estimate, published)), file=out)
            else:
                print(_text_line(estimate, published, report.t_first_s or 0.0), file=out)
        wall_s = time.perf_counter() - start
    summary = report.summary
    assert summary is not None
    if args.json:
        print(json.dumps(summary), file=sys.stdout)
    else:
        _print_summary(summary, _against_truth(report))
        frames = summary["frames"]
        rate = frames / wall_s if wall_s > 0 else float("inf")
        print(f"replayed {frames} frames in {wall_s:.2f} s ({rate:,.0f} frames/s)", file=sys.stderr)
    if args.plot:
        plot(args.plot, report, trace)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _against_truth(report: Replay) -> str:
    """The published estimate against the truth CSV beside the log ("" when there is none)."""
    from vlsd.sim.output import truth_path

    truth = read_truth(report.file, report.t_first_s)
    if truth is None:
        return ""
    base = report.t_first_s or 0.0
    pairs = [  # (published, true) after each window with an estimate
        (p.mass_kg, _truth_at(truth, e.t_end_s - base))
        for e, p in report.windows
        if p.mass_kg is not None
    ]
    name = truth_path(report.file).name
    if not pairs:
        return f"truth ({name}): {_truth_at(truth, math.inf):.0f} kg; no estimate to compare"
    errors = [100.0 * (mass - true) / true for mass, true in pairs]
    final, true = pairs[-1]
    return (
        f"truth ({name}): {true:.0f} kg; final estimate {final - true:+.0f} kg "
        f"({errors[-1]:+.2f} %), worst published {max(errors, key=abs):+.2f} % "
        f"over {len(pairs)} windows"
    )


def _truth_at(truth: tuple[list[float], list[float]], t_s: float) -> float:
    """The true mass at `t_s` (the last row at or before it; the first row before the first)."""
    times, masses = truth
    i = bisect.bisect_right(times, t_s) - 1
    return masses[max(i, 0)]


def _print_summary(report: dict[str, Any], against_truth: str) -> None:
    lines = [
        f"file: {report['file']} ({report['format']})",
        f"frames: {report['frames']} ({_skipped(report)})",
        f"samples through the gate: {report['samples_accepted']}",
        f"windows: {report['windows_accepted']} accepted, {report['windows_used']} used",
    ]
    if report["rejections"]:
        lines.append("samples refused: " + _counts(report["rejections"]))
    if report["activation_rejections"]:
        lines.append("windows refused: " + _counts(report["activation_rejections"]))
    ref = report["reference_torque_nm"]
    lines.append(
        f"reference torque: {ref:.0f} N*m ({report['reference_torque_source']})"
        if ref is not None
        else "reference torque: none"
    )
    if against_truth:
        lines.append(against_truth)
    if report.get("sources"):
        lines.append(
            "sources: " + ", ".join(f"{k} 0x{sa:02X}" for k, sa in report["sources"].items())
        )
    lines.append(report["reason"])
    if report.get("reason_text"):
        lines.append("why: " + report["reason_text"])
    print("\n".join(lines))


def _skipped(report: dict[str, Any]) -> str:
    """What the reader skipped: bad lines always, the other counts when there are any."""
    counts = [("bad lines", report["bad_lines"])]
    for key in ("bad_timestamps", "bus_errors", "read_errors"):
        if report.get(key):
            counts.append((key.replace("_", " "), report[key]))
    return ", ".join(f"{name} {n}" for name, n in counts)


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
