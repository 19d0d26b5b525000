"""Why there is no estimate, in words (issue 8 section 3): every failing condition counted, and
said as the physical reason, on simulated drives and on a real capture of a parked truck."""

from __future__ import annotations

import json

import pytest
from sim_drives import pulls, session_after, slow_drive
from support import REAL_LOGS_DIR

from vlsd.cli import main
from vlsd.replay import physical_reasons
from vlsd.sim.ecu import SensorConfig

PARKED = REAL_LOGS_DIR / "css-j1939-stationary-186s.log"


def test_a_truck_that_never_reaches_top_gear() -> None:
    session = session_after(slow_drive(SensorConfig(), top_kmh=40.0))
    stats = session.stats()
    assert stats.windows == 0
    reasons = physical_reasons(stats, session.config)
    gear = round(stats.signals["current_gear"].peak or 0)
    assert 1 < gear < 6
    assert reasons[0] == f"never in top gear (highest gear seen: {gear})"
    top_kmh = (stats.signals["speed_mps"].peak or 0.0) * 3.6
    assert reasons[1] == f"speed never reached 60 km/h (highest {top_kmh:.0f} km/h)"
    # every failing condition is counted, not only the first one checked
    assert stats.conditions["speed_low"] > stats.rejections["speed_low"]
    assert stats.conditions["not_top_gear"] > stats.rejections["not_top_gear"]


def test_a_cab_controller_sending_speed_not_available_and_no_other_speed_sender() -> None:
    sensors = SensorConfig(gearbox="automated", quirks=("no_speed",))
    session = session_after(pulls(9000.0, sensors))
    stats = session.stats()
    assert stats.windows == 0 and stats.rejections["invalid:speed_mps"] > 0
    reasons = physical_reasons(stats, session.config)
    assert reasons[0] == "wheel-based speed not available from any sender (CCVS1 from 0x31)"


@pytest.mark.skipif(not PARKED.is_file(), reason="no real captures here")
def test_a_parked_truck_on_a_real_capture(capsys) -> None:
    assert main(["replay", str(PARKED), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["rejections"]  # the contract's fields stay
    assert summary["reason"].startswith("no estimate:")
    why = summary["reason_text"].split("; ")
    assert why[0] == "speed never reached 60 km/h (highest 0 km/h)"
    assert "ETC2 (current gear) never received" in why
    assert main(["replay", str(PARKED)]) == 0
    assert "why: speed never reached 60 km/h" in capsys.readouterr().out


def test_no_sentence_once_an_estimate_is_published() -> None:
    session = session_after(pulls(9000.0, SensorConfig()))
    assert session.stats().published.mass_kg is not None
    assert physical_reasons(session.stats(), session.config) == []
