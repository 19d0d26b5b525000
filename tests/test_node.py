"""The J1939 node state machine: address claim and contention, requests, NACK, rate bound."""

from __future__ import annotations

import random
from typing import Any

import pytest

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import (
    GLOBAL,
    NULL_ADDRESS,
    PGN_ACK,
    PGN_ADDRESS_CLAIMED,
    PGN_REQUEST,
    PGN_TP_CM,
    build_id,
    parse_id,
)
from vlsd.j1939.name import Name
from vlsd.j1939.node import (
    ARBITRARY_RANGE,
    CANNOT_CLAIM,
    CLAIMED,
    CLAIMING,
    Node,
    NodeConfig,
    Tx,
)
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


def test_not_arbitrary_capable_loser_sends_cannot_claim_falls_silent_and_tries_again() -> None:
    node = make_node(arbitrary=False)
    node.start(0.0)
    out = node.on_frame(0.1, *claim_frame(128, 3))
    assert len(out) == 1
    ident = parse_id(out[0].can_id)
    assert (ident.pgn, ident.sa, ident.da) == (PGN_ADDRESS_CLAIMED, NULL_ADDRESS, GLOBAL)
    assert out[0].data == node.name.to_bytes(8, "little")
    assert node.state == CANNOT_CLAIM and node.address is None
    # a global Request for Address Claimed gets Cannot Claim after a delay of at most 153 ms
    assert node.on_frame(0.5, *request(PGN_ADDRESS_CLAIMED)) == []
    due = node.next_due_s()
    assert 0.5 <= due <= 0.653
    assert [parse_id(f.can_id).sa for f in node.poll(due)] == [NULL_ADDRESS]
    sent = []
    for k in range(1, 20):  # silent (no CVW, answers or NACKs) until the first retry, 2 s on
        t = 0.1 + k * 0.1
        sent += node.poll(t)
        sent += node.on_frame(t, *request(PGN_CVW, sa=0x21, da=128))
    assert sent == []
    retry = node.next_due_s()
    assert 2.1 <= retry <= 2.1 + 0.153
    out = node.poll(retry)  # a new attempt at the preferred address
    assert [(parse_id(f.can_id).pgn, parse_id(f.can_id).sa) for f in out] == [
        (PGN_ADDRESS_CLAIMED, 128)
    ]
    assert node.counters["claim_retries"] == 1
    node.on_frame(retry + 0.1, *claim_frame(128, 3))  # the lower NAME is still there
    assert node.state == CANNOT_CLAIM
    assert node.next_due_s() >= retry + 0.1 + 4.0  # the delay doubles
    node.poll(node.next_due_s())
    assert pgns(node.poll(node.next_due_s() + 0.25)) == [PGN_CVW]  # gone: the address is ours


def test_lower_name_keeps_its_wait_through_a_contest() -> None:
    node = make_node(arbitrary=False)
    node.start(0.0)
    assert node.on_frame(0.1, *claim_frame(128, node.name + 10)) == []
    out = node.poll(0.2)  # answered 200 ms after our claim: before the contender's wait ends
    assert pgns(out) == [PGN_ADDRESS_CLAIMED] and parse_id(out[0].can_id).sa == 128
    node.poll(0.25)  # a contest we win does not restart the wait (a flood would never end it)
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
    assert pgns(node.poll(1.305)) == [PGN_CVW]  # the periodic one
    assert pgns(node.on_frame(1.305, *request(PGN_CVW, sa=0x22))) == [PGN_CVW]


def test_total_transmission_rate_is_bounded() -> None:
    node = claimed_node(max_frames_per_s=20.0, burst_frames=5)
    sent = 0
    t = 0.3
    for k in range(2000):  # a flood: 2000 requests in 2 s from 200 requesters, to us
        t = 0.3 + k * 0.001
        sent += len(node.on_frame(t, *request(0xFEEA + (k % 7), sa=k % 200, da=128)))
    # at most the bucket depth plus 20 frames/s over 2 s, and the periodic CVW at 0.3 and 1.3
    assert sent <= 5 + 20 * 2.0 + 1 + 2
    assert sent >= 40
    assert node.next_due_s() < t + 0.1  # queued frames keep the timer short


# -- abuse: floods, spoofed claims, refused sends, transport protocol

PGN_STATUS = 0xFF50


def flood_node() -> Node:
    node = make_node()
    node.add_group(PGN_STATUS, bytes(8), priority=6, period_s=1.0)
    return node


def run_flood(node: Node, rate_hz: float, frame: Any, duration_s: float = 10.0) -> list[Tx]:
    """Start the node, then feed `frame(k)` (can_id, data) at `rate_hz` for `duration_s` of
    simulated time, polling the node whenever it is due in between; all it sent."""
    sent = node.start(0.0)
    n = int(rate_hz * duration_s)
    for k in range(n):
        t = k / rate_hz
        while node.next_due_s() <= t:
            sent += node.poll(node.next_due_s())
        sent += node.on_frame(t, *frame(k))
    while node.next_due_s() <= duration_s:
        sent += node.poll(node.next_due_s())
    return sent


@pytest.mark.parametrize("rate_hz", [50.0, 1000.0])
def test_periodic_groups_keep_their_periods_under_a_request_flood(rate_hz: float) -> None:
    rng = random.Random(8)
    pgn_of = [rng.randrange(0, 0x40000) & 0x3FF00 for _ in range(int(rate_hz * 10))]
    node = flood_node()
    sent = run_flood(node, rate_hz, lambda k: request(pgn_of[k] or 0x100, sa=k % 250, da=128))
    periodic = [f for f in sent if parse_id(f.can_id).pgn in (PGN_CVW, PGN_STATUS)]
    # claimed at 0.25 s: CVW and status at 0.25, 1.25, ..., 9.25: ten each in 10 s
    assert pgns(periodic).count(PGN_CVW) == 10
    assert pgns(periodic).count(PGN_STATUS) == 10
    nacks = [f for f in sent if parse_id(f.can_id).pgn == PGN_ACK]
    assert 0 < len(nacks) <= 5 + 20 * 10  # the answers' own budget
    assert node.counters["nacks_sent"] == len(nacks)
    assert node.counters["tx_queue_full"] + node.counters["answers_late"] > 0  # counted, dropped


def test_claim_flood_is_answered_at_a_bounded_rate_and_cvw_keeps_going() -> None:
    node = flood_node()
    spoof = claim_frame(128, node.name + 1)  # a higher NAME: we win every contest
    sent = run_flood(node, 50.0, lambda k: spoof, duration_s=468 / 50.0)
    sent += node.poll(10.0)
    assert node.counters["contests_won"] == 468
    claims = [f for f in sent if parse_id(f.can_id).pgn == PGN_ADDRESS_CLAIMED]
    assert all(parse_id(f.can_id).sa == 128 for f in claims)
    assert len(claims) <= 1 + 10.0 / 0.2 + 1  # at most one per 200 ms
    assert pgns(sent).count(PGN_CVW) == 10
    assert pgns(sent).count(PGN_STATUS) == 10
    assert node.state == CLAIMED and node.address == 128


def test_every_spoofed_claim_is_answered_within_200_ms() -> None:
    node = claimed_node()
    spoofs, answers = [], []
    for k in range(40):  # one spoofed claim every 30 ms
        t = 0.3 + k * 0.03
        while node.next_due_s() <= t:
            due = node.next_due_s()
            if PGN_ADDRESS_CLAIMED in pgns(node.poll(due)):
                answers.append(due)
        spoofs.append(t)
        if PGN_ADDRESS_CLAIMED in pgns(node.on_frame(t, *claim_frame(128, node.name + 1))):
            answers.append(t)
    node.poll(2.0)
    assert len(answers) <= 1 + 1.2 / 0.2
    for t in spoofs[:-7]:  # before a contender's own 250 ms wait ends
        assert any(t <= a <= t + 0.2 for a in answers)


def test_spoofed_claims_on_every_address_then_recovery_within_60_s() -> None:
    node = make_node(arbitrary=True)
    node.start(0.0)
    t = 0.0
    while node.state != CANNOT_CLAIM:  # a spoofer with a lower NAME takes whatever we claim
        t += 0.01
        assert node.address is not None
        node.on_frame(t, *claim_frame(node.address, 3))
        for address in ARBITRARY_RANGE:
            node.on_frame(t, *claim_frame(address, 4 + address))
    assert node.counters["contests_lost"] >= 2
    # the spoofing goes on for 100 s: each retry meets it again
    stop_s = t + 100.0
    while t < stop_s:
        t += 0.02
        node.poll(t)
        if node.address is not None:  # one lower NAME per address
            node.on_frame(t, *claim_frame(node.address, 4 + node.address))
        assert node.state != CLAIMED
    assert node.counters["claim_retries"] >= 3
    # then it stops: CVW again within 60 s
    cvw_at = None
    while t < stop_s + 60.0 and cvw_at is None:
        t = max(t, node.next_due_s())
        if PGN_CVW in pgns(node.poll(t)):
            cvw_at = t
    assert cvw_at is not None and cvw_at - stop_s <= 60.0


def test_a_refused_claim_is_not_a_claim() -> None:
    node = make_node()
    out = node.start(0.0)
    node.not_sent(0.0, out[0])  # "Network is down"
    assert node.poll(0.24) == [] and node.state == CLAIMING  # no CVW from an unclaimed address
    out = node.poll(0.25)  # sent again 250 ms later
    assert pgns(out) == [PGN_ADDRESS_CLAIMED] and node.state == CLAIMING
    node.not_sent(0.25, out[0])
    out = node.poll(0.5)
    assert pgns(out) == [PGN_ADDRESS_CLAIMED] and node.state == CLAIMING
    assert node.counters["claims_not_sent"] == 2
    assert node.poll(0.74) == []
    assert pgns(node.poll(0.75)) == [PGN_CVW] and node.state == CLAIMED  # 250 ms after it went


def rts(sa: int, da: int, pgn: int = 0xFEE3, size: int = 100) -> tuple[int, bytes]:
    data = bytes((0x10, size & 0xFF, size >> 8, -(-size // 7), 0xFF, *pgn.to_bytes(3, "little")))
    return build_id(PGN_TP_CM, sa, 7, da), data


def test_rts_to_us_gets_a_connection_abort() -> None:
    node = claimed_node()
    out = node.on_frame(0.5, *rts(0x21, 128))
    assert len(out) == 1
    ident = parse_id(out[0].can_id)
    assert (ident.pgn, ident.sa, ident.da, ident.priority) == (PGN_TP_CM, 128, 0x21, 7)
    # control 255, reason 1 (no more sessions), 3 x 0xFF, the PGN of the refused transfer
    assert out[0].data == bytes((0xFF, 1, 0xFF, 0xFF, 0xFF, 0xE3, 0xFE, 0x00))
    assert node.on_frame(0.6, *rts(0x21, 0x40)) == []  # an RTS to another node is not ours
    bam = (0x20, 100, 0, 15, 0xFF, 0xE3, 0xFE, 0x00)
    assert node.on_frame(0.7, build_id(PGN_TP_CM, 0x21, 7, GLOBAL), bytes(bam)) == []
    assert node.counters["tp_rts_aborted"] == 1


def test_a_group_longer_than_8_bytes_goes_by_bam() -> None:
    node = make_node()
    node.add_group(0xFECA, bytes(range(10)), priority=6, period_s=1.0)
    sent = node.start(0.0)
    while node.next_due_s() < 1.0:
        sent += node.poll(node.next_due_s())
    tp = [f for f in sent if parse_id(f.can_id).pgn in (PGN_TP_CM, 0xEB00)]
    assert [f.data[0] for f in tp] == [0x20, 1, 2]  # BAM announcement, then packets 1 and 2
    assert tp[0].data == bytes((0x20, 10, 0, 2, 0xFF, 0xCA, 0xFE, 0x00))
    assert tp[1].data[1:] + tp[2].data[1:4] == bytes(range(10))
