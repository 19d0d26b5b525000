"""`vlsd evaluate --conditions`: a road condition end to end, on the two minutes of the tailored
WLTC that hold T1-T6 (the rest of the cycle does not change what is judged there)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest

import vlsd.evaluate
from vlsd import models
from vlsd.cli import main
from vlsd.sim.cycle import TEST_WINDOWS, SpeedTrace, tailored_wltc
from vlsd.sim.scenario import CycleRun

CUT_S = 1480.0  # the short cycle starts here, 40 s before T1, in top gear


@pytest.fixture
def short_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    cycle = tailored_wltc()
    keep = (cycle.t_s >= CUT_S) & (cycle.t_s <= 1600.0)
    trace = SpeedTrace(cycle.t_s[keep] - CUT_S, cycle.speed_mps[keep])
    windows = tuple(w._replace(start_s=w.start_s - CUT_S, end_s=w.end_s - CUT_S)
                    for w in TEST_WINDOWS)  # fmt: skip
    monkeypatch.setattr(vlsd.evaluate, "CycleRun", functools.partial(CycleRun, trace=trace))
    monkeypatch.setattr(vlsd.evaluate, "TEST_WINDOWS", windows)


def test_a_grade_condition_end_to_end(short_cycle: None, tmp_path: Path) -> None:
    """N4 at the curb mass on the flat road and on +2 %: each condition's table is its own
    windows' error against the truth, the grade changes the estimates (the grade acted), the
    flat condition stays the top-level table, and the published estimate is reported."""
    args = [str(models.shipped("N4")), "--mass-step-kg", "5000", "--workers", "1"]
    assert main(["evaluate", *args, "--conditions", "flat,grade+2", "-o", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "evaluation.json").read_text())
    conditions = result["conditions"]
    assert list(conditions) == ["flat", "grade+2"]
    assert conditions["grade+2"]["road"] == "grade:2"
    assert result["table"] == conditions["flat"]["table"]
    for name in ("flat", "grade+2"):
        cond = conditions[name]
        for est in ("N4", "RLS@N4", "RLS+grade@N4", "RLS+accel grade@N4"):
            for window, row in cond["table"][est].items():
                e = cond["estimates"][est][f"6800/{window}"]
                assert row["max_abs_error_pct"] == pytest.approx(
                    abs(100 * (e - 6800) / 6800), abs=0.01
                )
        published = cond["published"]["N4"]
        assert published["masses"] == 1
        run = published["runs"]["6800"]
        if run["first_s"] is not None:
            assert run["worst_pct"] >= abs(100 * (run["final_kg"] - 6800) / 6800) - 0.01
    flat, hill = (conditions[c]["estimates"]["N4"] for c in ("flat", "grade+2"))
    assert all(abs(flat[k] - hill[k]) > 1.0 for k in flat)
    md = (tmp_path / "evaluation.md").read_text()
    assert "### grade+2: road grade:2, wind calm" in md and "| N4 (published) |" in md
    assert (tmp_path / "evaluation-conditions.png").stat().st_size > 1000


def test_unknown_condition_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--conditions", "flat,snow"]) == 64  # a usage error
    err = capsys.readouterr().err
    assert "Expected a condition flat, hillsA, gradeG" in err and "'snow'" in err


def test_the_daemons_aggregation_settings_apply_to_the_published_estimates(
    short_cycle: None, tmp_path: Path
) -> None:
    """`--config`: the published estimates are the daemon's under its aggregation section (here
    a network that needs more distinct windows than the cycle has never publishes), every rule
    still simulated, and the settings that differ from the defaults are recorded."""
    args = [str(models.shipped("N4")), "--mass-step-kg", "5000", "--workers", "1", "--no-rls"]
    args += ["--conditions", "flat"]
    runs = {}
    for name, text in {"default": None, "strict": "aggregation:\n  min_windows: 1000\n"}.items():
        out = tmp_path / name
        extra = []
        if text is not None:
            (tmp_path / "vlsd.yaml").write_text(text)
            extra = ["--config", str(tmp_path / "vlsd.yaml")]
        assert main(["evaluate", *args, *extra, "-o", str(out)]) == 0
        runs[name] = json.loads((out / "evaluation.json").read_text())
    default, strict = (runs[n]["conditions"]["flat"]["published"] for n in ("default", "strict"))
    assert default["N4 network"]["never"] == 0 and strict["N4 network"]["never"] == 1
    assert set(strict) == set(default)  # every rule, named as by default
    assert runs["default"]["aggregation_changed"] == {}
    assert runs["strict"]["aggregation_changed"] == {"min_windows": 1000}
    md = (tmp_path / "strict" / "evaluation.md").read_text()
    assert "aggregation not the defaults: min_windows 1000" in md
