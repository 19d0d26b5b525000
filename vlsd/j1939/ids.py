"""29-bit J1939 identifiers: priority | EDP | DP | PF | PS | SA (J1939-21)."""

from __future__ import annotations

from typing import NamedTuple

GLOBAL = 0xFF  # destination "all nodes"
NULL_ADDRESS = 0xFE  # source address of a node that cannot claim

# PDU1 groups handled in code (their PS byte is a destination, not part of the PGN).
PGN_ACK = 0xE800
PGN_REQUEST = 0xEA00
PGN_TP_DT = 0xEB00
PGN_TP_CM = 0xEC00
PGN_ADDRESS_CLAIMED = 0xEE00
PGN_DM1 = 0xFECA


def is_pdu1(pgn: int) -> bool:
    """PDU1 (PF < 240): the PS byte is a destination address, not part of the PGN (J1939-21)."""
    return ((pgn >> 8) & 0xFF) < 240


class J1939Id(NamedTuple):
    priority: int
    pgn: int
    sa: int
    da: int  # GLOBAL for PDU2 groups


def parse_id(can_id: int) -> J1939Id:
    """Split a 29-bit identifier into priority, PGN, source and destination address."""
    sa = can_id & 0xFF
    ps = (can_id >> 8) & 0xFF
    pf = (can_id >> 16) & 0xFF
    dp_edp = (can_id >> 24) & 0x03
    priority = (can_id >> 26) & 0x07
    if is_pdu1(pf << 8):
        return J1939Id(priority, (dp_edp << 16) | (pf << 8), sa, ps)
    return J1939Id(priority, (dp_edp << 16) | (pf << 8) | ps, sa, GLOBAL)


def build_id(pgn: int, sa: int, priority: int = 6, da: int = GLOBAL) -> int:
    """The 29-bit identifier of `pgn` sent by `sa` (to `da` for PDU1 groups)."""
    if not 0 <= priority <= 7:
        raise ValueError(f"Expected priority 0..7, but got {priority}.")
    if not 0 <= sa <= 0xFF or not 0 <= da <= 0xFF:
        raise ValueError(f"Expected addresses 0..255, but got sa={sa}, da={da}.")
    if is_pdu1(pgn):
        pgn = (pgn & 0x3FF00) | da
    return (priority << 26) | ((pgn & 0x3FFFF) << 8) | sa
