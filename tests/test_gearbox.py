"""The gate per gearbox kind (issue 8 section 2): manual (CCVS1 clutch switch), automated manual
(ETC1 driveline engaged, no shift) and torque converter (ETC1 lockup engaged, no shift), set or
read from the bus."""

from __future__ import annotations

import pytest
from sim_drives import pulls, session_after
from test_pipeline import CRUISE, run, traffic, with_values

from vlsd.config import ConfigError, parse_config
from vlsd.pipeline import PipelineConfig
from vlsd.pipeline.config import gear_rpm_per_mps
from vlsd.sim.ecu import SensorConfig
from vlsd.truck import REFERENCE_TRUCK

AUTOMATIC = {"CCVS1": {**CRUISE["CCVS1"], "clutch_switch": None}}


def test_manual_gate_reads_the_clutch_switch() -> None:
    p, ws = run(traffic(15.0, with_values({"CCVS1": {"clutch_switch": 1.0}})), gearbox="manual")
    assert not ws and p.stats().rejections["clutch_open"] > 100
    p, ws = run(traffic(15.0, with_values(AUTOMATIC)), gearbox="manual")
    assert not ws and p.stats().rejections["invalid:clutch_switch"] > 100


def test_amt_gate_needs_driveline_engaged_and_no_shift() -> None:
    shifting = {**AUTOMATIC, "ETC1": {"driveline_engaged": 1.0, "shift_in_process": 1.0}}
    p, ws = run(traffic(15.0, with_values(shifting)), gearbox="amt")
    assert not ws and p.stats().rejections["clutch_open"] > 100
    p, ws = run(traffic(15.0, with_values(AUTOMATIC)), gearbox="amt")
    assert ws and p.stats().gearbox == "amt"


@pytest.mark.parametrize(("lockup", "windows"), [(1.0, True), (0.0, False)])
def test_torque_converter_gate_needs_the_lockup_engaged(lockup: float, windows: bool) -> None:
    """Driveline engaged but the converter slipping (lockup off) is refused; auto finds the
    torque converter from ETC1's lockup state (SPN 573)."""
    etc1 = {"driveline_engaged": 1.0, "shift_in_process": 0.0, "lockup_engaged": lockup}
    values = with_values({**AUTOMATIC, "ETC1": etc1})
    for gearbox in ("torque_converter", "auto"):
        p, ws = run(traffic(15.0, values), gearbox=gearbox)
        assert bool(ws) is windows
        assert p.stats().gearbox == "torque_converter"
        if not windows:
            assert p.stats().rejections["clutch_open"] > 100


def test_torque_converter_gate_without_lockup_state_says_so() -> None:
    p, ws = run(traffic(15.0, with_values(AUTOMATIC)), gearbox="torque_converter")
    assert not ws and p.stats().rejections["invalid:lockup_engaged"] > 100


@pytest.mark.parametrize("gearbox", ["automated", "torque_converter"])
def test_simulated_automatics_converge(gearbox: str) -> None:
    stats = session_after(pulls(9000.0, SensorConfig(gearbox=gearbox))).stats()
    assert stats.gearbox == {"automated": "amt"}.get(gearbox, gearbox)
    assert stats.published.state == "converged"
    assert stats.published.mass_kg == pytest.approx(9000.0, rel=0.05)


def test_gearbox_setting() -> None:
    assert parse_config({"truck": {"gearbox": "torque_converter"}}).pipeline_config().gearbox == (
        "torque_converter"
    )
    with pytest.raises(ConfigError, match="truck.gearbox: expected one of auto, manual"):
        parse_config({"truck": {"gearbox": "cvt"}})
    with pytest.raises(ValueError, match="Expected gearbox one of"):
        PipelineConfig(gearbox="cvt")


def test_a_gear_that_does_not_match_the_engine_to_wheel_ratio_is_refused() -> None:
    """With the driveline known (truck.driveline), the simulated truck's gears match; a truck
    whose ETC2 claims a gear its engine speed does not fit is refused."""
    p = REFERENCE_TRUCK
    right = gear_rpm_per_mps(p.gear_ratios, p.final_drive, p.wheel_radius_m)
    session = session_after(pulls(9000.0, SensorConfig()), PipelineConfig(gear_rpm_per_mps=right))
    assert session.stats().conditions["implausible:current_gear"] == 0
    assert session.stats().published.state == "converged"
    wrong = right[:-1] + (right[-1] * 1.3,)  # the top gear 30 % off
    session = session_after(pulls(9000.0, SensorConfig()), PipelineConfig(gear_rpm_per_mps=wrong))
    assert session.stats().windows == 0
    assert session.stats().rejections["implausible:current_gear"] > 100
