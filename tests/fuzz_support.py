"""The fuzz harness shared by tests/test_fuzz.py and bench/fuzz.py: seeded random and targeted
frames with misbehaving timestamps, pushed through the daemon's whole loop (`Daemon.run`: bus
receive, J1939 node, estimation session, publishing, sending) on a scripted bus whose clock is
the daemon's injected clock, so a million frames take seconds, not the bus time they stand for.

The scripted bus hands every frame to the daemon (as if the kernel's receive filters let
everything through: more than a real bus would). Address claims are the one thing kept in check:
a claim with a lower NAME for our address rightly takes it (J1939-81), so those come only as
`lost_contests` targeted ones, and random claims elsewhere stay off the self-configurable range
that the node moves in; every other claim carries a NAME above ours (a contest we win).
"""

from __future__ import annotations

import math
import random
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import can

from vlsd.config import BusConfig, DaemonConfig
from vlsd.daemon import Daemon
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import (
    GLOBAL,
    PGN_ADDRESS_CLAIMED,
    PGN_REQUEST,
    PGN_TP_CM,
    PGN_TP_DT,
    build_id,
    parse_id,
)
from vlsd.j1939.node import ARBITRARY_RANGE, CLAIMED
from vlsd.pipeline.core import groups_read
from vlsd.publish import PGN_CVW, PGN_VLSD_STATUS
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

# Timestamps a frame may carry besides the bus time: non-finite, negative, absurdly large, and
# jumps back and forth. float("1e400") is inf, as a parser reading "1e400" gives it.
ODD_TIMES = (
    math.nan,
    math.inf,
    -math.inf,
    float("1e400"),
    -1.0,
    0.0,
    5e-324,
    1e12,
    1e300,
    -1e300,
)

# Frame kinds and their weights in the mix.
KINDS = {
    "random_id": 20,
    "our_group": 20,
    "drive": 25,  # a simulated truck's frames, so windows form and the model runs
    "ec1_bam": 8,
    "tp_abuse": 8,
    "request": 8,
    "claim": 4,
    "error_frame": 2,
    "remote_frame": 2,
    "standard_id": 3,
}
ODD_TIME_SHARE = 0.02  # of frames whose timestamp misbehaves
LOST_CONTESTS = 8  # lower-NAME claims for our address, spread over the run (the last at its end)
CLEAN_BLOCK = 8192  # frames per block; every fourth block is a clean drive (windows form)
QUIET_S = 3.0  # after the fuzz: bus time with no frames, in which CVW must still go out
BUS_FRAME_GAP_S = 1.0 / 3800  # mean spacing of frames on the daemon's clock (a full 500 kbit/s)


@dataclass
class FuzzResult:
    seed: int
    frames: int
    frame_exceptions: int
    kinds: Counter[str]
    odd_times: int
    sent_during: Counter[str]  # frames the daemon sent while fuzzed, by what they were
    sent_after: Counter[str]  # ... and in the quiet time after, from its final address
    node_state: str
    node_address: int | None
    largest_containers: list[tuple[str, int]]  # the biggest lists/dicts held, at the end
    windows: int  # windows the pipeline completed (the model ran on each)
    events: dict[str, int] = field(default_factory=dict)


class ScriptedBus(can.BusABC):
    """Frames from an iterator of (clock time, message or None for a quiet wait); the clock
    (`now_s`) is the daemon's. When the script ends it stops the daemon."""

    def __init__(self, script: Iterator[tuple[float, can.Message | None]]) -> None:
        super().__init__(channel="fuzz")
        self.script = script
        self.now_s = 0.0
        self.daemon: Daemon | None = None
        self.sent: Counter[str] = Counter()
        self.sent_from: Counter[tuple[str, int]] = Counter()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        item = next(self.script, None)
        if item is None:
            assert self.daemon is not None
            self.daemon.request_stop()
            return None
        t, msg = item
        self.now_s = max(self.now_s, t)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        ident = parse_id(msg.arbitration_id)
        what = {PGN_CVW: "cvw", PGN_VLSD_STATUS: "status", PGN_ADDRESS_CLAIMED: "claim"}.get(
            ident.pgn, f"pgn_{ident.pgn:#x}"
        )
        self.sent[what] += 1
        self.sent_from[(what, ident.sa)] += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise NotImplementedError  # recv is overridden


class FuzzFrames:
    """The seeded frame mix: `script(n)` yields n frames on a monotonic clock, then QUIET_S of
    nothing."""

    def __init__(self, seed: int, our_name: int, codec: Codec | None = None) -> None:
        self.rng = random.Random(seed)
        self.our_name = our_name
        self.codec = codec or Codec.default()
        self.kinds: Counter[str] = Counter()
        self.odd_times = 0
        self.our_address = 128
        self.t = 0.0  # bus time: the daemon's clock and every sane frame's timestamp
        self._read_pgns = [self.codec.group(g).pgn for g in (*groups_read("wheel"), "VDC2")]
        self._ec1_pgn = self.codec.group("EC1").pgn
        spec = RunSpec(mass_kg=9000.0, seed=seed % 1000)
        drive = ManoeuvreRun(spec, Manoeuvre(70.0, 0.5, 0.9, 1.0, 20.0)).frames()
        self._drive = [(t, i, bytes(d)) for t, i, d in drive]
        self._drive_pos = 0
        self._drive_t0 = 0.0
        self._burst_left = 0
        self._burst_t = 0.0
        self._pending: deque[tuple[int, bytes]] = deque()  # TP.DT frames of an open BAM
        names = list(KINDS)
        self._kind_cycle = self.rng.choices(names, weights=[KINDS[k] for k in names], k=4096)

    # -- names and addresses
    def higher_name(self) -> int:
        return self.rng.randint(self.our_name + 1, 2**64 - 1)

    def lower_name(self) -> int:
        return self.rng.randint(0, self.our_name - 1)

    def claim_sa(self) -> int:
        """A claimant's address: ours or one outside the self-configurable range."""
        rng = self.rng
        if rng.random() < 0.3:
            return self.our_address
        sa = rng.randrange(0, 256)
        return sa if sa not in ARBITRARY_RANGE else rng.randrange(0, 128)

    # -- frames: (can_id, data, extended, error, remote)
    def _random_data(self, n: int | None = None) -> bytes:
        n = self.rng.randint(0, 8) if n is None else n
        return self.rng.randbytes(n)

    def _frame(self, kind: str, t: float) -> tuple[int, bytes]:
        rng = self.rng
        if kind == "random_id":
            return rng.getrandbits(29), self._random_data()
        if kind == "our_group":
            pgn = rng.choice(self._read_pgns)
            sa = rng.choice((0x00, 0x03, 0x0B, 0x31, 0x42, rng.randrange(256)))
            data = self._random_data(8 if rng.random() < 0.8 else None)
            if rng.random() < 0.2:  # "not available" and error codes
                data = bytes(rng.choice((0xFF, 0xFE, 0xFB, b)) for b in data)
            return build_id(pgn, sa, rng.randrange(8)), data
        if kind == "drive":
            if self._drive_pos >= len(self._drive):
                self._drive_pos = 0
                self._drive_t0 = t
            dt, can_id, data = self._drive[self._drive_pos]
            self._drive_pos += 1
            self.t = max(self.t, self._drive_t0 + dt)  # the drive sets the pace of bus time
            if rng.random() < 0.01:  # a flipped bit
                b = bytearray(data)
                if b:
                    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                data = bytes(b)
            return can_id, data
        if kind == "ec1_bam":
            if self._pending and rng.random() < 0.85:
                if rng.random() < 0.2:  # out of order
                    self._pending.rotate(-1)
                if rng.random() < 0.05:  # repeated
                    return self._pending[0]
                return self._pending.popleft()
            return self._announce_ec1()
        if kind == "tp_abuse":
            return self._tp_abuse()
        if kind == "request":
            da = rng.choice((GLOBAL, self.our_address, rng.randrange(256)))
            pgn = rng.choice(
                (PGN_CVW, PGN_VLSD_STATUS, PGN_ADDRESS_CLAIMED, 0xFECA, rng.getrandbits(18))
            )
            data = pgn.to_bytes(3, "little") if rng.random() < 0.8 else self._random_data()
            return build_id(PGN_REQUEST, rng.randrange(256), 6, da), data
        if kind == "claim":
            return self.claim(self.claim_sa(), self.higher_name())
        # error, remote and 11-bit frames: their content never matters
        return rng.getrandbits(11 if kind == "standard_id" else 29), self._random_data()

    def claim(self, sa: int, name: int) -> tuple[int, bytes]:
        return build_id(PGN_ADDRESS_CLAIMED, sa, 6, GLOBAL), name.to_bytes(8, "little")

    def _announce_ec1(self) -> tuple[int, bytes]:
        rng = self.rng
        sa = rng.choice((0x00, 0x00, 0x42, rng.randrange(256)))
        size = rng.choice((39, 40, 9, rng.randint(0, 2000)))
        count = -(-size // 7) if rng.random() < 0.9 else rng.randrange(256)
        pgn = self._ec1_pgn if rng.random() < 0.9 else rng.getrandbits(24)
        cm = bytes((0x20, size & 0xFF, (size >> 8) & 0xFF, count & 0xFF, 0xFF)) + pgn.to_bytes(
            3, "little"
        )
        dt_id = build_id(PGN_TP_DT, sa, 7, GLOBAL)
        self._pending = deque(
            (dt_id, bytes((seq,)) + self._random_data(7)) for seq in range(1, min(count, 40) + 1)
        )
        if rng.random() < 0.1 and self._pending:
            del self._pending[rng.randrange(len(self._pending))]  # a packet lost
        return build_id(PGN_TP_CM, sa, 7, GLOBAL), cm

    def _tp_abuse(self) -> tuple[int, bytes]:
        """RTS, CTS, end-of-message ACK, abort and unknown control bytes, to us or global;
        TP.DT to us, with no session, sequence 0 or beyond the count, short."""
        rng = self.rng
        sa = rng.randrange(256)
        da = rng.choice((self.our_address, GLOBAL, rng.randrange(256)))
        if rng.random() < 0.6:
            control = rng.choice((0x10, 0x11, 0x13, 0xFF, 0x20, rng.randrange(256)))
            size = rng.randint(0, 0xFFFF)
            data = bytes((control, size & 0xFF, size >> 8, rng.randrange(256), rng.randrange(256)))
            data += rng.getrandbits(24).to_bytes(3, "little")
            return build_id(PGN_TP_CM, sa, 7, da), data[: rng.choice((8, 8, 8, rng.randint(0, 8)))]
        seq = rng.choice((0, 1, 255, rng.randrange(256)))
        return build_id(PGN_TP_DT, sa, 7, da), bytes((seq,)) + self._random_data(rng.randint(0, 7))

    def _sane_claim(self, can_id: int, data: bytes) -> tuple[int, bytes]:
        """A random Address Claimed becomes one we win (see the module docstring)."""
        if (can_id >> 16) & 0xFF != PGN_ADDRESS_CLAIMED >> 8 or len(data) < 8:
            return can_id, data
        sa = can_id & 0xFF
        if sa in ARBITRARY_RANGE and sa != self.our_address:
            can_id = (can_id & ~0xFF) | self.rng.randrange(0, 128)
        return can_id, self.higher_name().to_bytes(8, "little") + data[8:]

    def _timestamp(self, t: float) -> float:
        rng = self.rng
        if self._burst_left:  # a clock stuck far off: odd stamps in a row, creeping on
            self._burst_left -= 1
            self.odd_times += 1
            self._burst_t += rng.choice((0.0, 0.001, 0.05))
            return self._burst_t
        if rng.random() >= ODD_TIME_SHARE:
            return t
        if rng.random() < 0.05:
            self._burst_left = rng.randint(1, 50)
            self._burst_t = rng.choice((*ODD_TIMES, t - 50.0, t + 1e5))
        self.odd_times += 1
        r = rng.random()
        if r < 0.6:
            return rng.choice(ODD_TIMES)
        if r < 0.8:
            return t - rng.choice((0.005, 0.02, 1.0, 100.0, rng.uniform(0, 1e4)))  # backwards
        return t + rng.choice((0.5, 5.0, 3600.0, rng.uniform(0, 1e6)))  # forwards

    def script(
        self, n: int, daemon_address: Any = None
    ) -> Iterator[tuple[float, can.Message | None]]:
        """n frames, then QUIET_S of silence. `daemon_address()` tells where the node is now
        (the targeted lost contests aim at it)."""
        rng = self.rng
        contest_every = max(1, n // LOST_CONTESTS)
        cycle = self._kind_cycle
        for k in range(n):
            self.t += rng.expovariate(1.0 / BUS_FRAME_GAP_S)
            clean = (k // CLEAN_BLOCK) % 4 == 3  # one block in four: the drive alone, on time
            if daemon_address is not None:
                address = daemon_address()
                if address is not None:
                    self.our_address = address
            if k % contest_every == contest_every - 1:
                kind = "lost_contest"
                can_id, data = self.claim(self.our_address, self.lower_name())
            else:
                kind = "drive" if clean else rng.choice(cycle)
                can_id, data = self._sane_claim(*self._frame(kind, self.t))
            self.kinds[kind] += 1
            t = self.t
            stamp = t if clean else self._timestamp(t)
            yield (
                t,
                can.Message(
                    timestamp=stamp,
                    arbitration_id=can_id,
                    data=data,
                    is_extended_id=kind != "standard_id",
                    is_error_frame=kind == "error_frame",
                    is_remote_frame=kind == "remote_frame",
                    dlc=len(data),
                    check=False,
                ),
            )
        end = self.t + QUIET_S
        while self.t < end:
            self.t += 0.05
            yield self.t, None


def largest_containers(root: object, limit: int = 8) -> list[tuple[str, int]]:
    """The biggest lists, dicts, deques, sets and bytearrays reachable from `root` through
    vlsd's own objects (attribute paths), largest first: what would grow if memory leaked."""
    sizes: list[tuple[str, int]] = []
    seen: set[int] = set()
    todo: list[tuple[str, object]] = [("daemon", root)]
    containers = (list, dict, deque, set, frozenset, bytearray, tuple)
    while todo:
        path, obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, containers):
            sizes.append((path, len(obj)))
            items = obj.items() if isinstance(obj, dict) else enumerate(obj)  # type: ignore[arg-type]
            for key, value in list(items)[:64]:
                todo.append((f"{path}[{key!r}]", value))
            continue
        if not type(obj).__module__.startswith("vlsd"):
            continue
        attrs: dict[str, object] = dict(getattr(obj, "__dict__", {}))
        for slot in getattr(type(obj), "__slots__", ()):
            if hasattr(obj, slot):
                attrs[slot] = getattr(obj, slot)
        for name, value in attrs.items():
            todo.append((f"{path}.{name}", value))
    sizes.sort(key=lambda kv: -kv[1])
    return sizes[:limit]


def run_fuzz(seed: int, frames: int, config: DaemonConfig | None = None) -> FuzzResult:
    """Push `frames` fuzz frames through a daemon (the packaged model, no state file) and
    report what happened."""
    cfg = config or DaemonConfig(bus=BusConfig("virtual", "fuzz"), state_file=None)
    gen = FuzzFrames(seed, cfg.j1939.full_name.to_int())
    bus = ScriptedBus(iter(()))
    daemon = Daemon(cfg, bus=bus, clock=lambda: bus.now_s)
    bus.daemon = daemon

    def address() -> int | None:
        return daemon.node.address if daemon.node is not None else None

    script = gen.script(frames, address)
    during: Counter[str] = Counter()
    quiet_from: list[float] = []

    def watched() -> Iterator[tuple[float, can.Message | None]]:
        for t, msg in script:
            if msg is None and not quiet_from:
                quiet_from.append(t)
                during.update(bus.sent)
                bus.sent_from.clear()
            yield t, msg

    bus.script = watched()
    try:
        code = daemon.run()
    except BaseException as exc:
        exc.add_note(f"fuzz seed {seed}, {frames} frames")
        raise
    finally:
        bus.shutdown()
    assert code == 0, f"seed {seed}: the daemon exited {code}"
    node = daemon.node
    assert node is not None and daemon.session is not None
    after = Counter({what: n for (what, sa), n in bus.sent_from.items() if sa == node.address})
    events = dict(daemon.session.stats().events)
    return FuzzResult(
        seed=seed,
        frames=daemon.stats.frames,
        frame_exceptions=daemon.stats.frame_exceptions,
        kinds=gen.kinds,
        odd_times=gen.odd_times,
        sent_during=during,
        sent_after=after,
        node_state=node.state,
        node_address=node.address,
        largest_containers=largest_containers(daemon),
        windows=daemon.session.stats().windows,
        events=events,
    )


__all__ = ["CLAIMED", "FuzzFrames", "FuzzResult", "ScriptedBus", "largest_containers", "run_fuzz"]
