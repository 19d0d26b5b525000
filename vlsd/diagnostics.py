"""vlsd's own diagnostics: the active trouble codes it broadcasts in DM1, and the comparison
with a mass another node publishes.

DM1 (Active Diagnostic Trouble Codes, PGN 65226, every 1 s; SAE J1939-73): byte 1 the lamp
status (2 bits each, from the top: malfunction indicator, red stop, amber warning, protect;
00 off, 01 on), byte 2 the lamp flash codes (all 1s: no flashing), then 4 bytes per trouble code:
the SPN's low 16 bits (little-endian), its top 3 bits in bits 8-6 of the third byte with the FMI
(failure mode identifier) in bits 5-1, and the occurrence count in bits 7-1 of the fourth (bit 8,
the SPN conversion method, 0). With no active code DM1 still goes out, carrying SPN 0, FMI 0,
count 0 and the lamps off (J1939-73). More than one code makes DM1 longer than 8 bytes: the node
broadcasts it by BAM.

The codes vlsd sets:

- An input the gate needs: its own SPN (84 wheel-based speed, 190 engine speed, 513 actual
  torque, 91 pedal, 597 brake switch, 523 current gear; the acceleration's: 1810 VDC2, 5348
  ACCS, 84 from wheel speed; 544 reference torque) with FMI 9, abnormal update rate, when the
  gate refused samples in the last second because it was not received in time (`stale:`, or no
  reference torque), or FMI 19, received network data in error, when every sender sent it "not
  available" or in error (`invalid:`). With no truck data at all in the last second, every
  input is reported with FMI 9.
- 520192 FMI 31 (condition exists): a frame raised in the estimator in the last second.
- 520193 FMI 31: the state file could not be read (set aside) or saved; cleared by a good save.
- 520194 FMI 31: the address was lost (Cannot Claim). DM1 cannot go out without an address, so
  the code is sent for ADDRESS_LOST_HOLD_S once an address is ours again.
- 520195 FMI 31: the kernel dropped received frames (receive queue full) in the last
  DROPS_HOLD_S.
- 520196 FMI 2 (data erratic, intermittent or incorrect): another node's published mass differs
  from ours by more than the tolerance.

520192-524287 is the range J1939-71 leaves for proprietary SPNs. The amber warning lamp is on
while one of vlsd's own faults (520192-520196) is active; missing inputs are other nodes'
trouble and leave the lamps off. The occurrence count of a code counts its changes from
inactive to active (at most 126, J1939-73).

Another node's mass: a load sensor's CVW (PGN 65136, SPN 1760 gross combination weight, else
SPN 1585) or VW (PGN 65258: one axle per frame, axle location and axle weight; the axles of one
sender add up). Only ever compared, never taken for our own estimate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

SPN_ESTIMATOR_FAULT = 520192
SPN_STATE_FILE = 520193
SPN_ADDRESS_LOST = 520194
SPN_RX_DROPS = 520195
SPN_MASS_DISAGREES = 520196
OWN_SPNS = range(520192, 520197)
FMI_ERRATIC = 2
FMI_ABNORMAL_UPDATE_RATE = 9
FMI_NETWORK_DATA_IN_ERROR = 19
FMI_CONDITION_EXISTS = 31
MAX_OCCURRENCES = 126  # J1939-73: 7 bits, 127 "not available"

ADDRESS_LOST_HOLD_S = 60.0
DROPS_HOLD_S = 10.0
OTHER_MASS_STALE_S = 30.0  # CVW on request or every 10 s (FMS): three periods
DM1_PERIOD_S = 1.0  # J1939-73

# Our signal names (vlsd.pipeline) -> the SPN they come from (J1939-71).
INPUT_SPNS: Mapping[str, int] = {
    "speed_mps": 84,
    "engine_speed_rpm": 190,
    "actual_torque_pct": 513,
    "pedal_pct": 91,
    "brake_switch": 597,
    "current_gear": 523,
}
ACCEL_SPNS: Mapping[str, int] = {"vdc2": 1810, "accs": 5348, "wheel": 84}
SPN_REFERENCE_TORQUE = 544


@dataclass(frozen=True)
class Dtc:
    spn: int
    fmi: int
    occurrences: int = 1

    def to_bytes(self) -> bytes:
        if not 0 <= self.spn < 1 << 19 or not 0 <= self.fmi < 32:
            raise ValueError(f"Expected SPN < 2**19 and FMI < 32, but got {self.spn}/{self.fmi}.")
        oc = min(max(self.occurrences, 0), MAX_OCCURRENCES)
        return bytes(
            (self.spn & 0xFF, (self.spn >> 8) & 0xFF, ((self.spn >> 16) << 5) | self.fmi, oc)
        )


def dm1_payload(dtcs: list[Dtc], amber: bool = False) -> bytes:
    """DM1 for these active codes (none: the J1939-73 "no active DTC" form, 8 bytes)."""
    lamps = bytes((0x04 if amber else 0x00, 0xFF))
    if not dtcs:
        return lamps + bytes(4) + b"\xff\xff"
    body = lamps + b"".join(d.to_bytes() for d in dtcs)
    return body + b"\xff" * (8 - len(body)) if len(body) < 8 else body


def parse_dm1(data: bytes) -> tuple[int, list[Dtc]]:
    """The lamp byte and the codes of a DM1 payload (the "no active DTC" form: no codes)."""
    dtcs = []
    for k in range(2, len(data) - 3, 4):
        b = data[k : k + 4]
        spn = b[0] | (b[1] << 8) | ((b[2] >> 5) << 16)
        if spn in (0, 0x7FFFF):
            continue
        dtcs.append(Dtc(spn, b[2] & 0x1F, b[3] & 0x7F))
    return data[0], dtcs


class OtherMass:
    """The latest mass other nodes publish: CVW's gross weight, or the sum of one sender's VW
    axle weights. Our own source address is never read."""

    def __init__(self) -> None:
        self._cvw: tuple[float, int, float] | None = None  # (t, sa, kg)
        self._axles: dict[int, dict[int, tuple[float, float]]] = {}  # sa -> axle -> (t, kg)

    def on_cvw(self, t_s: float, sa: int, values: Mapping[str, float | None]) -> None:
        kg = values.get("gross_combination_weight_kg")
        if kg is None:
            kg = values.get("powered_vehicle_weight_kg")
        if kg is not None and math.isfinite(kg) and kg > 0:
            self._cvw = (t_s, sa, float(kg))

    def on_vw(self, t_s: float, sa: int, values: Mapping[str, float | None]) -> None:
        axle, kg = values.get("axle_location"), values.get("axle_weight_kg")
        if axle is None or kg is None or not math.isfinite(kg):
            return
        self._axles.setdefault(sa, {})[int(axle)] = (t_s, float(kg))

    def mass_kg(self, t_s: float) -> tuple[int, float] | None:
        """(source address, kg) of the freshest other mass, None when there is none."""
        if self._cvw is not None and t_s - self._cvw[0] <= OTHER_MASS_STALE_S:
            return self._cvw[1], self._cvw[2]
        best: tuple[int, float] | None = None
        for sa, axles in self._axles.items():
            total = sum(kg for t, kg in axles.values() if t_s - t <= OTHER_MASS_STALE_S)
            if total > 0 and (best is None or total > best[1]):
                best = (sa, total)
        return best


def difference_pct(ours_kg: float | None, other_kg: float | None) -> float | None:
    """Our mass against another node's, in percent of theirs (None if either is missing)."""
    if ours_kg is None or other_kg is None or other_kg <= 0:
        return None
    return (ours_kg - other_kg) / other_kg * 100.0


class Diagnostics:
    """The active codes, recomputed once per DM1 period from what the daemon tells it."""

    def __init__(self, accel_source: str, tolerance_pct: float) -> None:
        self.tolerance_pct = tolerance_pct
        self._input_spns = dict(INPUT_SPNS, accel_mps2=ACCEL_SPNS.get(accel_source, 84))
        self._active: dict[tuple[int, int], None] = {}
        self._occurrences: dict[tuple[int, int], int] = {}
        self.state_file_fault = False
        self._address_lost_until = -math.inf
        self._drops_until = -math.inf

    def address_lost(self, t_s: float) -> None:
        """Cannot Claim: reported once an address is ours again, for ADDRESS_LOST_HOLD_S."""
        self._address_lost_until = math.inf

    def address_regained(self, t_s: float) -> None:
        if self._address_lost_until == math.inf:
            self._address_lost_until = t_s + ADDRESS_LOST_HOLD_S

    def frames_dropped(self, t_s: float) -> None:
        self._drops_until = t_s + DROPS_HOLD_S

    def update(
        self,
        t_s: float,
        rejections: Mapping[str, int],
        estimator_faults: int,
        difference: float | None,
        nothing_received: bool = False,
    ) -> list[Dtc]:
        """The active codes now, given the gate's rejections and the estimator's exceptions
        since the last update, the difference to another node's mass, and whether no truck
        data arrived at all since the last update."""
        active: dict[tuple[int, int], None] = {}
        if nothing_received:
            rejections = {f"stale:{signal}": 1 for signal in self._input_spns}
        for reason, n in rejections.items():
            if n <= 0:
                continue
            kind, _, signal = reason.partition(":")
            if kind == "no_reference_torque":
                active[(SPN_REFERENCE_TORQUE, FMI_ABNORMAL_UPDATE_RATE)] = None
            elif kind in ("stale", "invalid") and signal in self._input_spns:
                fmi = FMI_ABNORMAL_UPDATE_RATE if kind == "stale" else FMI_NETWORK_DATA_IN_ERROR
                active[(self._input_spns[signal], fmi)] = None
        own = (
            (SPN_ESTIMATOR_FAULT, estimator_faults > 0),
            (SPN_STATE_FILE, self.state_file_fault),
            (SPN_ADDRESS_LOST, t_s < self._address_lost_until),
            (SPN_RX_DROPS, t_s < self._drops_until),
        )
        for spn, on in own:
            if on:
                active[(spn, FMI_CONDITION_EXISTS)] = None
        if difference is not None and abs(difference) > self.tolerance_pct:
            active[(SPN_MASS_DISAGREES, FMI_ERRATIC)] = None
        for key in active:
            if key not in self._active:
                self._occurrences[key] = min(MAX_OCCURRENCES, self._occurrences.get(key, 0) + 1)
        self._active = active
        return [Dtc(spn, fmi, self._occurrences[(spn, fmi)]) for spn, fmi in active]

    def amber(self) -> bool:
        return any(spn in OWN_SPNS for spn, _ in self._active)


__all__ = [
    "DM1_PERIOD_S",
    "Diagnostics",
    "Dtc",
    "OtherMass",
    "difference_pct",
    "dm1_payload",
    "parse_dm1",
]
