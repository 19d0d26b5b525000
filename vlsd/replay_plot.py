"""The picture of one replay (`vlsd replay --plot`): the window estimates, the published estimate
with its spread and the truth beside the log; with no estimate, what the truck did instead
(speed, gear and when the gate was open, from a `Trace`) under the reason in words."""

from __future__ import annotations

import math
import textwrap
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from vlsd.replay import Replay, read_truth
from vlsd.session import Session

TRACE_PERIOD_S = 1.0  # frame time between two points of the trace

_REFUSED_STYLE: dict[str, Any] = {
    "s": 8,
    "marker": "x",
    "color": "0.7",
    "label": "window (refused)",
}
_USED_STYLE: dict[str, Any] = {"s": 10, "color": "tab:blue", "label": "window (used)"}


@dataclass
class Trace:
    """Speed, gear and the gate once per TRACE_PERIOD_S of frame time, as the session saw them."""

    t_s: list[float] = field(default_factory=list)
    speed_kmh: list[float] = field(default_factory=list)
    gear: list[float] = field(default_factory=list)
    gate_open: list[bool] = field(default_factory=list)  # a sample passed since the last point

    def follow(self, session: Session, messages: Iterable[can.Message]) -> Iterator[can.Message]:
        """`messages` unchanged; between two of them (the first one fed by then) a point."""
        next_t = -math.inf
        accepted = 0
        last_t: float | None = None
        for msg in messages:
            if last_t is not None and last_t >= next_t:
                next_t = last_t + TRACE_PERIOD_S
                now = session.stats().samples_accepted
                speed = session.latest("speed_mps", last_t)
                gear = session.latest("current_gear", last_t)
                self.t_s.append(last_t)
                self.speed_kmh.append(math.nan if speed is None else 3.6 * speed)
                self.gear.append(math.nan if gear is None else gear)
                self.gate_open.append(now > accepted)
                accepted = now
            last_t = msg.timestamp
            yield msg


def plot(path: str, report: Replay, trace: Trace | None = None) -> None:
    """The replay's picture as a PNG at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if trace is not None and trace.t_s and all(p.mass_kg is None for p in report.published):
        fig = _no_estimate(plt, report, trace)
    else:
        fig = _estimates(plt, report)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _estimates(plt: Any, report: Replay) -> Any:
    records, log_path, t0 = report.windows, report.file, report.t_first_s
    base = t0 or 0.0
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    truth = read_truth(log_path, t0)
    if truth is not None:
        ax.plot(truth[0], truth[1], color="black", lw=1.2, label="true mass")
    for want_used, style in ((False, _REFUSED_STYLE), (True, _USED_STYLE)):
        points = [e for e, _ in records if (e.reason is None) == want_used]
        if points:
            ax.scatter([e.t_end_s - base for e in points], [e.mass_kg for e in points], **style)
    t = [e.t_end_s - base for e, _ in records]
    mass = [p.mass_kg if p.mass_kg is not None else math.nan for _, p in records]
    spread = [p.spread_kg if p.spread_kg is not None else 0.0 for _, p in records]
    if records:
        ax.step(t, mass, where="post", color="tab:red", lw=1.8, label="published")
        low = [m - s for m, s in zip(mass, spread, strict=True)]
        high = [m + s for m, s in zip(mass, spread, strict=True)]
        ax.fill_between(t, low, high, step="post", color="tab:red", alpha=0.2, label="spread")
    ax.set_xlabel("time since the first frame (s)")
    ax.set_ylabel("mass (kg)")
    ax.set_title(f"vlsd replay: {Path(log_path).name}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return fig


def _no_estimate(plt: Any, report: Replay, trace: Trace) -> Any:
    """No estimate to draw: speed and gear over time, the gate's open stretches shaded, and
    the reason as the title."""
    base = report.t_first_s or 0.0
    t = [x - base for x in trace.t_s]
    config = report.config
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    ax.plot(t, trace.speed_kmh, color="tab:blue", lw=1.0, label="speed (km/h)")
    ax.axhspan(
        config.min_speed_kmh, config.max_speed_kmh, color="tab:green", alpha=0.08,
        label=f"gate speeds ({config.min_speed_kmh:g}-{config.max_speed_kmh:g} km/h)",
    )  # fmt: skip
    top = max([v for v in trace.speed_kmh if not math.isnan(v)] + [config.max_speed_kmh])
    ax.fill_between(
        t, 0, top, where=trace.gate_open, step="post", color="tab:green", alpha=0.3,
        label="gate open (a sample passed)",
    )  # fmt: skip
    ax.set_xlabel("time since the first frame (s)")
    ax.set_ylabel("speed (km/h)")
    gear_ax = ax.twinx()
    gear_ax.step(t, trace.gear, where="post", color="tab:orange", lw=1.0, label="gear")
    gear_ax.axhline(config.top_gear, color="tab:orange", ls=":", lw=0.8)
    gear_ax.set_ylabel(f"gear (top gear {config.top_gear}: dotted)")
    lines = ax.get_legend_handles_labels()
    gear_lines = gear_ax.get_legend_handles_labels()
    ax.legend(
        lines[0] + gear_lines[0], lines[1] + gear_lines[1], loc="upper left", fontsize="small"
    )
    why = (report.summary or {}).get("reason_text")
    title = f"vlsd replay: {Path(report.file).name}: {report.reason}" + (f"; {why}" if why else "")
    ax.set_title("\n".join(textwrap.wrap(title, 110)), fontsize="small", loc="left")
    ax.grid(alpha=0.3)
    return fig


__all__ = ["Trace", "plot"]
