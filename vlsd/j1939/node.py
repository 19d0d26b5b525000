"""A J1939 node as a pure state machine: fed received frames and times, it returns frames to send.

It reads no clock and touches no socket (the daemon does both), so every rule below is testable
frame by frame. Rules, from SAE J1939-81 (network management) and SAE J1939-21 (data link):

- Address claim before anything else: Address Claimed (PGN 60928) from the preferred address to
  global, carrying our 64-bit NAME. The address is ours once CLAIM_WAIT_S (250 ms) pass without a
  contest. A claim for the same address from another NAME is resolved by the NAME: the
  numerically lower one wins. The winner re-sends its claim; the loser, if arbitrary-address
  capable, claims a free address in 128..247 (the self-configurable range), else sends Cannot
  Claim (Address Claimed from the null address 254) and falls silent.
- Every Request (PGN 59904) for Address Claimed, global or to our address, is answered with our
  claim; a node that cannot claim answers global ones with Cannot Claim after a pseudo-random
  delay of 0..153 ms, as J1939-81 asks, so that several such nodes do not collide.
- A Request for a group we send is answered (within the 200 ms J1939-21 allows; here at once):
  PDU2 groups are always broadcast, PDU1 groups go back to the requester (or global when the
  request was global). A Request addressed to us for a group we do not send gets a NACK
  (Acknowledgement, PGN 59392, control byte 1), sent to global with the requester's address in
  byte 5 and the requested PGN in bytes 6-8; global requests for such groups are ignored.
- Nothing else: the registered groups (vlsd: CVW, VLSD_STATUS) at their periods, once the address is
  claimed. Transmission is bounded by a token bucket over all frames and by answering each
  (PGN, requester) at most once per `request_interval_s`; frames that must wait are queued, one
  per destination slot (a newer frame for the same slot replaces the older one).

The node is generic: what the groups carry is the caller's (vlsd's payloads: vlsd.publish).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import NamedTuple

from vlsd.j1939.ids import (
    GLOBAL,
    NULL_ADDRESS,
    PGN_ACK,
    PGN_ADDRESS_CLAIMED,
    PGN_REQUEST,
    build_id,
    is_pdu1,
    parse_id,
)
from vlsd.j1939.name import Name

CLAIM_WAIT_S = 0.25  # J1939-81: the address is ours 250 ms after an uncontested claim
CANNOT_CLAIM_MAX_DELAY_S = 0.153  # J1939-81: pseudo-random delay before a Cannot Claim answer
ARBITRARY_RANGE = range(128, 248)  # J1939-81 self-configurable addresses 128..247
ACK_CONTROL_NACK = 1
PRIORITY_CLAIM = 6
PRIORITY_ACK = 6
MAX_QUEUE = 64

IDLE = "idle"
CLAIMING = "claiming"
CLAIMED = "claimed"
CANNOT_CLAIM = "cannot_claim"

COUNTER_NAMES = (
    "sent",
    "claims_sent",
    "cannot_claims_sent",
    "contests_won",
    "contests_lost",
    "requests",
    "requests_answered",
    "nacks_sent",
    "requests_ignored",  # global request for a group we do not send, or to another address
    "requests_before_claim",  # a request for a group while our address is not (yet) ours
    "requests_rate_limited",
    "short_requests",
    "short_claims",
    "own_name_seen",  # a claim carrying our NAME: our own echo, or a clone on the bus
    "tx_queue_full",
    "dropped_silent",  # frames not sent because we cannot claim an address
)


class Tx(NamedTuple):
    can_id: int
    data: bytes


@dataclass(frozen=True)
class NodeConfig:
    name: Name
    preferred_address: int = 128
    max_frames_per_s: float = 20.0  # token bucket rate, all frames together
    burst_frames: int = 5  # token bucket depth
    request_interval_s: float = 0.1  # one answer per (PGN, requester) per this interval

    def __post_init__(self) -> None:
        if not 0 <= self.preferred_address <= 253:
            raise ValueError(
                f"Expected a preferred address 0..253, but got {self.preferred_address}."
            )
        if not 0 < self.max_frames_per_s <= 1000:
            raise ValueError(
                f"Expected max_frames_per_s in (0, 1000], but got {self.max_frames_per_s}."
            )
        if not 1 <= self.burst_frames <= 100:
            raise ValueError(f"Expected burst_frames 1..100, but got {self.burst_frames}.")
        if not 0 <= self.request_interval_s <= 10:
            raise ValueError(
                f"Expected request_interval_s in [0, 10], but got {self.request_interval_s}."
            )


class _Group:
    __slots__ = ("pgn", "priority", "period_s", "data", "next_due_s")

    def __init__(self, pgn: int, priority: int, period_s: float | None, data: bytes) -> None:
        self.pgn = pgn
        self.priority = priority
        self.period_s = period_s
        self.data = data
        self.next_due_s = math.inf


# Queue slots: ("claim",), ("cannot_claim",), ("group", pgn, da), ("nack", requester, pgn).
_Slot = tuple[object, ...]


class Node:
    """One controller application on the bus: claims an address, answers requests, sends the
    groups registered with `add_group` at their periods. Feed it every received frame
    (`on_frame`) and call `poll` at `next_due_s()` at the latest; send what they return."""

    def __init__(self, config: NodeConfig) -> None:
        self.config = config
        self.name = config.name.to_int()
        self.arbitrary = bool(config.name.arbitrary_address_capable)
        self.state = IDLE
        self.address: int | None = None
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.others: dict[int, int] = {}  # address -> NAME claimed there by other nodes
        self._groups: dict[int, _Group] = {}
        self._claim_deadline_s = math.inf
        self._queue: dict[_Slot, None] = {}  # insertion-ordered set of slots
        self._delayed: list[tuple[float, _Slot]] = []
        self._answered: dict[tuple[int, int], float] = {}
        self._tokens = float(config.burst_frames)
        self._tokens_t_s: float | None = None
        self._rng = random.Random(self.name)

    # -- what we send
    def add_group(
        self, pgn: int, data: bytes, priority: int = 6, period_s: float | None = None
    ) -> None:
        """Register a group we send: answered on request, and broadcast every `period_s`."""
        if period_s is not None and not period_s > 0:
            raise ValueError(f"Expected a period > 0 s, but got {period_s}.")
        if not 0 <= priority <= 7:
            raise ValueError(f"Expected priority 0..7, but got {priority}.")
        self._groups[pgn] = _Group(pgn, priority, period_s, bytes(data))

    def set_data(self, pgn: int, data: bytes) -> None:
        """New content for a registered group (sent at its next period or request)."""
        self._groups[pgn].data = bytes(data)

    def group_due_s(self, pgn: int) -> float:
        """When group `pgn`'s next periodic frame is due (inf while the address is not ours)."""
        return self._groups[pgn].next_due_s if self.state == CLAIMED else math.inf

    @property
    def claimed(self) -> bool:
        return self.state == CLAIMED

    # -- inputs
    def start(self, t_s: float) -> list[Tx]:
        """Begin: claim the preferred address. Nothing is sent before this."""
        if self.state != IDLE:
            return self._flush(t_s)
        self._claim(t_s, self.config.preferred_address)
        return self._flush(t_s)

    def on_frame(self, t_s: float, can_id: int, data: bytes) -> list[Tx]:
        """Take one received 29-bit frame; returns frames to send now."""
        pf = (can_id >> 16) & 0xFF
        if pf == PGN_REQUEST >> 8 or pf == PGN_ADDRESS_CLAIMED >> 8:
            ident = parse_id(can_id)
            if ident.pgn == PGN_REQUEST:
                self._on_request(t_s, ident.sa, ident.da, data)
            elif ident.pgn == PGN_ADDRESS_CLAIMED:
                self._on_claim(t_s, ident.sa, data)
        return self.poll(t_s)

    def poll(self, t_s: float) -> list[Tx]:
        """Run the timers (claim wait, periods, delayed answers); returns frames to send now."""
        if self.state == CLAIMING and t_s >= self._claim_deadline_s:
            self.state = CLAIMED
            self._claim_deadline_s = math.inf
            for g in self._groups.values():
                g.next_due_s = t_s if g.period_s is not None else math.inf
        if self.state == CLAIMED:
            for g in self._groups.values():
                if t_s >= g.next_due_s and g.period_s is not None:
                    self._enqueue(("group", g.pgn, GLOBAL))
                    g.next_due_s += g.period_s
                    if g.next_due_s <= t_s:  # fell behind by a period or more: resync
                        g.next_due_s = t_s + g.period_s
        if self._delayed:
            due = [d for d in self._delayed if d[0] <= t_s]
            if due:
                self._delayed = [d for d in self._delayed if d[0] > t_s]
                for _, slot in due:
                    self._enqueue(slot)
        return self._flush(t_s)

    def next_due_s(self) -> float:
        """The latest time `poll` should next be called (inf when nothing is pending)."""
        due = self._claim_deadline_s
        if self.state == CLAIMED:
            for g in self._groups.values():
                due = min(due, g.next_due_s)
        for t, _ in self._delayed:
            due = min(due, t)
        if self._queue and self._tokens_t_s is not None:
            missing = max(0.0, 1.0 - self._tokens)
            due = min(due, self._tokens_t_s + missing / self.config.max_frames_per_s)
        return due

    # -- address claim
    def _claim(self, t_s: float, address: int) -> None:
        self.address = address
        self.state = CLAIMING
        self._claim_deadline_s = t_s + CLAIM_WAIT_S
        # frames queued under another address must not go out under this one
        self._queue = {s: None for s in self._queue if s == ("claim",)}
        self._enqueue(("claim",), front=True)

    def _cannot_claim(self) -> None:
        self.state = CANNOT_CLAIM
        self.address = None
        self._claim_deadline_s = math.inf
        self.counters["dropped_silent"] += len(self._queue)
        self._queue = {}
        self._delayed = []
        self._enqueue(("cannot_claim",), front=True)

    def _free_address(self) -> int | None:
        for address in ARBITRARY_RANGE:
            if address not in self.others:
                return address
        return None

    def _on_claim(self, t_s: float, sa: int, data: bytes) -> None:
        if len(data) < 8:
            self.counters["short_claims"] += 1
            return
        other = int.from_bytes(data[:8], "little")
        if other == self.name:
            self.counters["own_name_seen"] += 1
            return
        for address, name in list(self.others.items()):
            if name == other:
                del self.others[address]
        if sa in (NULL_ADDRESS, GLOBAL):
            return  # another node's Cannot Claim: it holds no address
        self.others[sa] = other
        if self.state not in (CLAIMING, CLAIMED) or sa != self.address:
            return
        if other > self.name:  # our NAME is lower: we keep the address and say so again
            self.counters["contests_won"] += 1
            self._enqueue(("claim",), front=True)
            if self.state == CLAIMING:
                self._claim_deadline_s = t_s + CLAIM_WAIT_S
            return
        self.counters["contests_lost"] += 1
        new = self._free_address() if self.arbitrary else None
        if new is None:
            self._cannot_claim()
        else:
            self._claim(t_s, new)

    # -- requests
    def _on_request(self, t_s: float, sa: int, da: int, data: bytes) -> None:
        self.counters["requests"] += 1
        if len(data) < 3:
            self.counters["short_requests"] += 1
            return
        pgn = data[0] | (data[1] << 8) | (data[2] << 16)
        to_us = self.address is not None and da == self.address
        if da != GLOBAL and not to_us:
            self.counters["requests_ignored"] += 1
            return
        if pgn == PGN_ADDRESS_CLAIMED:
            if self.state in (CLAIMING, CLAIMED):
                if self._rate_ok(t_s, pgn, sa):
                    self._enqueue(("claim",), front=True)
            elif self.state == CANNOT_CLAIM and da == GLOBAL and self._rate_ok(t_s, pgn, sa):
                delay = self._rng.uniform(0.0, CANNOT_CLAIM_MAX_DELAY_S)
                self._delayed.append((t_s + delay, ("cannot_claim",)))
            return
        group = self._groups.get(pgn)
        if group is None and not to_us:
            self.counters["requests_ignored"] += 1
            return
        if self.state != CLAIMED:
            self.counters["requests_before_claim"] += 1
            return
        if not self._rate_ok(t_s, pgn, sa):
            return
        if group is not None:
            reply_to = sa if to_us and is_pdu1(pgn) and sa != NULL_ADDRESS else GLOBAL
            self._enqueue(("group", pgn, reply_to))
            self.counters["requests_answered"] += 1
        else:
            self._enqueue(("nack", sa, pgn))

    def _rate_ok(self, t_s: float, pgn: int, requester: int) -> bool:
        key = (pgn, requester)
        last = self._answered.get(key)
        if last is not None and t_s - last < self.config.request_interval_s:
            self.counters["requests_rate_limited"] += 1
            return False
        if len(self._answered) > 256:  # forget old requesters
            horizon = t_s - self.config.request_interval_s
            self._answered = {k: v for k, v in self._answered.items() if v >= horizon}
        self._answered[key] = t_s
        return True

    # -- transmission
    def _enqueue(self, slot: _Slot, front: bool = False) -> None:
        if slot in self._queue:
            return  # already waiting: it will carry the newest content when it goes
        if len(self._queue) >= MAX_QUEUE and not front:
            self.counters["tx_queue_full"] += 1
            return
        if front:
            self._queue = {slot: None, **self._queue}
        else:
            self._queue[slot] = None

    def _build(self, slot: _Slot) -> Tx | None:
        kind = slot[0]
        name_bytes = self.name.to_bytes(8, "little")
        if kind == "cannot_claim":
            self.counters["cannot_claims_sent"] += 1
            return Tx(build_id(PGN_ADDRESS_CLAIMED, NULL_ADDRESS, PRIORITY_CLAIM), name_bytes)
        if self.address is None or self.state == CANNOT_CLAIM:
            self.counters["dropped_silent"] += 1
            return None
        if kind == "claim":
            self.counters["claims_sent"] += 1
            return Tx(build_id(PGN_ADDRESS_CLAIMED, self.address, PRIORITY_CLAIM), name_bytes)
        if self.state != CLAIMED:
            return None
        if kind == "group":
            pgn, da = int(slot[1]), int(slot[2])  # type: ignore[call-overload]
            g = self._groups[pgn]
            return Tx(build_id(pgn, self.address, g.priority, da), g.data)
        requester, pgn = int(slot[1]), int(slot[2])  # type: ignore[call-overload]
        self.counters["nacks_sent"] += 1
        data = bytes(
            (
                ACK_CONTROL_NACK,
                0xFF,
                0xFF,
                0xFF,
                requester,
                pgn & 0xFF,
                (pgn >> 8) & 0xFF,
                pgn >> 16,
            )
        )
        return Tx(build_id(PGN_ACK, self.address, PRIORITY_ACK, GLOBAL), data)

    def _flush(self, t_s: float) -> list[Tx]:
        cfg = self.config
        if self._tokens_t_s is not None and t_s > self._tokens_t_s:
            elapsed = t_s - self._tokens_t_s
            self._tokens = min(
                float(cfg.burst_frames), self._tokens + elapsed * cfg.max_frames_per_s
            )
        if self._tokens_t_s is None or t_s > self._tokens_t_s:
            self._tokens_t_s = t_s
        out: list[Tx] = []
        while self._queue and self._tokens >= 1.0:
            slot = next(iter(self._queue))
            del self._queue[slot]
            tx = self._build(slot)
            if tx is None:
                continue
            self._tokens -= 1.0
            out.append(tx)
        self.counters["sent"] += len(out)
        return out
