"""What vlsd puts on the bus: a published estimate and the session's statistics as CVW and
VLSD_STATUS payloads (layouts and PGNs from the DBC, through the codec).

The codes of VlsdMainRejection are derived here, once, from the reasons where they are defined:
1-8 the gate's per-sample reasons (vlsd.pipeline.core.REASONS, in order; "stale:x" and
"invalid:x" by their prefix), 9-12 the activation rule's per-window reasons
(vlsd.aggregate.ACTIVATION_REASONS, in order, prefixed "window_"). VlsdState is the index of the
aggregate's state in vlsd.aggregate.STATES.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING

from vlsd.aggregate import ACTIVATION_REASONS, STATES, Published
from vlsd.j1939.codec import Codec
from vlsd.pipeline.core import REASONS

if TYPE_CHECKING:  # the session uses this module's tables, not the other way round
    from vlsd.session import SessionStats

PGN_CVW = Codec.default().group("CVW").pgn  # Combination Vehicle Weight, 65136
PGN_VLSD_STATUS = Codec.default().group("VLSD_STATUS").pgn  # ours, Proprietary B
PGN_VLSD_SOURCES = Codec.default().group("VLSD_SOURCES").pgn  # ours, Proprietary B: who sends what

STATE_CODES: Mapping[str, int] = {state: code for code, state in enumerate(STATES)}

WINDOW_PREFIX = "window_"
REJECTION_CODES: Mapping[str, int] = {
    "": 0,  # samples were evaluated and none was rejected
    **{reason: 1 + k for k, reason in enumerate(REASONS)},
    **{WINDOW_PREFIX + reason: 1 + len(REASONS) + k for k, reason in enumerate(ACTIVATION_REASONS)},
}
# a reason missing from the table: today the "implausible:*" ones and a window on a grade (14
# and 15 are the 4-bit field's error and not-available codes, J1939-71; the frame has no spare
# bit for a wider field)
REJECTION_OTHER = 13
REJECTION_NOT_AVAILABLE = 15  # no sample evaluated since the last status frame
assert max(REJECTION_CODES.values()) < REJECTION_OTHER, "VlsdMainRejection is 4 bits"


def rejection_code(reason: str) -> int:
    """The VlsdMainRejection code of one reason (e.g. "stale:speed_mps" -> 1)."""
    return REJECTION_CODES.get(reason.split(":", 1)[0], REJECTION_OTHER)


def main_rejection(rejected: Mapping[str, int], accepted_samples: int) -> int:
    """The code of the most frequent reason among `rejected` (sample counts since the last
    status frame; a rejected window counts as the samples it adds, its hop); 0 when samples
    were accepted and none rejected, 15 when nothing was evaluated."""
    by_code: dict[int, int] = {}
    for reason, count in rejected.items():
        if count > 0:
            code = rejection_code(reason)
            by_code[code] = by_code.get(code, 0) + count
    if not by_code:
        return 0 if accepted_samples > 0 else REJECTION_NOT_AVAILABLE
    return max(sorted(by_code), key=lambda c: by_code[c])


def combined_rejections(
    gate: Mapping[str, int], windows: Mapping[str, int], hop_len: int
) -> Counter[str]:
    """Gate rejections (samples) and activation rejections (windows) in one unit: a rejected
    window counts as the `hop_len` samples it adds. Activation reasons get the "window_" prefix
    of REJECTION_CODES."""
    out: Counter[str] = Counter(gate)
    for reason, n in windows.items():
        out[WINDOW_PREFIX + reason] += n * hop_len
    return out


def rejection_between(before: SessionStats | None, now: SessionStats) -> int:
    """The main rejection code over what the session evaluated between two snapshots
    (`before` None: since the start)."""
    gate = Counter(now.rejections)
    windows = Counter(now.activation_rejections)
    accepted = now.samples_accepted
    if before is not None:
        gate -= Counter(before.rejections)
        windows -= Counter(before.activation_rejections)
        accepted -= before.samples_accepted
    return main_rejection(combined_rejections(gate, windows, now.hop_len), accepted)


def cvw_payload(
    mass_kg: float | None, codec: Codec | None = None, *, semitrailer: bool = False
) -> bytes:
    """CVW: SPN 1760 (gross combination vehicle weight) carries the estimate, the mass of all
    that the engine accelerates; None sends "not available" (0xFFFF).

    SPN 1585 (powered vehicle weight) carries the same on a rigid truck, where the powered
    vehicle is the whole combination. On a tractor-semitrailer (`semitrailer=True`) the
    powered vehicle's weight is the tractor's curb mass plus the semitrailer's load on the
    fifth wheel, which the driveline cannot tell from the load on the trailer's own axles:
    SPN 1585 is sent as "not available" rather than as a guess."""
    codec = codec or Codec.default()
    powered = None if semitrailer else mass_kg
    return codec.encode(
        "CVW", {"powered_vehicle_weight_kg": powered, "gross_combination_weight_kg": mass_kg}
    )


def status_payload(
    state: str,
    rejection: int,
    spread_kg: float | None,
    windows_used: int,
    last_window_mass_kg: float | None,
    codec: Codec | None = None,
    other_mass_diff_pct: float | None = None,
) -> bytes:
    """VLSD_STATUS as laid out in the DBC (`other_mass_diff_pct`: our mass against another
    node's, vlsd.diagnostics; None sends "not available")."""
    if state not in STATE_CODES:
        raise ValueError(f"Expected a state in {', '.join(STATE_CODES)}, but got {state!r}.")
    if not 0 <= rejection <= 15:
        raise ValueError(f"Expected a rejection code 0..15, but got {rejection}.")
    codec = codec or Codec.default()
    return codec.encode(
        "VLSD_STATUS",
        {
            "state": float(STATE_CODES[state]),
            # 14 and 15 are the 4-bit field's error / not-available codes: sent as all ones
            "main_rejection": float(rejection) if rejection <= REJECTION_OTHER else None,
            "spread_kg": spread_kg,
            "windows_used": float(windows_used),
            "last_window_mass_kg": last_window_mass_kg,
            "other_mass_diff_pct": other_mass_diff_pct,
        },
    )


def published_status(
    p: Published,
    rejection: int,
    codec: Codec | None = None,
    other_mass_diff_pct: float | None = None,
) -> bytes:
    """VLSD_STATUS for a published estimate and a main rejection code."""
    return status_payload(
        p.state,
        rejection,
        p.spread_kg,
        p.windows_used,
        p.last_window_mass_kg,
        codec,
        other_mass_diff_pct,
    )


def sources_payload(stats: SessionStats, codec: Codec | None = None) -> bytes:
    """VLSD_SOURCES: the source address each input signal is read from (the one it is locked
    to), and the reference torque's EC1 sender; "not available" (0xFF) where none yet."""
    codec = codec or Codec.default()
    group = codec.group("VLSD_SOURCES")
    values: dict[str, float | None] = {}
    for name in (f.feature for f in group.fields):
        if name == "reference_torque":
            sa = stats.reference_torque_sa
        else:
            report = stats.signals.get(name)
            sa = report.source if report is not None else None
        values[name] = None if sa is None else float(sa)
    return codec.encode("VLSD_SOURCES", values)


__all__ = [
    "PGN_CVW",
    "PGN_VLSD_SOURCES",
    "PGN_VLSD_STATUS",
    "REJECTION_CODES",
    "REJECTION_NOT_AVAILABLE",
    "REJECTION_OTHER",
    "STATE_CODES",
    "combined_rejections",
    "cvw_payload",
    "main_rejection",
    "published_status",
    "rejection_between",
    "rejection_code",
    "sources_payload",
    "status_payload",
]
