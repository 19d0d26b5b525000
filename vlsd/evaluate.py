"""The paper's test protocol: networks N1-N4 (and the RLS baseline) on the tailored WLTC class 2.

21 test masses (curb + 0, 200, ..., 4,000 kg) drive the whole tailored cycle in the simulator; the
CAN traffic goes through the pipeline; the six 10-s windows T1-T6 of the top-gear segment are cut
exactly at the paper's times. For each network the maximum |error| (%) in each window over the
masses of its own range is reported (the paper's Figures 8-11). T4-T6 include braking and speeds
below 60 km/h that the daemon's gate rejects; like the paper, the evaluation still judges them, and
says which windows the gate would have refused.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from vlsd.model.runtime import LstmModel
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.progress import Progress
from vlsd.rls import RlsMassEstimator
from vlsd.sim.cycle import TEST_WINDOWS
from vlsd.sim.scenario import CycleRun, RunSpec
from vlsd.truck import REFERENCE_TRUCK

TEST_MASSES = tuple(REFERENCE_TRUCK.curb_mass_kg + 200.0 * k for k in range(21))
FLAGGED = ("braking", "speed_low", "speed_high")


@dataclass
class TestWindow:
    mass_kg: float
    name: str  # T1..T6
    x: np.ndarray | None  # None: the window never formed (the reason says why)
    flags: tuple[str, ...]  # gate reasons the daemon would have refused it for
    reason: str


def cycle_windows(mass_kg: float, config: PipelineConfig, seed: int = 0) -> list[TestWindow]:
    """The T1-T6 windows of one simulated test cycle, cut from the pipeline's windows."""
    spec = RunSpec(mass_kg=mass_kg, seed=seed)
    run = CycleRun(spec)
    cfg = PipelineConfig(**{**config.to_dict(), "hop_s": 1.0 / config.sample_rate_hz,
                            "flag_only": FLAGGED})  # fmt: skip
    pipeline = Pipeline(cfg)
    wanted = {round(w.start_s * cfg.sample_rate_hz): w.name for w in TEST_WINDOWS}
    found: dict[str, TestWindow] = {}
    for t_s, can_id, data in run.frames():
        for w in pipeline.feed(t_s, can_id, data):
            k = round((w.t_start_s - spec.start_s) * cfg.sample_rate_hz)
            if k in wanted:
                found[wanted[k]] = TestWindow(mass_kg, wanted[k], w.x, tuple(sorted(w.flags)), "")
    out = []
    for tw in TEST_WINDOWS:
        out.append(
            found.get(tw.name)
            or TestWindow(mass_kg, tw.name, None, (), "gate closed inside the window")
        )
    return out


def _job(args: tuple[float, dict[str, Any], int]) -> list[TestWindow]:
    mass, cfg, seed = args
    return cycle_windows(mass, PipelineConfig(**cfg), seed)


def test_set(
    config: PipelineConfig,
    masses: Sequence[float] = TEST_MASSES,
    seed: int = 0,
    workers: int | None = None,
    progress: bool | None = None,
) -> list[TestWindow]:
    jobs = [(m, config.to_dict(), seed * 1000 + k) for k, m in enumerate(masses)]
    out: list[TestWindow] = []
    workers = workers or min(os.cpu_count() or 1, len(jobs))
    with Progress(len(jobs), "test cycles", enabled=progress) as bar:
        if workers > 1:
            with get_context("fork").Pool(workers) as pool:
                for ws in pool.imap(_job, jobs):
                    out.extend(ws)
                    bar.update()
        else:
            for job in jobs:
                out.extend(_job(job))
                bar.update()
    return out


def mass_range(model: LstmModel) -> tuple[float, float]:
    lo, hi = model.metadata["mass_range_kg"]
    return float(lo), float(hi)


def score(
    estimates: Mapping[str, Mapping[tuple[float, str], float]],
    windows: Sequence[TestWindow],
    ranges: Mapping[str, tuple[float, float]],
) -> dict[str, Any]:
    """Max |error| % per estimator and window over the masses of the estimator's range."""
    table: dict[str, Any] = {}
    for name, est in estimates.items():
        lo, hi = ranges[name]
        row: dict[str, Any] = {}
        for tw in TEST_WINDOWS:
            errs = []
            refused = 0
            missing = 0
            for w in windows:
                if w.name != tw.name or not lo - 1 <= w.mass_kg <= hi + 1:
                    continue
                if w.x is None:
                    missing += 1
                    continue
                refused += bool(w.flags)
                e = est[(w.mass_kg, w.name)]
                errs.append(100.0 * (e - w.mass_kg) / w.mass_kg)
            row[tw.name] = {
                "max_abs_error_pct": round(max(map(abs, errs)), 2) if errs else None,
                "mean_error_pct": round(float(np.mean(errs)), 2) if errs else None,
                "masses": len(errs),
                "missing": missing,
                "gate_would_refuse": refused,
            }
        table[name] = row
    return table


def evaluate(
    models: Mapping[str, LstmModel],
    windows: Sequence[TestWindow],
    rls: RlsMassEstimator | None = None,
) -> dict[str, Any]:
    present = [w for w in windows if w.x is not None]
    estimates: dict[str, dict[tuple[float, str], float]] = {}
    ranges: dict[str, tuple[float, float]] = {}
    for name, model in models.items():
        xs = [w.x for w in present if w.x is not None]
        pred: list[float] = model.predict(np.stack(xs)).tolist() if xs else []
        estimates[name] = {
            (w.mass_kg, w.name): float(p) for w, p in zip(present, pred, strict=True)
        }
        ranges[name] = mass_range(model)
    if rls is not None:
        for name in list(models):
            key = f"RLS@{name}"
            lo, hi = ranges[name]
            r = RlsMassEstimator(initial_mass_kg=(lo + hi) / 2)
            estimates[key] = {(w.mass_kg, w.name): r.estimate_window(w.x) for w in present}  # type: ignore[arg-type]
            ranges[key] = (lo, hi)
    table = score(estimates, windows, ranges)
    flags = {
        f"{w.mass_kg:.0f}/{w.name}": list(w.flags) or w.reason
        for w in windows
        if w.flags or w.reason
    }
    return {"table": table, "estimates": _per_mass(estimates), "gate": flags}


def _per_mass(estimates: Mapping[str, Mapping[tuple[float, str], float]]) -> dict[str, Any]:
    return {
        name: {f"{m:.0f}/{t}": round(v, 1) for (m, t), v in sorted(est.items())}
        for name, est in estimates.items()
    }


def markdown(result: Mapping[str, Any]) -> str:
    names = [tw.name for tw in TEST_WINDOWS]
    lines = [
        "| estimator | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for est, row in result["table"].items():
        cells = []
        for n in names:
            c = row[n]
            v = c["max_abs_error_pct"]
            cell = "–" if v is None else f"{v:.2f}"
            if c["gate_would_refuse"]:
                cell += "*"
            cells.append(cell)
        lines.append(f"| {est} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "Max |error| % over the test masses of each estimator's range; * the daemon's gate refuses "
        "that window for some masses (braking or below 60 km/h)."
    )
    return "\n".join(lines)


def plot(result: Mapping[str, Any], path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [tw.name for tw in TEST_WINDOWS]
    table = result["table"]
    lstm = [k for k in table if not k.startswith("RLS@")]
    fig, axes = plt.subplots(1, len(lstm), figsize=(4 * len(lstm), 3.6), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], lstm, strict=True):
        vals = [table[name][n]["max_abs_error_pct"] or 0.0 for n in names]
        ax.bar(names, vals, color=[f"C{i}" for i in range(len(names))])
        rls = table.get(f"RLS@{name}")
        if rls:
            ax.plot(names, [rls[n]["max_abs_error_pct"] or np.nan for n in names], "k_",
                    markersize=18, label="RLS")  # fmt: skip
            ax.legend(loc="upper left")
        ax.axhline(5.0, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{name}: max |error| on the tailored WLTC")
        ax.set_ylabel("%")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(result: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "evaluation.json",
        "md": out / "evaluation.md",
        "png": out / "evaluation.png",
    }
    paths["json"].write_text(json.dumps(result, indent=1) + "\n")
    paths["md"].write_text(markdown(result) + "\n")
    plot(result, paths["png"])
    return paths
