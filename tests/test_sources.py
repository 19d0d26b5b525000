"""A source per signal (issue 8 section 1): several senders of one group, each signal from the
sender that gives it, on simulated traffic with real trucks' quirks; `truck.sources` per signal."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from sim_drives import pulls, session_after

from vlsd.aggregate import Published
from vlsd.cli import main
from vlsd.config import ConfigError, parse_config
from vlsd.j1939.codec import Codec
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.publish import sources_payload
from vlsd.session import SessionStats
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.traffic import CAB_CONTROLLER, ENGINE

CODEC = Codec.default()
QUIRKS = ("cab_ccvs1", "two_eec2", "ccvs1_priority3")


@pytest.fixture(scope="module")
def quirky() -> list[tuple[float, int, bytes]]:
    """Four pulls of an automated-gearbox truck whose bus has every quirk."""
    return list(pulls(9000.0, SensorConfig(gearbox="automated", quirks=QUIRKS)))


def test_quirky_traffic_has_two_senders_and_priority_3(quirky) -> None:
    ccvs1 = CODEC.group("CCVS1").pgn
    senders = {cid & 0xFF for _, cid, _ in quirky if (cid >> 8) & 0x3FFFF == ccvs1}
    assert senders == {ENGINE, CAB_CONTROLLER}
    engine_ccvs1 = [cid for _, cid, _ in quirky if cid & 0x3FFFFFF == (ccvs1 << 8) | ENGINE]
    assert {cid >> 26 for cid in engine_ccvs1} == {3}


def test_each_signal_comes_from_the_sender_that_gives_it(quirky) -> None:
    """Speed from the engine, the brake switch from the cab controller: windows and an estimate
    (last-frame-wins refused every sample as invalid:speed_mps)."""
    session = session_after(quirky)
    stats = session.stats()
    assert stats.signals["speed_mps"].source == ENGINE
    assert stats.signals["brake_switch"].source == CAB_CONTROLLER
    assert stats.signals["pedal_pct"].source == ENGINE
    assert stats.signals["speed_mps"].missing_from == (CAB_CONTROLLER,)
    assert stats.rejections["invalid:speed_mps"] == 0
    assert stats.windows >= 4
    published = stats.published
    assert published.state == "converged"
    assert published.mass_kg == pytest.approx(9000.0, rel=0.05)


def test_a_configured_source_per_signal_is_the_only_one_read(quirky) -> None:
    """Pinning the speed to the cab controller (which never sends it) leaves no speed."""
    stats = session_after(quirky, PipelineConfig(sources={"speed_mps": CAB_CONTROLLER})).stats()
    assert stats.windows == 0
    assert stats.signals["speed_mps"].source is None
    assert stats.conditions["invalid:speed_mps"] > 0 or stats.conditions["stale:speed_mps"] > 0


def test_a_lock_moves_only_when_its_source_goes_stale() -> None:
    p = Pipeline(PipelineConfig())
    speed = CODEC.group("CCVS1")

    def ccvs1(t: float, sa: int, kmh: float) -> None:
        p.feed(t, CODEC.frame_id("CCVS1", sa), CODEC.encode(speed.name, {"speed_mps": kmh / 3.6}))

    ccvs1(10.0, 0x00, 80.0)
    ccvs1(10.05, 0x31, 30.0)  # another sender while the engine's speed is fresh: not taken
    assert p.latest("speed_mps", 10.06) == pytest.approx(80.0 / 3.6, abs=0.01)
    assert p.stats().events["other_sender"] == 1
    ccvs1(10.5, 0x31, 31.0)  # the engine silent for 0.5 s (> 0.35 s): the lock moves
    assert p.latest("speed_mps", 10.5) == pytest.approx(31.0 / 3.6, abs=0.01)
    assert p.stats().signals["speed_mps"].source == 0x31


def test_config_takes_sources_per_group_and_per_signal() -> None:
    cfg = parse_config(
        {"truck": {"sources": {"CCVS1": 0, "brake_switch": 0x31, "reference_torque": 0}}}
    )
    assert cfg.truck.sources == {"CCVS1": 0, "brake_switch": 0x31, "reference_torque": 0}
    assert cfg.pipeline_config().sources == cfg.truck.sources
    with pytest.raises(ConfigError, match="truck.sources.speed: expected one of EEC1"):
        parse_config({"truck": {"sources": {"speed": 0}}})


def test_replay_takes_sources_and_says_who_supplies_each_signal(tmp_path, quirky, capsys) -> None:
    log = tmp_path / "quirky.log"
    with open(log, "w") as f:
        for t, cid, data in quirky:
            f.write(f"({t:.6f}) can0 {cid:08X}#{data.hex().upper()}\n")
    assert main(["replay", str(log), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["sources"]["speed_mps"] == ENGINE
    assert summary["sources"]["brake_switch"] == CAB_CONTROLLER
    assert summary["state"] == "converged"
    config = tmp_path / "vlsd.yaml"
    config.write_text("truck:\n  sources:\n    speed_mps: 0x31\n")
    assert main(["replay", str(log), "--config", str(config)]) == 0
    text = capsys.readouterr().out
    assert "why: wheel-based speed not available from any sender (CCVS1 from 0x31)" in text
    assert main(["replay", str(log), "--json", "--source", "brake_switch=0x00"]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["windows_accepted"] == 0
    assert "brake switch not available from any sender (CCVS1 from 0x00)" in summary["reason_text"]
    assert main(["replay", str(log), "--source", "speed=1"]) != 0
    assert "--source: expected SIGNAL=SA" in capsys.readouterr().err


def test_vlsd_sources_says_on_the_bus_who_supplies_each_signal(quirky) -> None:
    stats = session_after(quirky).stats()
    decoded = CODEC.decode_payload(CODEC.group("VLSD_SOURCES"), sources_payload(stats))
    assert decoded["speed_mps"] == ENGINE
    assert decoded["brake_switch"] == CAB_CONTROLLER
    assert decoded["current_gear"] == 0x03
    assert decoded["reference_torque"] == ENGINE
    nothing = CODEC.decode_payload(CODEC.group("VLSD_SOURCES"), sources_payload(SessionStats(
        messages=0, frames=0, samples_accepted=0, windows=0, windows_used=0, hop_len=10,
        rejections=Counter(), activation_rejections=Counter(), events=Counter(),
        transport=Counter(), loading_stops=0, reference_torque_nm=None,
        reference_torque_source="none", last_t_s=None,
        published=Published(None, None, 0, "no_estimate", None, None),
    )))  # fmt: skip
    assert set(nothing.values()) == {None}  # "not available" before any frame
