"""Limits tested exactly at their bounds and just past them, so that moving a bound or turning a
`>` into `>=` fails: the gate's speed range, the staleness limits, J1939-21's BAM T1 and
J1939-81's self-configurable address range."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_ADDRESS_CLAIMED, build_id
from vlsd.j1939.name import Name
from vlsd.j1939.node import CANNOT_CLAIM, Node, NodeConfig
from vlsd.j1939.tp import BamReassembler, bam_frames
from vlsd.pipeline import Pipeline, PipelineConfig

CODEC = Codec.default()
Frame = tuple[float, int, bytes]

# -- the gate


def steady(
    speed_kmh: float, until_s: float, stop: tuple[str, float] | None = None
) -> Iterator[Frame]:
    """Every group the gate reads, every 10 ms from t = 1 ms: top gear, no brake, no clutch,
    at `speed_kmh`. `stop` = (group, t): that group's last frame is at exactly t."""
    values = {
        "EEC1": {"engine_speed_rpm": 1500.0, "actual_torque_pct": 60.0},
        "EEC2": {"pedal_pct": 55.0},
        "CCVS1": {"speed_mps": speed_kmh / 3.6, "clutch_switch": 0.0, "brake_switch": 0.0},
        "ETC1": {"driveline_engaged": 1.0, "shift_in_process": 0.0},
        "ETC2": {"current_gear": 6.0},
        "VDC2": {"accel_mps2": 0.3},
    }
    payloads = {g: (CODEC.frame_id(g, 0), CODEC.encode(g, v)) for g, v in values.items()}
    frames = [(0.001 + k * 0.01, g) for k in range(round(until_s / 0.01)) for g in payloads]
    if stop is not None:
        group, t_last = stop
        frames = [(t, g) for t, g in frames if g != group or t < t_last] + [(t_last, group)]
    for t, g in sorted(frames):
        yield (t, *payloads[g])


def window_ends(frames: Iterator[Frame], config: PipelineConfig) -> list[float]:
    pipeline = Pipeline(config)
    return [w.t_end_s for t, can_id, data in frames for w in pipeline.feed(t, can_id, data)]


# A window after every accepted sample; acceleration from VDC2 and EC1's reference torque given,
# so that every signal is there from the first frames.
SHORT: dict[str, Any] = {
    "window_s": 0.2,
    "hop_s": 0.1,
    "accel_source": "vdc2",
    "reference_torque_nm": 1000.0,
}
RESOLUTION_KMH = 1 / 256  # CCVS1 wheel-based vehicle speed (SPN 84)


@pytest.mark.parametrize(
    ("speed_kmh", "accepted"),
    [
        (60.0 - RESOLUTION_KMH, False),
        (60.0, True),
        (95.0, True),
        (95.0 + RESOLUTION_KMH, False),
    ],
)
def test_gate_takes_60_to_95_kmh_inclusive(speed_kmh: float, accepted: bool) -> None:
    ends = window_ends(steady(speed_kmh, 2.0), PipelineConfig(**SHORT))
    assert (len(ends) > 10) is accepted and (len(ends) == 0) is not accepted, ends


# Each required signal, the group that carries it and how old it may get: about three periods of
# the group on a real truck, never less than 0.15 s.
@pytest.mark.parametrize(
    ("signal", "group", "limit"),
    [
        ("speed_mps", "CCVS1", 0.35),
        ("brake_switch", "CCVS1", 0.35),
        ("accel_mps2", "VDC2", 0.15),
        ("engine_speed_rpm", "EEC1", 0.15),
        ("actual_torque_pct", "EEC1", 0.15),
        ("pedal_pct", "EEC2", 0.25),
        ("current_gear", "ETC2", 0.35),
    ],
)
def test_a_signal_is_fresh_exactly_at_its_staleness_limit_and_stale_just_after(
    signal: str, group: str, limit: float
) -> None:
    # Only `signal` keeps its default limit; the others of its group may age.
    relaxed = {k: (v if k == signal else 5.0) for k, v in PipelineConfig().staleness_s.items()}
    config = PipelineConfig(**SHORT, staleness_s=relaxed)
    ticks = window_ends(steady(80.0, 1.5), config)
    # A sample time t where the last frame at t - limit is exactly `limit` old in floating point.
    exact = [
        k for k, t in enumerate(ticks) if t - (t - limit) == limit and t - limit > 0.001 and k > 0
    ]
    assert exact, ticks
    before, tick = ticks[exact[0] - 1], ticks[exact[0]]
    at_limit = window_ends(steady(80.0, 1.5, (group, tick - limit)), config)
    just_over = window_ends(steady(80.0, 1.5, (group, tick - limit - 1e-6)), config)
    assert tick in at_limit
    assert tick not in just_over and before in just_over


# -- J1939-21 BAM: T1 = 750 ms between packets

EC1_PGN = CODEC.group("EC1").pgn
PAYLOAD = bytes(range(40))  # 6 packets


def reassemble(frames: list[Frame], rx: BamReassembler) -> bytes | None:
    done = [r for t, can_id, data in frames if (r := rx.feed(can_id, data, t)) is not None]
    return done[0].payload if done else None


def test_bam_packets_exactly_t1_apart_are_reassembled() -> None:
    rx = BamReassembler()
    assert reassemble(bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.0, 0.75), rx) == PAYLOAD
    assert rx.counters["timeout"] == 0


def test_bam_packet_just_over_t1_after_the_last_drops_the_message() -> None:
    frames = bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.0, 0.05)  # CM, then packets 1-6
    delay = 0.75 + 1e-6 - 0.05  # packet 3 comes just over T1 after packet 2
    late = frames[:3] + [(t + delay, can_id, data) for t, can_id, data in frames[3:]]
    rx = BamReassembler()
    assert reassemble(late, rx) is None
    assert rx.counters["timeout"] == 1 and rx.counters["dt_without_cm"] == 3


def test_expire_keeps_a_session_exactly_t1_idle_and_drops_it_just_after() -> None:
    rx = BamReassembler()
    reassemble(bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.0, 0.05)[:3], rx)  # CM and 2 packets
    assert rx.expire(100.1 + 0.75) == 0 and rx.open_sessions == 1
    assert rx.expire(100.1 + 0.75 + 1e-6) == 1 and rx.open_sessions == 0
    assert rx.counters["timeout"] == 1


def test_new_bam_exactly_t1_after_an_unfinished_one_counts_as_replaced_not_timeout() -> None:
    rx = BamReassembler()
    first = bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.0, 0.05)
    reassemble(first[:3], rx)
    reassemble(bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.1 + 0.75, 0.05)[:1], rx)
    reassemble(bam_frames(EC1_PGN, PAYLOAD, 0, 6, 100.85 + 0.75 + 1e-6, 0.05)[:1], rx)
    assert (rx.counters["replaced"], rx.counters["timeout"]) == (1, 1)


# -- J1939-81: self-configurable addresses 128..247


def test_node_beaten_everywhere_moves_through_128_to_247_then_cannot_claim() -> None:
    node = Node(NodeConfig(name=Name(identity_number=1000, manufacturer_code=100, function=130)))
    node.start(0.0)
    held: list[int] = []
    t = 0.0
    while node.state != CANNOT_CLAIM and len(held) < 300:
        assert node.address is not None
        held.append(node.address)
        t += 0.01
        stronger = Name(identity_number=len(held)).to_bytes()  # function 0: a lower NAME
        node.on_frame(t, build_id(PGN_ADDRESS_CLAIMED, node.address, 6), stronger)
    assert held == list(range(128, 248))
    assert node.state == CANNOT_CLAIM
