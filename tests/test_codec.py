"""Our DBC and J1939 codec: strict load, ids, round trips, invalid values, real captures."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import can
import cantools
import cantools.j1939
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import REAL_LOGS_DIR

from vlsd.j1939.codec import Codec, max_valid_raw
from vlsd.j1939.ids import GLOBAL, build_id, parse_id
from vlsd.j1939.name import Name

REPO = Path(__file__).resolve().parents[1]
REAL_LOGS = REAL_LOGS_DIR
CODEC = Codec()


def test_dbc_loads_strict_with_j1939_attributes() -> None:
    db = cantools.database.load_file(str(REPO / "dbc" / "vlsd.dbc"), strict=True)
    names = {m.name for m in db.messages}
    expected = {"EEC1", "EEC2", "EEC3", "EC1", "CCVS1", "ETC1", "ETC2", "VDC2", "ACCS"}
    assert expected | {"CVW", "VW", "VLSD_STATUS"} <= names
    for m in db.messages:
        assert m.dbc.attributes["VFrameFormat"].value == 3  # J1939PG
        assert m.cycle_time and m.cycle_time > 0
        assert m.frame_id & 0xFF == 0xFE  # SA stored as 0xFE: we match on PGN
        for sig in m.signals:
            if not m.name.startswith("VLSD_"):  # our proprietary groups have no SPNs
                assert sig.spn, f"{m.name}.{sig.name} has no SPN"
    assert db.get_message_by_name("EC1").length == 40
    assert db.get_message_by_name("VLSD_STATUS").frame_id >> 8 & 0x3FFFF == 0xFF50


def test_packaged_dbc_is_the_repository_dbc() -> None:
    from vlsd.j1939.codec import default_dbc_path

    assert default_dbc_path().read_bytes() == (REPO / "dbc" / "vlsd.dbc").read_bytes()


@given(st.integers(0, (1 << 29) - 1))
def test_parse_id_agrees_with_cantools_j1939_helpers(can_id: int) -> None:
    ours = parse_id(can_id)
    theirs = cantools.j1939.frame_id_unpack(can_id)
    assert ours.pgn == cantools.j1939.pgn_from_frame_id(can_id)
    assert ours.priority == theirs.priority
    assert ours.sa == theirs.source_address
    assert ours.da == (theirs.pdu_specific if theirs.pdu_format < 240 else GLOBAL)


@given(st.integers(0, 0x3FFFF), st.integers(0, 255), st.integers(0, 7), st.integers(0, 255))
def test_build_id_round_trip(pgn: int, sa: int, prio: int, da: int) -> None:
    can_id = build_id(pgn, sa, prio, da)
    got = parse_id(can_id)
    pdu1 = (pgn >> 8) & 0xFF < 240
    assert got.sa == sa and got.priority == prio
    assert got.pgn == (pgn & 0x3FF00 if pdu1 else pgn)
    assert got.da == (da if pdu1 else GLOBAL)


def test_lookup_by_pgn_for_any_source_and_priority() -> None:
    data = CODEC.encode("CCVS1", {"speed_mps": 25.0})
    for sa in (0x00, 0x17, 0x21):
        for prio in (3, 6):
            jid = parse_id(build_id(0xFEF1, sa, prio))
            decoded = CODEC.decode(jid.pgn, jid.sa, data)
            assert decoded is not None and decoded.group == "CCVS1" and decoded.sa == sa
            assert decoded.values["speed_mps"] == pytest.approx(25.0, abs=1 / 256 / 3.6)
    assert CODEC.decode(0xFECA, 0, bytes(8)) is None  # not one of our groups


def _field_values(group: str) -> st.SearchStrategy[dict[str, float | None]]:
    g = CODEC.group(group)
    parts = {}
    for f in g.fields:
        lo = f.offset
        hi = f.max_valid * f.scale + f.offset
        parts[f.feature] = st.one_of(st.none(), st.floats(lo, hi, allow_nan=False))
    return st.fixed_dictionaries(parts)


def _per_group(max_examples: int) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """A test run for each group of the DBC, `max_examples` times with hypothesis's `data`."""

    def wrap(test: Callable[..., None]) -> Callable[..., None]:
        test = given(data=st.data())(test)
        test = settings(max_examples=max_examples, deadline=None)(test)
        return pytest.mark.parametrize("group", sorted(CODEC.groups))(test)

    return wrap


@_per_group(max_examples=60)
def test_round_trip_over_value_ranges(group: str, data: st.DataObject) -> None:
    values = data.draw(_field_values(group))
    payload = CODEC.encode(group, values)
    g = CODEC.group(group)
    assert len(payload) == g.length
    decoded = CODEC.decode_payload(g, payload)
    for f in g.fields:
        v = values[f.feature]
        if v is None:
            assert decoded[f.feature] is None
        else:
            assert decoded[f.feature] == pytest.approx(v, abs=f.scale / 2 + 1e-9)


@_per_group(max_examples=30)
def test_encode_matches_cantools_with_padding(group: str, data: st.DataObject) -> None:
    """Our packer gives cantools' bytes: unused bits 1, 'not available' as all ones."""
    values = data.draw(_field_values(group))
    ours = CODEC.encode(group, values)
    message = CODEC.db.get_message_by_name(group)
    raw = {}
    for sig, f in zip(message.signals, CODEC.group(group).fields, strict=True):
        raw[sig.name] = f.to_raw(values[f.feature])
    theirs = message.encode(raw, scaling=False, padding=True, strict=False)
    assert ours == theirs


def test_all_ones_is_missing_not_a_number() -> None:
    values = CODEC.decode_payload(CODEC.group("EEC1"), b"\xff" * 8)
    assert all(v is None for v in values.values())  # not 8191.875 rpm, not 130 %


def test_error_indicators_and_reserved_ranges_are_missing() -> None:
    eec1 = CODEC.group("EEC1")
    # engine speed 0xFE00 (error indicator), actual torque 0xFE (error), demand 0xFB (reserved)
    payload = bytes([0xF1, 0xFB, 0xFE, 0x00, 0xFE, 0xFF, 0xFF, 0xFF])
    values = CODEC.decode_payload(eec1, payload)
    assert values["engine_speed_rpm"] is None
    assert values["actual_torque_pct"] is None
    assert values["demand_torque_pct"] is None
    assert values["torque_mode"] == 1.0
    ccvs1 = CODEC.group("CCVS1")
    # clutch switch 10 (error) and brake switch 11 (not available); parking brake 01 set
    payload = bytes([0xF7, 0x00, 0x19, 0b1011_1111, 0xFF, 0xFF, 0xFF, 0xFF])
    v = CODEC.decode_payload(ccvs1, payload)
    assert v["parking_brake"] == 1.0 and v["clutch_switch"] is None and v["brake_switch"] is None
    assert v["speed_mps"] == pytest.approx(0x1900 / 256 / 3.6)


def test_field_validity_limits() -> None:
    assert max_valid_raw(2) == 1
    assert max_valid_raw(4) == 13
    assert max_valid_raw(8) == 0xFA
    assert max_valid_raw(16) == 0xFAFF


def test_encode_clamps_and_marks_missing() -> None:
    payload = CODEC.encode("CCVS1", {"speed_mps": 500.0, "clutch_switch": None})
    v = CODEC.decode_payload(CODEC.group("CCVS1"), payload)
    assert v["speed_mps"] == pytest.approx(0xFAFF / 256 / 3.6)  # saturates at the valid top
    assert v["clutch_switch"] is None
    assert v["brake_switch"] is None  # not given: unused bits stay 1


@pytest.mark.parametrize("length", [34, 39, 40])
def test_short_ec1_payloads_decode(length: int) -> None:
    full = CODEC.encode("EC1", {"reference_torque_nm": 956.0, "idle_speed_rpm": 600.0})
    v = CODEC.decode_payload(CODEC.group("EC1"), full[:length])
    assert v["reference_torque_nm"] == 956.0 and v["idle_speed_rpm"] == 600.0
    truncated = CODEC.decode_payload(CODEC.group("EC1"), full[:19])
    assert truncated["reference_torque_nm"] is None  # bytes 20-21 absent


@given(st.integers(0, (1 << 64) - 1))
def test_name_round_trip(value: int) -> None:
    assert Name.from_int(value).to_int() == value
    assert Name.from_bytes(value.to_bytes(8, "little")).to_int() == value


def test_name_rejects_out_of_range_fields() -> None:
    with pytest.raises(ValueError, match="identity_number"):
        Name(identity_number=1 << 21)


@pytest.mark.parametrize("log", ["css-j1939-stationary-186s.log", "css-j1939-stationary-401s.log"])
def test_real_captures_decode_without_exception(log: str) -> None:
    path = REAL_LOGS / log
    if not path.exists():
        pytest.skip(f"{path} not present")
    known = 0
    frames = 0
    eec1_rpm: list[float | None] = []
    for msg in can.LogReader(str(path)):
        frames += 1
        if msg.is_error_frame or not msg.is_extended_id:
            continue
        jid = parse_id(msg.arbitration_id)
        decoded = CODEC.decode(jid.pgn, jid.sa, bytes(msg.data))
        if decoded is not None:
            known += 1
            if decoded.group == "EEC1":
                assert msg.data[3:5] == b"\x00\x00"  # SPN 190 raw 0: the engine is off
                eec1_rpm.append(decoded.values["engine_speed_rpm"])
    assert frames > 1000 and known > 100
    assert len(eec1_rpm) > 500 and set(eec1_rpm) == {0.0}  # 0 rpm, not "not available"
