"""J1939-21 transport protocol, broadcast announce mode (BAM): reassembly and framing.

A group longer than 8 bytes (EC1, DM1 with several codes) is broadcast as one TP.CM frame
(PGN 0xEC00 to DA 0xFF: control byte 0x20, total size 2 bytes LE, packet count, 0xFF, the PGN
3 bytes LE) followed by that many TP.DT frames (PGN 0xEB00: sequence number 1..n, then 7 payload
bytes, the last packet padded with 0xFF), 50-200 ms apart. A receiver drops the message when more
than T1 = 750 ms pass between packets. Facts from SAE J1939-21 (data link layer: transport protocol)
and "J1939 Transport Protocol", https://embeddedflakes.com/j1939-transport-protocol/

`BamReassembler.feed` sees every frame on the bus, so it rejects non-TP identifiers with one shift
and one comparison. It never raises on bus data: each frame it cannot use is counted under a
named reason in `counters`. It reads no clock; time comes only from the `t_s` passed in.
"""

from __future__ import annotations

from typing import NamedTuple

from vlsd.j1939.ids import GLOBAL, PGN_TP_CM, PGN_TP_DT, build_id, parse_id

CONTROL_BAM = 0x20
CONTROL_RTS = 0x10
CONTROL_ABORT = 0xFF
# Connection-mode control bytes (RTS, CTS, end of message ACK, abort): not reassembled here (the
# node answers an RTS addressed to it with a Connection Abort).
CONTROL_CONNECTION_MODE = frozenset({CONTROL_RTS, 0x11, 0x13, CONTROL_ABORT})
# J1939-21 Connection Abort reason 1: "already in one or more connection-managed sessions and
# cannot support another".
ABORT_NO_MORE_SESSIONS = 1

BYTES_PER_PACKET = 7
MIN_SIZE = 9  # shorter groups travel in one frame
MAX_SIZE = 1785  # 255 packets x 7 bytes
T1_S = 0.75  # J1939-21 T1: the longest gap between the packets of one message
MAX_PGN = 0x3FFFF

# (can_id >> 16) & 0x3FF is DP | PF for any 29-bit id: the TP groups' PGN without the PS byte.
_CM_KEY = PGN_TP_CM >> 8
_DT_KEY = PGN_TP_DT >> 8

COUNTER_NAMES = (
    "bam_started",  # a valid BAM announcement opened a session
    "completed",  # a payload was reassembled and returned
    "short_cm",  # TP.CM with fewer than 8 data bytes
    "bad_control",  # TP.CM with an unknown control byte
    "connection_mode",  # RTS/CTS/ACK/abort, or TP.DT to a specific DA: not ours to reassemble
    "bam_not_global",  # BAM control byte sent to a specific DA
    "bad_size",  # announced size outside MIN_SIZE..max_size
    "bad_count",  # packet count does not match the size
    "bad_pgn",  # announced PGN wider than 18 bits
    "replaced",  # an unfinished session was dropped because its SA announced a new BAM
    "timeout",  # an unfinished session was dropped after more than timeout_s without a packet
    "dt_without_cm",  # TP.DT from an SA with no open session
    "short_dt",  # TP.DT too short to carry the bytes its packet needs
    "bad_sequence",  # sequence number 0 or above the announced count
    "repeated_dt",  # a packet already received in this session
)


class Reassembled(NamedTuple):
    pgn: int
    sa: int
    payload: bytes  # exactly the announced size, padding removed
    t_s: float  # time of the packet that completed it


class _Session:
    __slots__ = ("pgn", "size", "count", "buffer", "seen", "missing", "last_t_s")

    def __init__(self, pgn: int, size: int, count: int, t_s: float) -> None:
        self.pgn = pgn
        self.size = size
        self.count = count
        self.buffer = bytearray(count * BYTES_PER_PACKET)
        self.seen = bytearray(count + 1)  # seen[seq] == 1 once packet seq arrived
        self.missing = count
        self.last_t_s = t_s


class BamReassembler:
    """Reassembles BAM transfers, one open session per source address.

    Missing packets: the session is dropped when more than `timeout_s` pass between its packets
    (noticed on the SA's next TP frame, or by `expire`) or when the SA announces a new BAM.
    Repeated packets are ignored, out-of-order packets buffered by sequence number.
    """

    def __init__(self, timeout_s: float = T1_S, max_size: int = MAX_SIZE) -> None:
        if not timeout_s > 0:
            raise ValueError(f"Expected timeout_s > 0, but got {timeout_s}.")
        if not MIN_SIZE <= max_size <= MAX_SIZE:
            raise ValueError(f"Expected max_size {MIN_SIZE}..{MAX_SIZE}, but got {max_size}.")
        self.timeout_s = timeout_s
        self.max_size = max_size
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._sessions: dict[int, _Session] = {}

    @property
    def open_sessions(self) -> int:
        return len(self._sessions)

    def feed(self, can_id: int, data: bytes, t_s: float) -> Reassembled | None:
        """Take one frame; return the reassembled group when this frame completes one."""
        key = (can_id >> 16) & 0x3FF
        if key == _DT_KEY:
            return self._on_dt(can_id, data, t_s)
        if key == _CM_KEY:
            self._on_cm(can_id, data, t_s)
        return None

    def expire(self, t_s: float) -> int:
        """Drop sessions idle for more than timeout_s at time t_s; return how many."""
        stale = [sa for sa, s in self._sessions.items() if t_s - s.last_t_s > self.timeout_s]
        for sa in stale:
            del self._sessions[sa]
        self.counters["timeout"] += len(stale)
        return len(stale)

    def _on_cm(self, can_id: int, data: bytes, t_s: float) -> None:
        counters = self.counters
        ident = parse_id(can_id)
        if len(data) < 8:
            counters["short_cm"] += 1
            return
        control = data[0]
        if control != CONTROL_BAM:
            if control in CONTROL_CONNECTION_MODE:
                counters["connection_mode"] += 1
            else:
                counters["bad_control"] += 1
            return
        if ident.da != GLOBAL:
            counters["bam_not_global"] += 1
            return
        size = data[1] | (data[2] << 8)
        count = data[3]
        pgn = data[5] | (data[6] << 8) | (data[7] << 16)
        if not MIN_SIZE <= size <= self.max_size:
            counters["bad_size"] += 1
            return
        if count != -(-size // BYTES_PER_PACKET):
            counters["bad_count"] += 1
            return
        if pgn > MAX_PGN:
            counters["bad_pgn"] += 1
            return
        old = self._sessions.get(ident.sa)
        if old is not None:
            if t_s - old.last_t_s > self.timeout_s:
                counters["timeout"] += 1
            else:
                counters["replaced"] += 1
        self._sessions[ident.sa] = _Session(pgn, size, count, t_s)
        counters["bam_started"] += 1

    def _on_dt(self, can_id: int, data: bytes, t_s: float) -> Reassembled | None:
        counters = self.counters
        if (can_id >> 8) & 0xFF != GLOBAL:
            counters["connection_mode"] += 1
            return None
        sa = can_id & 0xFF
        session = self._sessions.get(sa)
        if session is None:
            counters["dt_without_cm"] += 1
            return None
        if t_s - session.last_t_s > self.timeout_s:
            del self._sessions[sa]
            counters["timeout"] += 1
            return None
        if not data:
            counters["short_dt"] += 1
            return None
        seq = data[0]
        if not 1 <= seq <= session.count:
            counters["bad_sequence"] += 1
            return None
        if session.seen[seq]:
            counters["repeated_dt"] += 1
            return None
        start = (seq - 1) * BYTES_PER_PACKET
        # The standard wants 8-byte frames; accept a shorter last packet that still carries
        # every byte the announced size needs.
        if len(data) < 8 and len(data) - 1 < min(BYTES_PER_PACKET, session.size - start):
            counters["short_dt"] += 1
            return None
        chunk = data[1:8]
        session.buffer[start : start + len(chunk)] = chunk
        session.seen[seq] = 1
        session.missing -= 1
        session.last_t_s = t_s
        if session.missing:
            return None
        del self._sessions[sa]
        counters["completed"] += 1
        return Reassembled(session.pgn, sa, bytes(session.buffer[: session.size]), t_s)


def connection_abort(pgn: int, reason: int, sa: int, da: int) -> tuple[int, bytes]:
    """TP.CM Connection Abort (control 255) from `sa` to `da` for a transfer of `pgn`: byte 2
    the reason, bytes 3-5 0xFF, bytes 6-8 the PGN (J1939-21). Priority 7, TP's default."""
    if not 0 <= pgn <= MAX_PGN:
        raise ValueError(f"Expected a PGN 0..0x3FFFF, but got {pgn:#x}.")
    data = bytes(
        (CONTROL_ABORT, reason, 0xFF, 0xFF, 0xFF, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16)
    )
    return build_id(PGN_TP_CM, sa, 7, da), data


def bam_frames(
    pgn: int,
    payload: bytes,
    sa: int,
    priority: int = 7,
    t0_s: float = 0.0,
    gap_s: float = 0.05,
) -> list[tuple[float, int, bytes]]:
    """The TP.CM BAM frame then the TP.DT frames that broadcast `payload` as group `pgn`.

    Returns (t_s, can_id, data) tuples: CM at t0_s, packet k at t0_s + k * gap_s. J1939-21 wants
    50-200 ms between packets; other gaps are allowed here so tests can break the rule.
    """
    size = len(payload)
    if not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"Expected a payload of {MIN_SIZE}..{MAX_SIZE} bytes, but got {size}.")
    if not 0 <= pgn <= MAX_PGN:
        raise ValueError(f"Expected a PGN 0..0x3FFFF, but got {pgn:#x}.")
    if not gap_s >= 0:
        raise ValueError(f"Expected gap_s >= 0, but got {gap_s}.")
    count = -(-size // BYTES_PER_PACKET)
    cm = bytes(
        (CONTROL_BAM, size & 0xFF, size >> 8, count, 0xFF, pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16)
    )
    frames = [(t0_s, build_id(PGN_TP_CM, sa, priority, GLOBAL), cm)]
    dt_id = build_id(PGN_TP_DT, sa, priority, GLOBAL)
    padded = payload + b"\xff" * (count * BYTES_PER_PACKET - size)
    for seq in range(1, count + 1):
        chunk = padded[(seq - 1) * BYTES_PER_PACKET : seq * BYTES_PER_PACKET]
        frames.append((t0_s + seq * gap_s, dt_id, bytes((seq,)) + chunk))
    return frames
