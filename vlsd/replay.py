"""A recorded log through the daemon's own session, as fast as it reads: a `Replay` report.

`replay_log` yields each window as it comes (so the CLI prints while it reads) and leaves the
report, with its summary and the sentence saying why there is or is no estimate, in
`Replay.summary` once the log is done. The report's records are the `vlsd replay --json` lines.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from vlsd.aggregate import Published
from vlsd.logs import log_format, read_log
from vlsd.pipeline.config import PipelineConfig
from vlsd.session import Session, SessionStats, WindowEstimate, physical_reasons


def finite_round(value: float | None, digits: int) -> float | None:
    """`value` rounded; None for none, NaN or infinity (JSON has no NaN)."""
    return None if value is None or not math.isfinite(value) else round(value, digits)


def window_record(estimate: WindowEstimate, published: Published) -> dict[str, Any]:
    """One window as a `--json` line."""
    return {
        "t_s": round(estimate.t_end_s, 3),
        "mass_kg": finite_round(published.mass_kg, 1),
        "spread_kg": finite_round(published.spread_kg, 1),
        "state": published.state,
        "windows_used": published.windows_used,
        "distinct_windows": published.distinct_windows,
        "window_mass_kg": finite_round(estimate.mass_kg, 1),
        "window_used": estimate.reason is None,
        "window_reason": estimate.reason,
    }


def _share(counts: dict[str, int], top: int = 3) -> str:
    total = sum(counts.values())
    items = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:top]
    return ", ".join(f"{name} {_percent(n, total)}" for name, n in items)


def _percent(n: int, total: int) -> str:
    share = 100.0 * n / total
    return "<1 %" if 0 < share < 0.5 else f"{share:.0f} %"


def _source_text(published: Published) -> str:
    names = {"network": "the network", "fit": "the trip fit", "both": "network and trip fit"}
    return f", by {names[published.source]}" if published.source in names else ""


def _fit_text(published: Published) -> str:
    """The trip fit where it is not published (vlsd.tripfit): how far it has got."""
    m, se = published.fit_mass_kg, published.fit_se_kg
    if m is None or se is None or m <= 0:
        return ""
    return (
        f"; trip fit {m:.0f} kg +- {100 * se / m:.1f} % (not yet sure enough, or the network "
        "and it disagree)"
    )


def explain(stats: SessionStats, config: PipelineConfig, frames: int | None = None) -> str:
    """A sentence on why there is, or is not, an estimate (`frames`: read from the file, when
    it differs from the J1939 frames the session took)."""
    published = stats.published
    if published.mass_kg is not None:
        spread = published.spread_kg
        spread_text = f" +- {spread:.0f} kg" if spread is not None else ""
        return (
            f"estimate {published.state}: {published.mass_kg:.0f} kg{spread_text} "
            f"from {published.windows_used} windows "
            f"({published.distinct_windows} distinct){_source_text(published)}"
        )
    if (stats.frames if frames is None else frames) == 0:
        return "no estimate: the log holds no frames"
    if stats.windows_used:
        return (
            f"no estimate: {stats.windows_used} windows used "
            f"({published.distinct_windows} distinct), not yet converged{_fit_text(published)}"
        )
    if stats.windows:
        return (
            f"no estimate: all {stats.windows} windows refused by the activation rule ("
            f"{_share(dict(stats.activation_rejections))})"
        )
    rejections = dict(stats.rejections)
    if not rejections:
        return "no estimate: no J1939 sample reached the gate"
    text = f"no estimate: no {config.window_s:g} s window passed the gate"
    if stats.samples_accepted:
        text += f" ({stats.samples_accepted} samples passed, never a whole window in a row)"
    text += f"; samples refused for {_share(rejections)}"
    top = max(rejections, key=lambda k: rejections[k])
    if top == "stale:accel_mps2" and not config.accel_from_wheel:
        text += f" (no {config.accel_source.upper()} acceleration: try --accel-source wheel)"
    elif top == "no_reference_torque":
        text += " (no EC1 reference torque: give --reference-torque-nm)"
    return text


@dataclass
class Replay:
    """One log replayed: every window with the estimate published after it, and the summary
    (None until the log has been read to its end)."""

    file: str
    format: str
    config: PipelineConfig
    windows: list[tuple[WindowEstimate, Published]] = field(default_factory=list)
    t_first_s: float | None = None
    summary: dict[str, Any] | None = None

    @property
    def published(self) -> list[Published]:
        """The published series, one per window."""
        return [p for _, p in self.windows]

    @property
    def reason(self) -> str:
        return "" if self.summary is None else str(self.summary["reason"])

    @classmethod
    def of(cls, path: str | Path, config: PipelineConfig) -> Replay:
        """An empty report for this log (its format checked here, before any work)."""
        return cls(str(path), log_format(str(path)), config)


def summarise(
    file: str, fmt: str, stats: SessionStats, read: Counter[str], config: PipelineConfig,
    t_first_s: float | None,
) -> dict[str, Any]:  # fmt: skip
    """The `"summary": true` line of `vlsd replay --json`."""
    final = stats.published
    return {
        "summary": True,
        "file": file,
        "format": fmt,
        "frames": read["frames"],
        "bad_lines": read["bad_lines"],
        "read_errors": read["read_errors"],
        "bus_errors": read["bus_errors"],
        "bad_timestamps": read["bad_timestamps"],
        "t_first_s": t_first_s,
        "t_last_s": stats.last_t_s,
        "samples_accepted": stats.samples_accepted,
        "windows_accepted": stats.windows,
        "windows_used": stats.windows_used,
        "rejections": dict(stats.rejections),
        "activation_rejections": dict(stats.activation_rejections),
        "events": dict(stats.events),
        "reference_torque_nm": stats.reference_torque_nm,
        "reference_torque_source": stats.reference_torque_source,
        "mass_kg": finite_round(final.mass_kg, 1),
        "spread_kg": finite_round(final.spread_kg, 1),
        "state": final.state,
        "reason": explain(stats, config, read["frames"]),
        "reason_text": "; ".join(physical_reasons(stats, config)),
        "sources": {name: r.source for name, r in stats.signals.items() if r.source is not None},
        "reference_torque_sa": stats.reference_torque_sa,
        "gearbox": stats.gearbox,
        "conditions": dict(stats.conditions),
        "warnings": list(stats.warnings),
        "mass_refused": dict(stats.mass_refused),
        "grade_windows": stats.grade_windows,
    }


def replay_log(
    report: Replay,
    session: Session,
    through: Callable[[Iterator[can.Message]], Iterable[can.Message]] | None = None,
) -> Iterator[tuple[WindowEstimate, Published]]:
    """Feed the report's log through `session`, yielding each window as it completes; `report`
    collects them and gets its summary at the end. `through` wraps the messages on their way
    (e.g. `vlsd.bus.paced`, to play them onto a bus as well)."""
    read: Counter[str] = Counter()
    messages: Iterable[can.Message] = read_log(report.file, read)
    if through is not None:
        messages = through(iter(messages))
    for msg in messages:
        if report.t_first_s is None:
            report.t_first_s = msg.timestamp
        for record in session.feed(msg):
            report.windows.append(record)
            yield record
    report.summary = summarise(
        report.file, report.format, session.stats(), read, session.config, report.t_first_s
    )


def run_replay(path: str | Path, session: Session) -> Replay:
    """The whole log, then the report."""
    report = Replay.of(path, session.config)
    for _ in replay_log(report, session):
        pass
    return report


def read_truth(log_path: str | Path, t0: float | None) -> tuple[list[float], list[float]] | None:
    """The truth CSV beside a simulated log (FILE.truth.csv), as (time since the log's first
    frame, mass_kg); None when there is none."""
    from vlsd.sim.output import truth_path  # the simulator names it; only plots read it

    path = truth_path(log_path)
    if not path.is_file() or t0 is None:
        return None
    times: list[float] = []
    runs: list[float] = []
    masses: list[float] = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                times.append(float(row["t_s"]))
                runs.append(float(row.get("run_t_s") or "nan"))
                masses.append(float(row["mass_kg"]))
            except (KeyError, ValueError):
                continue
    if not times:
        return None
    # Logs that keep absolute time line up with the truth's t_s; relative ones with run_t_s.
    if times[0] - 1.0 <= t0 <= times[-1]:
        return [t - t0 for t in times], masses
    return runs, masses


__all__ = [
    "Replay",
    "explain",
    "finite_round",
    "physical_reasons",
    "read_truth",
    "replay_log",
    "run_replay",
    "summarise",
    "window_record",
]
