"""The shipped default model's accuracy, quickly: a few of the paper's manoeuvres at a low, a mid
and a high mass of its range go through `vlsd replay --json` (pipeline -> model -> aggregation,
the daemon's own path). Published from the network's windows (`--published-from network`, the
paper's way) the estimate must be within 2.5 % of the simulated mass; with the default rule
(fused: the trip fit, and the network where the fit agrees) whatever is published must be too —
40 s of pulls may be too little for the fit to confirm the network, and then nothing is.

The same drive with the model's output shifted by +-2.5 % must fail the network's check at some
mass, so the check is sharp enough to catch a model that is off by that much.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from vlsd.cli import main
from vlsd.model import LstmModel
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import DEFAULT_START_S, ManoeuvreRun, RunSpec

TOLERANCE = 0.025  # the daemon issue's bound on the published estimate
#: Low, mid and high masses of the default N4's range (6,800-10,800 kg), 200 kg inside its ends.
MASSES_KG = (7000.0, 8800.0, 10600.0)
#: The paper's pull (pedal 0 -> 100 % over 1 s in top gear) from four speeds, each with its seed.
PULLS = ((65.0, 1), (70.0, 2), (75.0, 3), (80.0, 4))
PAUSE_S = 2.0  # silence between pulls: the held signals go stale, no window spans two pulls


def pulls(mass_kg: float) -> Iterator[tuple[float, int, bytes]]:
    """The frames of the pulls, one after another on one clock."""
    t0 = DEFAULT_START_S
    for speed_kmh, seed in PULLS:
        run = ManoeuvreRun(
            RunSpec(mass_kg=mass_kg, seed=seed, start_s=t0), Manoeuvre(speed_kmh, 0.0, 1.0, 1.0)
        )
        yield from run.frames()
        t0 += run.duration_s() + PAUSE_S


def write_candump(path: Path, frames: Iterator[tuple[float, int, bytes]]) -> Path:
    """A candump -L log, written here rather than by the simulator's own writer."""
    with open(path, "w") as f:
        for t_s, can_id, data in frames:
            f.write(f"({t_s:.6f}) can0 {can_id:08X}#{data.hex().upper()}\n")
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    folder = tmp_path_factory.mktemp("pulls")
    return {m: write_candump(folder / f"pulls-{m:.0f}.log", pulls(m)) for m in MASSES_KG}


def replay_summary(
    log: Path, capsys: pytest.CaptureFixture[str], rule: str = "network"
) -> dict[str, object]:
    """The summary line of `vlsd replay LOG --json` with the default model, published by `rule`."""
    capsys.readouterr()
    assert main(["replay", str(log), "--json", "--published-from", rule]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["summary"] is True
    return summary


def replayed_mass(log: Path, capsys: pytest.CaptureFixture[str]) -> float:
    """The final published mass (the estimate must have converged)."""
    summary = replay_summary(log, capsys)
    assert summary["state"] == "converged", summary["reason"]
    return float(summary["mass_kg"])  # type: ignore[arg-type]


def relative_errors(logs: dict[float, Path], capsys: pytest.CaptureFixture[str]) -> list[float]:
    """Per mass, the published error; infinite where nothing converged (the default's trip
    fit refuses a network that contradicts it: caught too)."""
    errors = []
    for m in MASSES_KG:
        summary = replay_summary(logs[m], capsys)
        mass = summary["mass_kg"] if summary["state"] == "converged" else None
        errors.append(math.inf if mass is None else (float(mass) - m) / m)  # type: ignore[arg-type]
    return errors


@pytest.mark.parametrize("mass_kg", MASSES_KG)
def test_shipped_model_publishes_within_2_5_percent(
    mass_kg: float, logs: dict[float, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    published = replayed_mass(logs[mass_kg], capsys)
    assert abs(published - mass_kg) <= TOLERANCE * mass_kg, f"{published:.0f} kg"
    default = replay_summary(logs[mass_kg], capsys, "fused")
    if default["mass_kg"] is not None:
        assert abs(float(default["mass_kg"]) - mass_kg) <= TOLERANCE * mass_kg  # type: ignore[arg-type]


@pytest.mark.parametrize("factor", [1.0 + TOLERANCE, 1.0 - TOLERANCE])
def test_a_model_off_by_2_5_percent_is_caught(
    factor: float,
    logs: dict[float, Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    predict = LstmModel.predict  # predict_one goes through it
    monkeypatch.setattr(LstmModel, "predict", lambda self, x: predict(self, x) * factor)
    errors = relative_errors(logs, capsys)
    assert max(abs(e) for e in errors) > TOLERANCE, [f"{100 * e:+.2f} %" for e in errors]
