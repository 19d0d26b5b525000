"""DM1 payloads (J1939-73 layout), the active codes, and another node's mass."""

from __future__ import annotations

import pytest

from vlsd.diagnostics import (
    ADDRESS_LOST_HOLD_S,
    Diagnostics,
    Dtc,
    OtherMass,
    difference_pct,
    dm1_payload,
    parse_dm1,
)


def test_dm1_without_active_codes_is_the_j1939_73_form() -> None:
    assert dm1_payload([]) == bytes((0, 0xFF, 0, 0, 0, 0, 0xFF, 0xFF))
    assert parse_dm1(dm1_payload([])) == (0, [])


def test_dm1_packs_spn_fmi_and_count_and_round_trips() -> None:
    one = dm1_payload([Dtc(84, 9, 3)], amber=True)
    # lamps (amber on), flash all ones, SPN 84 = 0x54, FMI 9 with SPN bits 16-18 = 0, count 3
    assert one == bytes((0x04, 0xFF, 0x54, 0x00, 0x09, 0x03, 0xFF, 0xFF))
    codes = [Dtc(520196, 2, 1), Dtc(190, 19, 126), Dtc(524286, 31, 200)]
    payload = dm1_payload(codes)
    assert len(payload) == 2 + 4 * 3  # longer than 8 bytes: the node sends it by BAM
    assert payload[4] >> 5 == 520196 >> 16  # the SPN's top 3 bits above the FMI
    lamp, back = parse_dm1(payload)
    assert back == [Dtc(520196, 2, 1), Dtc(190, 19, 126), Dtc(524286, 31, 126)]  # count capped
    with pytest.raises(ValueError, match="Expected SPN"):
        Dtc(1 << 19, 0).to_bytes()


def test_active_codes_follow_the_inputs_and_faults_with_occurrence_counts() -> None:
    d = Diagnostics("vdc2", tolerance_pct=10.0)
    dtcs = d.update(1.0, {"stale:speed_mps": 10, "invalid:accel_mps2": 5, "braking": 3}, 0, None)
    assert {(x.spn, x.fmi) for x in dtcs} == {(84, 9), (1810, 19)}
    assert not d.amber()
    assert d.update(2.0, {}, 0, None) == []
    dtcs = d.update(3.0, {"stale:speed_mps": 1}, 2, 12.0)
    assert {(x.spn, x.fmi, x.occurrences) for x in dtcs} == {
        (84, 9, 2),  # active for the second time
        (520192, 31, 1),  # a frame raised in the estimator
        (520196, 2, 1),  # 12 % off another node's mass, past 10 %
    }
    assert d.amber()
    d.address_lost(4.0)
    assert d.update(5.0, {}, 0, 9.0) == [Dtc(520194, 31, 1)]  # 9 %: within the tolerance
    d.address_regained(6.0)
    assert d.update(6.0 + ADDRESS_LOST_HOLD_S - 1, {}, 0, None) == [Dtc(520194, 31, 1)]
    assert d.update(6.0 + ADDRESS_LOST_HOLD_S, {}, 0, None) == []


def test_other_mass_from_cvw_or_summed_vw_axles_goes_stale() -> None:
    m = OtherMass()
    assert m.mass_kg(0.0) is None
    for axle, kg in ((1, 4000.0), (2, 5500.0)):
        m.on_vw(0.0, 0x2C, {"axle_location": float(axle), "axle_weight_kg": kg})
    assert m.mass_kg(1.0) == (0x2C, 9500.0)
    m.on_cvw(2.0, 0x2B, {"gross_combination_weight_kg": None, "powered_vehicle_weight_kg": 8000.0})
    assert m.mass_kg(3.0) == (0x2B, 8000.0)  # CVW first
    assert m.mass_kg(40.0) is None  # both older than 30 s
    assert difference_pct(9000.0, 10000.0) == pytest.approx(-10.0)
    assert difference_pct(None, 10000.0) is None


def test_no_truck_data_at_all_reports_every_input_not_received() -> None:
    dtcs = Diagnostics("wheel", tolerance_pct=10.0).update(1.0, {}, 0, None, nothing_received=True)
    assert {(d.spn, d.fmi) for d in dtcs} == {(s, 9) for s in (84, 190, 513, 91, 597, 523)}
