"""The J1939 node state machine: address claim and contention, requests, NACK, rate bound."""

from __future__ import annotations

from typing import Any

import pytest

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import (
    GLOBAL,
    NULL_ADDRESS,
    PGN_ACK,
    PGN_ADDRESS_CLAIMED,
    PGN_REQUEST,
    build_id,
    parse_id,
)
from vlsd.j1939.name import Name
from vlsd.j1939.node import CANNOT_CLAIM, CLAIMED, CLAIMING, Node, NodeConfig, Tx
from vlsd.publish import PGN_CVW, cvw_payload

OUR_NAME = Name(identity_number=1000, manufacturer_code=100, function=130)
CVW_DATA = cvw_payload(9000.0)


def make_node(arbitrary: bool = True, address: int = 128, **kwargs: Any) -> Node:
    name = Name(**{**OUR_NAME.__dict__, "arbitrary_address_capable": int(arbitrary)})
    node = Node(NodeConfig(name=name, preferred_address=address, **kwargs))
    node.add_group(PGN_CVW, CVW_DATA, priority=6, period_s=1.0)
    return node


def claimed_node(**kwargs: Any) -> Node:
    node = make_node(**kwargs)
    node.start(0.0)
    node.poll(0.3)
    assert node.state == CLAIMED
    return node


def claim_frame(sa: int, name: int) -> tuple[int, bytes]:
    return build_id(PGN_ADDRESS_CLAIMED, sa, 6), name.to_bytes(8, "little")


def request(pgn: int, sa: int = 0x21, da: int = GLOBAL) -> tuple[int, bytes]:
    return build_id(PGN_REQUEST, sa, 6, da), pgn.to_bytes(3, "little")


def pgns(frames: list[Tx]) -> list[int]:
    return [parse_id(f.can_id).pgn for f in frames]


def test_claims_first_and_sends_nothing_else_for_250_ms() -> None:
    node = make_node()
    out = node.start(0.0)
    assert len(out) == 1
    ident = parse_id(out[0].can_id)
    assert (ident.pgn, ident.sa, ident.da, ident.priority) == (PGN_ADDRESS_CLAIMED, 128, GLOBAL, 6)
    assert Name.from_bytes(out[0].data) == node.config.name
    assert node.poll(0.2) == []  # CVW is due, but the claim is not ours yet
    assert node.state == CLAIMING
    assert node.next_due_s() == pytest.approx(0.25)
    out = node.poll(0.25)
    assert node.state == CLAIMED
    assert pgns(out) == [PGN_CVW] and parse_id(out[0].can_id).sa == 128
    assert out[0].data == CVW_DATA
    assert node.poll(0.9) == []
    assert pgns(node.poll(1.25)) == [PGN_CVW]


def test_contest_won_by_lower_name_keeps_address_and_reclaims() -> None:
    node = claimed_node()
    out = node.on_frame(0.5, *claim_frame(128, node.name + 1))
    assert pgns(out) == [PGN_ADDRESS_CLAIMED]
    assert parse_id(out[0].can_id).sa == 128
    assert node.state == CLAIMED and node.address == 128
    assert node.counters["contests_won"] == 1


def test_contest_lost_to_lower_name_claims_a_free_arbitrary_address() -> None:
    node = make_node(arbitrary=True)
    node.start(0.0)
    assert node.on_frame(0.01, *claim_frame(129, 5)) == []  # another node already holds 129
    out = node.on_frame(0.02, *claim_frame(128, 7))  # a lower NAME takes 128
    assert node.counters["contests_lost"] == 1
    assert [(parse_id(f.can_id).pgn, parse_id(f.can_id).sa) for f in out] == [
        (PGN_ADDRESS_CLAIMED, 130)  # 128 lost, 129 taken: the lowest free one in 128..247
    ]
    assert node.address == 130 and node.state == CLAIMING
    assert node.poll(0.2) == []  # nothing but the claim until the new address is ours
    assert pgns(node.poll(0.3)) == [PGN_CVW]
    assert parse_id(node.poll(1.3)[0].can_id).sa == 130


def test_contest_lost_after_claimed_stops_traffic_at_the_old_address() -> None:
    node = claimed_node()
    out = node.on_frame(2.0, *claim_frame(128, 3))
    assert [(parse_id(f.can_id).pgn, parse_id(f.can_id).sa) for f in out] == [
        (PGN_ADDRESS_CLAIMED, 129)
    ]
    assert all(parse_id(f.can_id).sa != 128 for f in node.poll(2.1))


def test_not_arbitrary_capable_loser_sends_cannot_claim_and_falls_silent() -> None:
    node = make_node(arbitrary=False)
    node.start(0.0)
    out = node.on_frame(0.1, *claim_frame(128, 3))
    assert len(out) == 1
    ident = parse_id(out[0].can_id)
    assert (ident.pgn, ident.sa, ident.da) == (PGN_ADDRESS_CLAIMED, NULL_ADDRESS, GLOBAL)
    assert out[0].data == node.name.to_bytes(8, "little")
    assert node.state == CANNOT_CLAIM and node.address is None
    sent = []
    for k in range(1, 50):
        t = 0.1 + k * 0.1
        sent += node.poll(t)
        sent += node.on_frame(t, *request(PGN_CVW, sa=0x21, da=128))
    assert sent == []  # no CVW, no answers, no NACKs
    # a global Request for Address Claimed gets Cannot Claim after a delay of at most 153 ms
    assert node.on_frame(10.0, *request(PGN_ADDRESS_CLAIMED)) == []
    due = node.next_due_s()
    assert 10.0 <= due <= 10.153
    out = node.poll(due)
    assert [parse_id(f.can_id).sa for f in out] == [NULL_ADDRESS]


def test_lower_name_does_not_lose_to_a_contest_when_not_arbitrary() -> None:
    node = make_node(arbitrary=False)
    node.start(0.0)
    out = node.on_frame(0.1, *claim_frame(128, node.name + 10))
    assert pgns(out) == [PGN_ADDRESS_CLAIMED] and parse_id(out[0].can_id).sa == 128
    node.poll(0.34)
    assert node.state == CLAIMING  # the contest restarted the 250 ms wait
    node.poll(0.36)
    assert node.state == CLAIMED


def test_request_for_address_claimed_global_or_to_us_is_answered() -> None:
    node = claimed_node()
    node.poll(0.3)
    for t, da in ((5.0, GLOBAL), (5.5, 128)):
        node.poll(t)  # periodic CVW out of the way
        out = node.on_frame(t, *request(PGN_ADDRESS_CLAIMED, sa=NULL_ADDRESS, da=da))
        assert pgns(out) == [PGN_ADDRESS_CLAIMED]
        assert out[0].data == node.name.to_bytes(8, "little")
    node.poll(6.0)
    assert node.on_frame(6.0, *request(PGN_ADDRESS_CLAIMED, da=0x33)) == []  # not ours


def test_cvw_request_is_answered_with_current_data() -> None:
    node = claimed_node()
    node.set_data(PGN_CVW, cvw_payload(12340.0))
    for t, da in ((0.5, GLOBAL), (0.7, 128)):
        out = node.on_frame(t, *request(PGN_CVW, sa=0x21, da=da))
        assert pgns(out) == [PGN_CVW]
        ident = parse_id(out[0].can_id)
        assert (ident.sa, ident.da) == (128, GLOBAL)  # PDU2: always broadcast
        values = Codec.default().decode(PGN_CVW, 128, out[0].data)
        assert values is not None
        assert values.values["powered_vehicle_weight_kg"] == 12340.0


def test_unsupported_request_to_us_is_nacked_and_global_one_ignored() -> None:
    node = claimed_node()
    unsupported = 0xFEEA  # VW: we do not send it
    assert node.on_frame(0.5, *request(unsupported, sa=0x21, da=GLOBAL)) == []
    out = node.on_frame(0.6, *request(unsupported, sa=0x21, da=128))
    assert len(out) == 1
    ident = parse_id(out[0].can_id)
    assert (ident.pgn, ident.sa, ident.da) == (PGN_ACK, 128, GLOBAL)
    assert out[0].data == bytes((1, 0xFF, 0xFF, 0xFF, 0x21, 0xEA, 0xFE, 0x00))
    assert node.on_frame(0.7, *request(unsupported, sa=0x21, da=0x40)) == []  # not ours


def test_requests_before_the_claim_is_ours_are_not_answered() -> None:
    node = make_node()
    node.start(0.0)
    assert node.on_frame(0.1, *request(PGN_CVW)) == []
    assert node.on_frame(0.1, *request(0xFEEA, da=128)) == []
    assert node.counters["requests_before_claim"] == 2


def test_short_and_malformed_frames_are_counted_not_raised() -> None:
    node = claimed_node()
    assert node.on_frame(0.5, build_id(PGN_REQUEST, 0x21, 6), b"\x70") == []
    assert node.on_frame(0.5, build_id(PGN_ADDRESS_CLAIMED, 0x21, 6), b"\x01\x02") == []
    assert node.counters["short_requests"] == 1
    assert node.counters["short_claims"] == 1
    assert node.state == CLAIMED


def test_own_name_echo_is_not_a_contest() -> None:
    node = claimed_node()
    assert node.on_frame(0.5, *claim_frame(128, node.name)) == []
    assert node.state == CLAIMED and node.counters["own_name_seen"] == 1


def test_requests_answered_at_most_once_per_interval_per_pgn_and_requester() -> None:
    node = claimed_node()
    node.poll(0.3)
    answered = 0
    for k in range(100):  # 10 ms apart for 1 s, from one requester
        answered += len(node.on_frame(0.3 + k * 0.01 + 1e-6, *request(PGN_CVW, sa=0x21)))
    # 10 answers (one per 100 ms) plus the periodic CVW at t = 1.25
    assert 10 <= answered <= 11
    assert node.counters["requests_rate_limited"] >= 89
    # another requester is answered independently
    assert pgns(node.on_frame(1.305, *request(PGN_CVW, sa=0x22))) == [PGN_CVW]


def test_total_transmission_rate_is_bounded() -> None:
    node = claimed_node(max_frames_per_s=20.0, burst_frames=5)
    sent = 0
    t = 0.3
    for k in range(2000):  # a flood: 2000 requests in 2 s from 200 requesters, to us
        t = 0.3 + k * 0.001
        sent += len(node.on_frame(t, *request(0xFEEA + (k % 7), sa=k % 200, da=128)))
    # at most the bucket depth plus 20 frames/s over 2 s
    assert sent <= 5 + 20 * 2.0 + 1
    assert sent >= 40
    assert node.next_due_s() < t + 0.1  # queued frames keep the timer short
