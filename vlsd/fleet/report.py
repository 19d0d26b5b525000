"""What a fleet table says in a few lines, and a PNG per truck (matplotlib, `vlsd[plot]`)."""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any


def _own(row: dict[str, Any]) -> bool:
    """A trip with an estimate of its own (converged in it, not held from before)."""
    return row.get("status") == "ok" and row.get("first_estimate_s") is not None


def summary(rows: list[dict[str, Any]]) -> list[str]:
    """The short text summary: logs, trips, estimates, errors, overloads, failures."""
    logs = {r["log"] for r in rows}
    failed = [r for r in rows if r.get("status") == "failed"]
    trips = [r for r in rows if r.get("status") == "ok"]
    own = [r for r in trips if _own(r)]
    trucks = {r["truck"] for r in trips}
    lines = [
        f"{len(logs)} logs ({len(failed)} failed), {len(trucks)} trucks, {len(trips)} trips, "
        f"{len(own)} with an estimate of their own"
    ]
    errors = [r["error_kg"] for r in own if r.get("error_kg") is not None]
    if errors:
        rms = math.sqrt(sum(e * e for e in errors) / len(errors))
        worst = max(errors, key=abs)
        lines.append(
            f"error against the known masses ({len(errors)} trips): RMS {rms:.0f} kg, "
            f"worst {worst:+.0f} kg"
        )
    for r in own:
        if r.get("overloaded"):
            lines.append(
                f"OVERLOAD: {r['truck']} trip {r['trip']} of {r['log']}: {r['mass_kg']:.0f} kg "
                f"> {r['max_laden_mass_kg']:.0f} kg maximum laden mass"
            )
    for r in failed[:10]:
        lines.append(f"failed: {r['log']}: {r['reason']}")
    if len(failed) > 10:
        lines.append(f"... and {len(failed) - 10} more failed logs (status failed in the table)")
    return lines


def _file_name(truck: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", truck).strip("_") or "truck"


def plot_trucks(rows: list[dict[str, Any]], folder: str | Path) -> list[Path]:
    """One PNG per truck: each trip's published mass (its own estimates) at the trip's start,
    the known masses where given, and the maximum laden mass as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    by_truck: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r.get("status") == "ok" and r.get("start_time") is not None:
            by_truck[r["truck"]].append(r)
    written = []
    for truck, trips in sorted(by_truck.items()):
        trips.sort(key=lambda r: r["start_time"])
        fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
        own = [r for r in trips if _own(r)]
        ax.plot(
            [r["start_time"] for r in own],
            [r["mass_kg"] for r in own],
            "o-",
            color="tab:blue",
            label="published mass (per trip)",
        )
        known = [r for r in trips if r.get("known_mass_kg") is not None]
        if known:
            ax.scatter(
                [r["start_time"] for r in known],
                [r["known_mass_kg"] for r in known],
                marker="x",
                color="black",
                label="known mass",
            )
        over = [r for r in own if r.get("overloaded")]
        if over:
            ax.scatter(
                [r["start_time"] for r in over],
                [r["mass_kg"] for r in over],
                s=120,
                facecolors="none",
                edgecolors="tab:red",
                label="overloaded",
            )
        limit = trips[0].get("max_laden_mass_kg")
        if limit is not None:
            ax.axhline(limit, color="tab:red", ls="--", label=f"maximum laden mass {limit:.0f} kg")
        ax.set_title(f"vlsd fleet: {truck}")
        ax.set_xlabel("trip start (UTC)")
        ax.set_ylabel("mass (kg)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
        fig.autofmt_xdate()
        path = out / f"{_file_name(truck)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
