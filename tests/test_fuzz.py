"""Fuzzed: random and targeted frames with misbehaving timestamps through the daemon's whole
per-frame path (tests/fuzz_support.py), and the bugs the fuzz found, each as its own case.

The million-frame run is marked `slow` (CI's `-m "not vcan"` runs it; `-m "not slow"` leaves
it out); a 100,000-frame run of another seed is in the quick path.
"""

from __future__ import annotations

import functools
import math

import can
import pytest
from fuzz_support import LOST_CONTESTS, FuzzResult, run_fuzz

from vlsd.config import DaemonConfig
from vlsd.j1939.ids import GLOBAL, PGN_TP_CM, build_id
from vlsd.j1939.name import Name
from vlsd.j1939.node import ARBITRARY_RANGE, CLAIMED, Node, NodeConfig
from vlsd.j1939.tp import CONTROL_RTS, MAX_SIZE
from vlsd.pipeline import Pipeline
from vlsd.session import Session
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

# The largest thing the daemon may rightly hold: a BAM's reassembly buffer (255 packets x 7).
MAX_CONTAINER = MAX_SIZE
MAX_TP_SESSIONS = 256  # one per source address


def check(r: FuzzResult, frames: int) -> None:
    seed = f"seed {r.seed}"
    assert r.frames == frames, seed
    assert r.frame_exceptions == 0, f"{seed}: {r.frame_exceptions} frames raised"
    # every kind of abuse was in the mix, and the model ran on windows between it
    assert min(r.kinds.values()) > 0 and len(r.kinds) == 11, (seed, r.kinds)
    assert r.odd_times > frames // 100, seed
    assert r.events["bad_timestamp"] > 0 and r.events["time_jump"] > 0, (seed, r.events)
    assert r.windows > 0, seed
    # it kept publishing under the fuzz, lost each targeted contest to the next free address,
    # and afterwards claims and sends CVW from there
    assert r.sent_during["cvw"] > 0 and r.sent_during["claim"] > LOST_CONTESTS, seed
    assert r.node_state == CLAIMED, seed
    assert r.node_address == ARBITRARY_RANGE[LOST_CONTESTS], seed
    assert r.sent_after["cvw"] >= 2, (seed, r.sent_after)
    # memory: nothing held grows with the frames
    path, size = r.largest_containers[0]
    assert size <= MAX_CONTAINER, (seed, r.largest_containers)
    sessions = [n for p, n in r.largest_containers if p.endswith("_tp._sessions")]
    assert all(n <= MAX_TP_SESSIONS for n in sessions), seed


def test_fuzz_100k_frames_through_the_daemon() -> None:
    check(run_fuzz(seed=1, frames=100_000), 100_000)


@pytest.mark.slow
def test_fuzz_a_million_frames_through_the_daemon() -> None:
    check(run_fuzz(seed=2, frames=1_000_000), 1_000_000)


# -- what the fuzz found


def test_rts_naming_a_pgn_wider_than_18_bits_gets_no_abort_and_raises_nothing() -> None:
    node = Node(NodeConfig(Name(function=255, arbitrary_address_capable=1)))
    node.start(0.0)
    node.poll(0.3)
    assert node.state == CLAIMED and node.address is not None
    rts = bytes((CONTROL_RTS, 100, 0, 15, 0xFF)) + (0x4AA854).to_bytes(3, "little")
    sent = node.on_frame(0.4, build_id(PGN_TP_CM, 0x21, 7, node.address), rts)
    sent += node.poll(1.0)
    assert all((tx.can_id >> 16) & 0xFF != PGN_TP_CM >> 8 for tx in sent)
    assert node.counters["tp_rts_aborted"] == 0
    # a well-formed RTS is still answered with an abort
    rts = bytes((CONTROL_RTS, 100, 0, 15, 0xFF)) + (0xFECA).to_bytes(3, "little")
    sent = node.on_frame(1.1, build_id(PGN_TP_CM, 0x21, 7, node.address), rts)
    sent += node.poll(1.2)
    assert node.counters["tp_rts_aborted"] == 1
    assert any((tx.can_id >> 16) & 0xFF == PGN_TP_CM >> 8 for tx in sent)


@pytest.mark.parametrize("t_s", [1e300, 1e16, math.inf, math.nan, -1.0])
def test_frames_stamped_by_a_clock_stuck_far_off_are_dropped_not_looped_on(t_s: float) -> None:
    """Two frames at 1e300 s: the grid's next tick times dt rounds back to 1e300 however far
    the tick counts, so the resampling loop never ended (before: a hang)."""
    p = Pipeline()
    frame = (build_id(0xFEF1, 0x00, 6, GLOBAL), bytes(8))  # CCVS1
    for _ in range(3):
        assert p.feed(t_s, *frame) == []
    assert p.stats().events["bad_timestamp"] == 3
    p.feed(100.0, *frame)
    assert p.stats().frames == 1


@functools.cache
def drive() -> list[tuple[float, int, bytes]]:
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=1), Manoeuvre(70.0, 0.5, 0.9, 1.0, 20.0))
    return [(t, i, bytes(d)) for t, i, d in run.frames()]


def windows_of(frames: list[tuple[float, int, bytes]]) -> int:
    p = Pipeline()
    return sum(len(p.feed(t, i, d)) for t, i, d in frames)


@pytest.mark.parametrize("t_s", [math.nan, math.inf, float("1e400"), -1.0, 1e12])
def test_one_oddly_stamped_frame_costs_no_window(t_s: float) -> None:
    """A NaN-stamped CCVS1 used to disable estimation for the rest of a log, and a NaN or inf
    first frame raised; now either frame is dropped and the drive gives every window."""
    frames = drive()
    clean = windows_of(frames)
    assert clean > 0
    k = next(k for k, f in enumerate(frames) if k > 500 and (f[1] >> 8) & 0x3FFFF == 0xFEF1)
    odd_ccvs1 = [*frames[:k], (t_s, *frames[k][1:]), *frames[k + 1 :]]
    odd_first = [(t_s, *frames[0][1:]), *frames[1:]]
    assert windows_of(odd_ccvs1) == clean
    assert windows_of(odd_first) == clean


@pytest.mark.parametrize("t_s", [math.nan, math.inf, 1e12, -1.0])
def test_an_oddly_stamped_frame_does_not_become_the_published_time(t_s: float) -> None:
    """The loading-stop watch took the time of frames the pipeline drops: a NaN first frame
    made every published t_s NaN, and one frame at 1e12 s held it there for the rest of a log."""
    config = DaemonConfig()
    session = Session.from_path(config.model_path(), config.pipeline_config())
    ccvs1 = build_id(0xFEF1, 0x00, 6, GLOBAL)
    for t in (t_s, 10.0, t_s, 20.0):
        session.feed(can.Message(timestamp=t, arbitration_id=ccvs1, data=bytes(8)))
    assert session.current().t_s == 20.0
    assert session.stats().events["bad_timestamp"] == 2
