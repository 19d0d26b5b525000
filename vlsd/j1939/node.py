"""A J1939 node as a pure state machine: fed received frames and times, it returns frames to send.

It reads no clock and touches no socket (the daemon does both), so every rule below is testable
frame by frame. Rules, from SAE J1939-81 (network management) and SAE J1939-21 (data link):

- Address claim before anything else: Address Claimed (PGN 60928) from the preferred address to
  global, carrying our 64-bit NAME. The address is ours once CLAIM_WAIT_S (250 ms) pass without a
  contest. A claim for the same address from another NAME is resolved by the NAME: the
  numerically lower one wins. The winner re-sends its claim; the loser, if arbitrary-address
  capable, claims a free address in 128..247 (the self-configurable range), else sends Cannot
  Claim (Address Claimed from the null address 254) and falls silent until a new attempt (below).
- Every Request (PGN 59904) for Address Claimed, global or to our address, is answered with our
  claim; a node that cannot claim answers global ones with Cannot Claim after a pseudo-random
  delay of 0..153 ms, as J1939-81 asks, so that several such nodes do not collide.
- A Request for a group we send is answered (within the 200 ms J1939-21 allows; here at once):
  PDU2 groups are always broadcast, PDU1 groups go back to the requester (or global when the
  request was global). A Request addressed to us for a group we do not send gets a NACK
  (Acknowledgement, PGN 59392, control byte 1), sent to global with the requester's address in
  byte 5 and the requested PGN in bytes 6-8; global requests for such groups are ignored.
- Nothing else: the registered groups (vlsd: CVW, VLSD_STATUS, DM1) at their periods, once the
  address is claimed. A group longer than 8 bytes goes out by BAM (vlsd.j1939.tp), one at a time.

Abuse must not silence the periodic groups, so traffic has three budgets of its own:
- Periodic groups go at their periods and take no tokens: what a Request flood costs is paid by
  the answers alone.
- Answers (requested groups, NACKs, Connection Aborts) share a token bucket (`max_frames_per_s`,
  `burst_frames`) and a queue of at most MAX_QUEUE slots, one per destination slot (a newer
  frame for a slot replaces the older one); each (PGN, requester) is answered at most once per
  `request_interval_s`. What does not fit is dropped and counted (`tx_queue_full`), and an
  answer still queued after ANSWER_MAX_AGE_S is dropped too (`answers_late`): the requester has
  stopped waiting (J1939-21: a requester times out after 1.25 s, T3).
- Address claims: a contest we win is answered with our claim at most once per
  CLAIM_DEFENCE_INTERVAL_S (every higher-NAME claim in between is counted, `claims_deferred`, and
  answered by that one frame). 200 ms is the J1939-21 response time and is shorter than the
  250 ms a contender waits before it takes an uncontested address as its own (J1939-81), so every
  contender still sees our answer in time. A contest does not restart our own 250 ms wait.

J1939-81 says nothing may be sent before a successful claim: the 250 ms wait starts when the
claim frame has gone out. The caller reports a frame the bus refused with `not_sent`; a refused
claim is sent again every CLAIM_RESEND_S until one goes out.

Cannot Claim is not for ever: CLAIM_RETRY_S after it (doubling on each failure up to
CLAIM_RETRY_MAX_S, plus the 0..153 ms pseudo-random delay J1939-81 asks of a node before it
claims after a Cannot Claim) the node forgets the claims it heard and claims its preferred
address again. After spoofed claims stop, it has an address again within CLAIM_RETRY_MAX_S plus
one claim wait.

Transport protocol: the node takes part in no connection-mode session (RTS/CTS). An RTS
addressed to us is answered with a Connection Abort (TP.CM control 255) with reason 1, "already
in one or more connection-managed sessions and cannot support another" (J1939-21, Connection
Abort reasons): we support none, so any RTS is one session too many; the sender stops at once
instead of waiting for its T2 timeout (1.25 s).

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
    PGN_TP_CM,
    build_id,
    is_pdu1,
    parse_id,
)
from vlsd.j1939.name import Name
from vlsd.j1939.tp import (
    ABORT_NO_MORE_SESSIONS,
    CONTROL_RTS,
    MAX_PGN,
    bam_frames,
    connection_abort,
)

CLAIM_WAIT_S = 0.25  # J1939-81: the address is ours 250 ms after an uncontested claim
CANNOT_CLAIM_MAX_DELAY_S = 0.153  # J1939-81: pseudo-random delay before a Cannot Claim answer
ARBITRARY_RANGE = range(128, 248)  # J1939-81 self-configurable addresses 128..247
CLAIM_DEFENCE_INTERVAL_S = 0.2  # at most one answering claim per 200 ms (J1939-21 response time)
CLAIM_RESEND_S = 0.25  # a claim the bus refused is sent again this often
CLAIM_RETRY_S = 2.0  # first new attempt after Cannot Claim; doubles on each failure...
CLAIM_RETRY_MAX_S = 32.0  # ...up to this
ANSWER_MAX_AGE_S = 1.25  # J1939-21 T3: a requester stops waiting for an answer after 1.25 s
BAM_PACKET_GAP_S = 0.05  # J1939-21: 50-200 ms between the packets of a BAM
ACK_CONTROL_NACK = 1
PRIORITY_CLAIM = 6
PRIORITY_ACK = 6
PRIORITY_TP = 7
MAX_QUEUE = 64

IDLE = "idle"
CLAIMING = "claiming"
CLAIMED = "claimed"
CANNOT_CLAIM = "cannot_claim"

COUNTER_NAMES = (
    "sent",
    "periodic_sent",  # periodic group frames (BAM packets included)
    "claims_sent",
    "claims_not_sent",  # claim frames the bus refused: sent again, the address not taken
    "claims_deferred",  # contests won while an answering claim was already due
    "cannot_claims_sent",
    "claim_retries",  # new attempts after Cannot Claim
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
    "tx_queue_full",  # answers dropped: the answer queue was full
    "answers_late",  # answers dropped: queued for longer than ANSWER_MAX_AGE_S
    "tp_rts_aborted",  # RTS addressed to us, answered with a Connection Abort
    "bam_busy",  # a long periodic group skipped: our previous BAM was still going out
    "dropped_silent",  # frames not sent because we cannot claim an address
)


class Tx(NamedTuple):
    can_id: int
    data: bytes


@dataclass(frozen=True)
class NodeConfig:
    name: Name
    preferred_address: int = 128
    max_frames_per_s: float = 20.0  # answers' token bucket rate (periodic groups take none)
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


# Answer slots: ("group", pgn, da), ("nack", requester, pgn), ("abort", requester, pgn).
_Slot = tuple[object, ...]


class Node:
    """One controller application on the bus: claims an address, answers requests, sends the
    groups registered with `add_group` at their periods. Feed it every received frame
    (`on_frame`) and call `poll` at `next_due_s()` at the latest; send what they return, and
    report any frame the bus refused with `not_sent`."""

    def __init__(self, config: NodeConfig) -> None:
        self.config = config
        self.name = config.name.to_int()
        self.arbitrary = bool(config.name.arbitrary_address_capable)
        self.state = IDLE
        self.address: int | None = None
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.others: dict[int, int] = {}  # address -> NAME claimed there by other nodes
        self._groups: dict[int, _Group] = {}
        self._claim_deadline_s = math.inf  # inf while CLAIMING: our claim has not gone out yet
        self._claim_due_s = math.inf  # when our next claim frame goes
        self._claim_last_s = -math.inf  # when our last claim frame went
        self._cannot_claim_due_s = math.inf
        self._retry_s = math.inf  # next attempt after Cannot Claim
        self._failures = 0  # Cannot Claims since the last address we held
        self._queue: dict[_Slot, float] = {}  # answers waiting, insertion-ordered: slot -> since
        self._bam: list[tuple[float, Tx]] = []  # packets of the BAM going out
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
        if self.state == IDLE:
            self._claim(t_s, self.config.preferred_address)
        return self.poll(t_s)

    def on_frame(self, t_s: float, can_id: int, data: bytes) -> list[Tx]:
        """Take one received 29-bit frame; returns frames to send now."""
        pf = (can_id >> 16) & 0xFF
        if pf == PGN_REQUEST >> 8:
            ident = parse_id(can_id)
            self._on_request(t_s, ident.sa, ident.da, data)
        elif pf == PGN_ADDRESS_CLAIMED >> 8:
            self._on_claim(t_s, can_id & 0xFF, data)
        elif pf == PGN_TP_CM >> 8:
            self._on_tp_cm(t_s, can_id, data)
        return self.poll(t_s)

    def not_sent(self, t_s: float, tx: Tx) -> None:
        """The bus refused `tx`. A refused claim is not a claim: the 250 ms wait starts again
        once a claim has gone out (sent again every CLAIM_RESEND_S)."""
        if (tx.can_id >> 16) & 0xFF != PGN_ADDRESS_CLAIMED >> 8 or tx.can_id & 0xFF != (
            self.address
        ):
            return
        self.counters["claims_not_sent"] += 1
        self._claim_due_s = min(self._claim_due_s, t_s + CLAIM_RESEND_S)
        if self.state == CLAIMING:
            self._claim_deadline_s = math.inf

    def poll(self, t_s: float) -> list[Tx]:
        """Run the timers (claims, periods, answers, BAM packets); returns frames to send now."""
        out: list[Tx] = []
        if self.state == CANNOT_CLAIM and t_s >= self._retry_s:
            self.counters["claim_retries"] += 1
            self.others.clear()  # rebuilt from the claims heard from here on
            self._claim(t_s, self.config.preferred_address)
        if t_s >= self._claim_due_s and self.address is not None:
            out.append(self._claim_tx(t_s))
        if t_s >= self._cannot_claim_due_s:
            self._cannot_claim_due_s = math.inf
            self.counters["cannot_claims_sent"] += 1
            out.append(self._claim_frame(NULL_ADDRESS))
        if self.state == CLAIMING and t_s >= self._claim_deadline_s:
            self.state = CLAIMED
            self._failures = 0
            self._claim_deadline_s = math.inf
            for g in self._groups.values():
                g.next_due_s = t_s if g.period_s is not None else math.inf
        if self.state == CLAIMED:
            out += self._periodic(t_s)
        out += self._flush(t_s)
        self.counters["sent"] += len(out)
        return out

    def next_due_s(self) -> float:
        """The latest time `poll` should next be called (inf when nothing is pending)."""
        due = min(self._claim_deadline_s, self._claim_due_s, self._cannot_claim_due_s)
        if self.state == CANNOT_CLAIM:
            due = min(due, self._retry_s)
        if self.state == CLAIMED:
            for g in self._groups.values():
                due = min(due, g.next_due_s)
        if self._bam:
            due = min(due, self._bam[0][0])
        if self._queue and self._tokens_t_s is not None:
            missing = max(0.0, 1.0 - self._tokens)
            due = min(due, self._tokens_t_s + missing / self.config.max_frames_per_s)
        return due

    # -- address claim
    def _claim(self, t_s: float, address: int) -> None:
        self.address = address
        self.state = CLAIMING
        self._claim_deadline_s = math.inf  # set when the claim frame goes out
        self._claim_due_s = t_s
        self._retry_s = math.inf
        # answers queued under another address must not go out under this one
        self._queue = {}
        self._bam = []

    def _claim_tx(self, t_s: float) -> Tx:
        assert self.address is not None
        self._claim_due_s = math.inf
        self._claim_last_s = t_s
        if self.state == CLAIMING and self._claim_deadline_s == math.inf:
            self._claim_deadline_s = t_s + CLAIM_WAIT_S
        self.counters["claims_sent"] += 1
        return self._claim_frame(self.address)

    def _claim_frame(self, sa: int) -> Tx:
        """Address Claimed from `sa` (NULL_ADDRESS: Cannot Claim), carrying our NAME."""
        name_bytes = self.name.to_bytes(8, "little")
        return Tx(build_id(PGN_ADDRESS_CLAIMED, sa, PRIORITY_CLAIM), name_bytes)

    def _defend(self, t_s: float) -> None:
        """Our claim again, at most once per CLAIM_DEFENCE_INTERVAL_S."""
        if self._claim_due_s < math.inf:
            self.counters["claims_deferred"] += 1
            return
        self._claim_due_s = max(t_s, self._claim_last_s + CLAIM_DEFENCE_INTERVAL_S)

    def _cannot_claim(self, t_s: float) -> None:
        self.state = CANNOT_CLAIM
        self.address = None
        self._claim_deadline_s = self._claim_due_s = math.inf
        self.counters["dropped_silent"] += len(self._queue) + len(self._bam)
        self._queue = {}
        self._bam = []
        self._cannot_claim_due_s = t_s
        delay = min(CLAIM_RETRY_MAX_S, CLAIM_RETRY_S * 2.0**self._failures)
        self._failures += 1
        self._retry_s = t_s + delay + self._rng.uniform(0.0, CANNOT_CLAIM_MAX_DELAY_S)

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
            self._defend(t_s)
            return
        self.counters["contests_lost"] += 1
        new = self._free_address() if self.arbitrary else None
        if new is None:
            self._cannot_claim(t_s)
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
                    self._defend(t_s)
            elif self.state == CANNOT_CLAIM and da == GLOBAL and self._rate_ok(t_s, pgn, sa):
                delay = self._rng.uniform(0.0, CANNOT_CLAIM_MAX_DELAY_S)
                self._cannot_claim_due_s = min(self._cannot_claim_due_s, t_s + delay)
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
            self._enqueue(t_s, ("group", pgn, reply_to))
            self.counters["requests_answered"] += 1
        else:
            self._enqueue(t_s, ("nack", sa, pgn))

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

    def _on_tp_cm(self, t_s: float, can_id: int, data: bytes) -> None:
        if self.state != CLAIMED or (can_id >> 8) & 0xFF != self.address:
            return
        if len(data) < 8 or data[0] != CONTROL_RTS:
            return  # CTS, ACK and aborts to us belong to no session of ours
        sa = can_id & 0xFF
        if sa in (NULL_ADDRESS, GLOBAL):
            return
        pgn = data[5] | (data[6] << 8) | (data[7] << 16)
        if pgn > MAX_PGN:
            return  # names no group: no transfer to abort (and an abort could not carry it)
        self.counters["tp_rts_aborted"] += 1
        self._enqueue(t_s, ("abort", sa, pgn))

    # -- transmission
    def _periodic(self, t_s: float) -> list[Tx]:
        out: list[Tx] = []
        while self._bam and self._bam[0][0] <= t_s:
            out.append(self._bam.pop(0)[1])
        for g in self._groups.values():
            if g.period_s is None or t_s < g.next_due_s:
                continue
            g.next_due_s += g.period_s
            if g.next_due_s <= t_s:  # fell behind by a period or more: resync
                g.next_due_s = t_s + g.period_s
            out += self._group_frames(t_s, g, GLOBAL)
        self.counters["periodic_sent"] += len(out)
        return out

    def _group_frames(self, t_s: float, g: _Group, da: int) -> list[Tx]:
        """A group as one frame, or (longer than 8 bytes) its BAM: the announcement now, the
        packets BAM_PACKET_GAP_S apart from `poll`."""
        assert self.address is not None
        if len(g.data) <= 8:
            return [Tx(build_id(g.pgn, self.address, g.priority, da), g.data)]
        if self._bam:
            self.counters["bam_busy"] += 1
            return []
        frames = bam_frames(g.pgn, g.data, self.address, PRIORITY_TP, t_s, BAM_PACKET_GAP_S)
        self._bam = [(t, Tx(can_id, data)) for t, can_id, data in frames[1:]]
        return [Tx(frames[0][1], frames[0][2])]

    def _enqueue(self, t_s: float, slot: _Slot) -> None:
        if slot in self._queue:
            return  # already waiting: it will carry the newest content when it goes
        if len(self._queue) >= MAX_QUEUE:
            self.counters["tx_queue_full"] += 1
            return
        self._queue[slot] = t_s

    def _build(self, t_s: float, slot: _Slot) -> Tx | None:
        assert self.address is not None
        kind = slot[0]
        if kind == "group":
            pgn, da = int(slot[1]), int(slot[2])  # type: ignore[call-overload]
            frames = self._group_frames(t_s, self._groups[pgn], da)
            return frames[0] if frames else None
        requester, pgn = int(slot[1]), int(slot[2])  # type: ignore[call-overload]
        if kind == "abort":
            can_id, data = connection_abort(pgn, ABORT_NO_MORE_SESSIONS, self.address, requester)
            return Tx(can_id, data)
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
        """Answers, as far as the token bucket allows."""
        cfg = self.config
        if self._tokens_t_s is not None and t_s > self._tokens_t_s:
            elapsed = t_s - self._tokens_t_s
            self._tokens = min(
                float(cfg.burst_frames), self._tokens + elapsed * cfg.max_frames_per_s
            )
        if self._tokens_t_s is None or t_s > self._tokens_t_s:
            self._tokens_t_s = t_s
        out: list[Tx] = []
        if self.state != CLAIMED:
            return out
        while self._queue and self._tokens >= 1.0 - 1e-9:  # float error must not stall it
            slot, since = next(iter(self._queue.items()))
            del self._queue[slot]
            if t_s - since > ANSWER_MAX_AGE_S:
                self.counters["answers_late"] += 1
                continue
            tx = self._build(t_s, slot)
            if tx is None:
                continue
            self._tokens -= 1.0
            out.append(tx)
        return out
