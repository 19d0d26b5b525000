"""J1939-21 BAM transport: framing, reassembly, robustness, and a real capture."""

from __future__ import annotations

import random

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import REAL_LOGS_DIR

from vlsd.j1939.ids import PGN_TP_CM, PGN_TP_DT, build_id, parse_id
from vlsd.j1939.tp import BamReassembler, Reassembled, bam_frames

PGN_EC1 = 0xFEE3
PGN_VI = 0xFEEC  # Vehicle Identification
REAL_LOG = REAL_LOGS_DIR / "css-j1939-stationary-186s.log"
EEC1_ID = build_id(0xF004, 0x00, priority=3)


def feed_all(rx: BamReassembler, frames: list[tuple[float, int, bytes]]) -> list[Reassembled]:
    out = []
    for t_s, can_id, data in frames:
        got = rx.feed(can_id, data, t_s)
        if got is not None:
            out.append(got)
    return out


def payload_of(size: int) -> bytes:
    return bytes((i * 37 + 11) & 0xFF for i in range(size))


# --- framing -------------------------------------------------------------------------------


def test_bam_frames_layout() -> None:
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00, t0_s=10.0, gap_s=0.05)
    assert len(frames) == 1 + 6
    t0, cm_id, cm = frames[0]
    assert t0 == 10.0
    ident = parse_id(cm_id)
    assert (ident.pgn, ident.sa, ident.da, ident.priority) == (PGN_TP_CM, 0x00, 0xFF, 7)
    assert cm == bytes([0x20, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0x00])
    for seq, (t_s, dt_id, dt) in enumerate(frames[1:], start=1):
        assert parse_id(dt_id).pgn == PGN_TP_DT and parse_id(dt_id).da == 0xFF
        assert t_s == pytest.approx(10.0 + 0.05 * seq)
        assert len(dt) == 8 and dt[0] == seq
    # 40 bytes = 5 full packets + 5 bytes; the last 2 are padding.
    assert frames[-1][2][-2:] == b"\xff\xff"
    assert frames[-1][2][1:6] == payload_of(40)[35:]


@pytest.mark.parametrize("size", [0, 8, 1786])
def test_bam_frames_rejects_sizes_outside_9_to_1785(size: int) -> None:
    with pytest.raises(ValueError, match="Expected a payload of 9..1785 bytes"):
        bam_frames(PGN_EC1, bytes(size), sa=0)


def test_constructor_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        BamReassembler(timeout_s=0)
    with pytest.raises(ValueError, match="max_size"):
        BamReassembler(max_size=2000)


# --- round trip ----------------------------------------------------------------------------


@pytest.mark.parametrize("size", [9, 34, 39, 40, 1785])
def test_round_trip_known_sizes(size: int) -> None:
    rx = BamReassembler()
    payload = payload_of(size)
    got = feed_all(rx, bam_frames(PGN_EC1, payload, sa=0x00, t0_s=1.0))
    assert [g[:3] for g in got] == [(PGN_EC1, 0x00, payload)]
    assert got[0].t_s == pytest.approx(1.0 + 0.05 * -(-size // 7))
    assert rx.counters["completed"] == 1 and rx.open_sessions == 0


@settings(max_examples=60, deadline=None)
@given(
    payload=st.binary(min_size=9, max_size=1785),
    pgn=st.integers(0, 0x3FFFF),
    sa=st.integers(0, 253),
    gap_s=st.floats(0.05, 0.2),
)
def test_round_trip_any_size(payload: bytes, pgn: int, sa: int, gap_s: float) -> None:
    rx = BamReassembler()
    got = feed_all(rx, bam_frames(pgn, payload, sa=sa, t0_s=100.0, gap_s=gap_s))
    assert [(g.pgn, g.sa, g.payload) for g in got] == [(pgn, sa, payload)]


# --- faults --------------------------------------------------------------------------------


def test_lost_packet_gives_nothing_and_the_next_bam_still_works() -> None:
    rx = BamReassembler()
    first = bam_frames(PGN_EC1, payload_of(40), sa=0x00, t0_s=0.0)
    del first[3]  # packet 3 lost
    assert feed_all(rx, first) == []
    assert rx.open_sessions == 1
    second = bam_frames(PGN_EC1, payload_of(39), sa=0x00, t0_s=5.0)
    got = feed_all(rx, second)
    assert [g.payload for g in got] == [payload_of(39)]
    # The unfinished session was idle for > 750 ms when the new BAM arrived.
    assert rx.counters["timeout"] == 1 and rx.counters["completed"] == 1


def test_new_bam_within_t1_replaces_an_unfinished_one() -> None:
    rx = BamReassembler()
    first = bam_frames(PGN_EC1, payload_of(40), sa=0x00, t0_s=0.0)[:3]
    second = bam_frames(PGN_EC1, payload_of(34), sa=0x00, t0_s=0.2)
    got = feed_all(rx, first + second)
    assert [g.payload for g in got] == [payload_of(34)]
    assert rx.counters["replaced"] == 1


def test_lost_last_packet_is_counted_by_expire() -> None:
    rx = BamReassembler()
    assert feed_all(rx, bam_frames(PGN_EC1, payload_of(40), sa=0x00)[:-1]) == []
    assert rx.expire(0.30) == 0  # last packet at 0.25 s: still within T1
    assert rx.expire(1.01) == 1
    assert rx.counters["timeout"] == 1 and rx.open_sessions == 0


def test_repeated_packet_gives_the_payload_once() -> None:
    rx = BamReassembler()
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00)
    frames = frames[:3] + [frames[2], frames[2]] + frames[3:] + [frames[-1]]
    got = feed_all(rx, frames)
    assert [g.payload for g in got] == [payload_of(40)]
    # Two repeats inside the session; the repeat after completion finds no session.
    assert rx.counters["repeated_dt"] == 2 and rx.counters["dt_without_cm"] == 1


def test_reordered_packets_give_the_payload() -> None:
    rx = BamReassembler()
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00)
    cm, dts = frames[0], frames[1:]
    order = [5, 0, 3, 1, 4, 2]
    # Packets arrive 6, 1, 4, 2, 5, 3, on the usual 50 ms clock.
    shuffled = [(0.05 * (k + 1), dts[i][1], dts[i][2]) for k, i in enumerate(order)]
    got = feed_all(rx, [cm, *shuffled])
    assert [g.payload for g in got] == [payload_of(40)]


def test_two_senders_interleaved() -> None:
    rx = BamReassembler()
    a = bam_frames(PGN_EC1, payload_of(40), sa=0x00, t0_s=0.0)
    b = bam_frames(0xFECA, payload_of(20)[::-1], sa=0x03, t0_s=0.01)
    merged = sorted(a + b, key=lambda f: f[0])
    got = feed_all(rx, merged)
    assert sorted((g.sa, g.pgn, g.payload) for g in got) == [
        (0x00, PGN_EC1, payload_of(40)),
        (0x03, 0xFECA, payload_of(20)[::-1]),
    ]


def test_gap_over_t1_discards_the_session() -> None:
    rx = BamReassembler()
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00)
    late = [(t + 0.9, i, d) for t, i, d in frames[4:]]  # 0.15 s -> 1.1 s between packets 3, 4
    assert feed_all(rx, frames[:4] + late) == []
    assert rx.counters["timeout"] == 1 and rx.counters["dt_without_cm"] == 2


def test_gap_just_under_t1_is_fine() -> None:
    rx = BamReassembler()
    got = feed_all(rx, bam_frames(PGN_EC1, payload_of(40), sa=0x00, gap_s=0.74))
    assert [g.payload for g in got] == [payload_of(40)]


def test_short_unpadded_last_packet_is_accepted() -> None:
    rx = BamReassembler()
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00)
    t_s, can_id, data = frames[-1]
    frames[-1] = (t_s, can_id, data[:6])  # seq + the 5 bytes still needed
    assert [g.payload for g in feed_all(rx, frames)] == [payload_of(40)]


CM_ID = build_id(PGN_TP_CM, 0x00, 7)
DT_ID = build_id(PGN_TP_DT, 0x00, 7)


@pytest.mark.parametrize(
    ("can_id", "data", "reason"),
    [
        (CM_ID, b"\x20\x28\x00\x06", "short_cm"),
        (CM_ID, bytes([0x42, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0]), "bad_control"),
        (CM_ID, bytes([0x10, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0]), "connection_mode"),
        (
            build_id(PGN_TP_CM, 0, 7, da=0x17),
            bytes([0x20, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0]),
            "bam_not_global",
        ),
        (CM_ID, bytes([0x20, 8, 0, 2, 0xFF, 0xE3, 0xFE, 0]), "bad_size"),
        (CM_ID, bytes([0x20, 0xFA, 0x06, 0xFF, 0xFF, 0xE3, 0xFE, 0]), "bad_size"),  # 1786
        (CM_ID, bytes([0x20, 40, 0, 5, 0xFF, 0xE3, 0xFE, 0]), "bad_count"),
        (CM_ID, bytes([0x20, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0x04]), "bad_pgn"),
        (DT_ID, bytes([1, 1, 2, 3, 4, 5, 6, 7]), "dt_without_cm"),
        (build_id(PGN_TP_DT, 0, 7, da=0x17), bytes(8), "connection_mode"),
    ],
)
def test_garbage_is_counted(can_id: int, data: bytes, reason: str) -> None:
    rx = BamReassembler()
    assert rx.feed(can_id, data, 0.0) is None
    assert rx.counters[reason] == 1
    assert sum(rx.counters.values()) == 1
    assert rx.open_sessions == 0


def test_bad_dt_inside_a_session_is_counted_and_harmless() -> None:
    rx = BamReassembler()
    frames = bam_frames(PGN_EC1, payload_of(40), sa=0x00)
    bad = [
        (0.01, DT_ID, b""),
        (0.02, DT_ID, b"\x07" + bytes(7)),
        (0.03, DT_ID, b"\x00" + bytes(7)),
        (0.04, DT_ID, b"\x01\x02\x03"),
    ]
    got = feed_all(rx, frames[:1] + bad + frames[1:])
    assert [g.payload for g in got] == [payload_of(40)]
    assert rx.counters["short_dt"] == 2 and rx.counters["bad_sequence"] == 2


def test_max_size_limits_what_is_accepted() -> None:
    rx = BamReassembler(max_size=100)
    assert feed_all(rx, bam_frames(PGN_EC1, payload_of(101), sa=0)) == []
    assert rx.counters["bad_size"] == 1


def test_other_groups_are_ignored_without_counting() -> None:
    rx = BamReassembler()
    assert rx.feed(EEC1_ID, bytes(8), 0.0) is None
    assert rx.feed(0x123, bytes(8), 0.0) is None  # 11-bit id
    assert rx.feed(build_id(0x1EC00, 0, 7), bytes([0x20, 40, 0, 6, 0xFF, 0, 0, 0]), 0.0) is None
    assert sum(rx.counters.values()) == 0


frame_st = st.tuples(
    st.one_of(
        st.builds(
            lambda sa, da, p: build_id(PGN_TP_CM, sa, p, da),
            st.integers(0, 255),
            st.sampled_from([0xFF, 0x00, 0x17]),
            st.integers(0, 7),
        ),
        st.builds(
            lambda sa, da, p: build_id(PGN_TP_DT, sa, p, da),
            st.integers(0, 255),
            st.sampled_from([0xFF, 0x00, 0x17]),
            st.integers(0, 7),
        ),
        st.integers(0, 0x1FFFFFFF),
    ),
    st.binary(max_size=8),
    st.floats(-1.0, 1.0),
)


# Pieces of well-formed BAMs (CM or one of 3 packets) from three senders, so that the noise
# also opens, completes, replaces and times out sessions.
bam_piece_st = st.builds(
    lambda sa, k, dt_s: (*bam_frames(PGN_EC1, payload_of(20), sa=sa)[k][1:], dt_s),
    st.integers(0, 2),
    st.integers(0, 3),
    st.floats(0.0, 1.0),
)


@settings(max_examples=150, deadline=None)
@given(noise=st.lists(st.one_of(frame_st, bam_piece_st), max_size=60))
def test_random_frames_never_raise(noise: list[tuple[int, bytes, float]]) -> None:
    rx = BamReassembler()
    t_s = 0.0
    payloads = 0
    for can_id, data, dt_s in noise:
        t_s += dt_s
        got = rx.feed(can_id, data, t_s)
        if got is not None:
            assert 9 <= len(got.payload) <= 1785
            payloads += 1
    rx.expire(t_s + 10.0)
    assert rx.open_sessions == 0
    c = rx.counters
    assert c["completed"] == payloads
    # Every session opened ended one way: completed, replaced by a new BAM, or timed out.
    assert c["bam_started"] == c["completed"] + c["replaced"] + c["timeout"]


@settings(max_examples=40, deadline=None)
@given(noise=st.lists(frame_st, max_size=40), rng=st.randoms(use_true_random=False))
def test_noise_from_other_senders_does_not_disturb_a_bam(
    noise: list[tuple[int, bytes, float]], rng: random.Random
) -> None:
    payload = payload_of(40)
    merged = bam_frames(PGN_EC1, payload, sa=0x00, gap_s=0.1)
    # Noise frames from any other SA go in at random places after the BAM's CM frame, stamped
    # with the time of the frame before them.
    for can_id, data, _ in noise:
        if can_id & 0xFF != 0x00:
            k = rng.randint(1, len(merged))
            merged.insert(k, (merged[k - 1][0], can_id, data))
    got = [g for g in feed_all(BamReassembler(), merged) if g.sa == 0x00]
    assert [g.payload for g in got] == [payload]


# --- real capture --------------------------------------------------------------------------


@pytest.mark.skipif(not REAL_LOG.exists(), reason="real capture not present")
def test_real_capture_reassembles_ec1() -> None:
    rx = BamReassembler()
    got = []
    for msg in can.LogReader(str(REAL_LOG)):
        r = rx.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp)
        if r is not None:
            got.append(r)
    # The engine (SA 0x00) broadcasts EC1 by BAM about every 5.1 s, and Vehicle Identification
    # three times near the end: both 28 bytes in 4 packets.
    assert rx.counters["completed"] == 16 and rx.counters["bam_started"] == 16
    assert sum(rx.counters.values()) == 32  # nothing malformed, dropped or repeated
    ec1 = [g for g in got if g.pgn == PGN_EC1]
    vi = [g for g in got if g.pgn == PGN_VI]
    assert len(ec1) == 13 and len(vi) == 3
    assert {(g.sa, len(g.payload)) for g in got} == {(0x00, 28)}
    for g in ec1:
        assert (g.payload[0] | g.payload[1] << 8) * 0.125 == 850.0  # SPN 188 idle speed, rpm
        assert (
            g.payload[19] | g.payload[20] << 8 == 630
        )  # SPN 544 reference torque (bytes 20-21), Nm
    # SPN 237 VIN: 17 ASCII characters first, the field ends with the '*' delimiter.
    assert vi[0].payload[:17].isalnum() and vi[0].payload[-1:] == b"*"
