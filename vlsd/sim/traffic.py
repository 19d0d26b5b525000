"""The simulated truck's bus traffic: each group at its real period, with jitter and real sources.

Frames are plain `(t_s, can_id, data)` tuples; the writers turn them into python-can messages.
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import GLOBAL, PGN_ADDRESS_CLAIMED, PGN_DM1, build_id
from vlsd.j1939.name import Name
from vlsd.j1939.tp import bam_frames
from vlsd.sim.ecu import Ecus
from vlsd.sim.truck import TruckState

Frame = tuple[float, int, bytes]

ENGINE = 0x00
TRANSMISSION = 0x03
BRAKES = 0x0B  # brakes - system controller
CAB = 0x17  # instrument cluster
TACHOGRAPH = 0xEE
BODY = 0x21
CAB_CONTROLLER = 0x31  # a cab controller that sends CCVS1 and EEC2 too (the quirks below)

# Quirks of real trucks' buses (SensorConfig.quirks; none by default):
QUIRKS = {
    # a second CCVS1 sender (0x31) every 100 ms with the speed "not available" and the brake
    # switch filled in, while the engine's CCVS1 has the brake switch "not available"; neither
    # sends the clutch switch
    "cab_ccvs1": "CCVS1 also from 0x31: speed n/a there, brake switch n/a from the engine",
    # the cab controller's CCVS1 (speed "not available") and none from the engine at all
    "no_speed": "CCVS1 only from 0x31, with the speed not available",
    # a second EEC2 sender (0x31) every 50 ms with the pedal "not available"
    "two_eec2": "EEC2 also from 0x31, with the pedal not available",
    "ccvs1_priority3": "CCVS1 sent at priority 3 (0x0CFEF1xx) instead of 6",
}

# The truck's ECUs and the NAMEs they claim with (function codes per J1939-81's table).
ECU_NAMES = {
    ENGINE: Name(identity_number=0x1A2B3, manufacturer_code=0x2E, function=0, vehicle_system=0),
    TRANSMISSION: Name(identity_number=0x0B0C1, manufacturer_code=0x2E, function=3),
    BRAKES: Name(identity_number=0x05E51, manufacturer_code=0x51, function=9),
    CAB: Name(identity_number=0x00C4B, manufacturer_code=0x2E, function=23),
}

EC1_PERIOD_S = 5.0
DM1_PERIOD_S = 1.0
# A DM1 with lamps off and no active trouble code (J1939-73: SPN 0, FMI 0, count 0).
DM1_NO_FAULT = bytes([0x00, 0xFF, 0x00, 0x00, 0x00, 0x00, 0xFF, 0xFF])


@dataclass(frozen=True)
class Periodic:
    group: str
    sa: int
    period_ms: int


# Periods: the transmission rates SAE J1939-71 gives for these groups (EEC1's depends on engine
# speed: 10 ms here; ACCS at 20 ms is assumed).
SCHEDULE = (
    Periodic("EEC1", ENGINE, 10),
    Periodic("ETC1", TRANSMISSION, 10),
    Periodic("VDC2", BRAKES, 10),
    Periodic("ACCS", BRAKES, 20),
    Periodic("EEC2", ENGINE, 50),
    Periodic("CCVS1", ENGINE, 100),
    Periodic("ETC2", TRANSMISSION, 100),
    Periodic("EEC3", ENGINE, 250),
)

# Unrelated traffic a reader of a real log would expect: (pgn, sa, priority, period_ms).
BACKGROUND = (
    (0xF001, BRAKES, 6, 100),  # EBC1
    (0xFEBF, BRAKES, 6, 100),  # EBC2 wheel speeds
    (0xFEEE, ENGINE, 6, 1000),  # ET1 temperatures
    (0xFEF2, ENGINE, 6, 100),  # LFE fuel economy
    (0xFE6C, TACHOGRAPH, 3, 50),  # TCO1
    (0xFEF5, CAB, 6, 1000),  # AMB ambient conditions
    (0xFF10, BODY, 6, 100),  # a body controller's proprietary group
    (0xFF23, TACHOGRAPH, 6, 200),  # a proprietary group
)


class Traffic:
    """Schedules the frames of one run; step `k` covers [t0 + k·dt, t0 + (k+1)·dt)."""

    def __init__(
        self,
        codec: Codec,
        ecus: Ecus,
        rng: random.Random,
        dt_s: float = 0.01,
        t0_s: float = 0.0,
        background: bool = False,
    ) -> None:
        self.codec = codec
        self.ecus = ecus
        self.rng = rng
        self.dt_s = dt_s
        self.t0_s = t0_s
        self.step_ms = round(dt_s * 1000)
        self.pending: deque[Frame] = deque()  # BAM packets already scheduled
        producers: dict[str, Callable[[TruckState], dict[str, float | None]]] = {
            "EEC1": ecus.eec1,
            "ETC1": ecus.etc1,
            "VDC2": ecus.vdc2,
            "ACCS": ecus.accs,
            "EEC2": ecus.eec2,
            "ETC2": ecus.etc2,
            "EEC3": ecus.eec3,
        }
        enabled = {"VDC2": ecus.config.vdc2, "ACCS": ecus.config.accs}
        self.periodic = []
        for p in SCHEDULE:
            if not enabled.get(p.group, True):
                continue
            every = max(1, p.period_ms // self.step_ms)
            offset = rng.randrange(every)
            phase = rng.uniform(0.1, 0.6) * dt_s  # each sender's place within the step
            producer = producers.get(p.group)
            self.periodic.append(
                (p.group, codec.frame_id(p.group, p.sa), every, offset, phase, producer)
            )
        self.background = []
        if background:
            for pgn, sa, prio, period_ms in BACKGROUND:
                every = max(1, period_ms // self.step_ms)
                base = bytes(rng.randrange(256) for _ in range(8))
                self.background.append((build_id(pgn, sa, prio), every, rng.randrange(every), base))
        self.quirks = frozenset(ecus.config.quirks)
        unknown = sorted(self.quirks - set(QUIRKS))
        if unknown:
            raise ValueError(f"Expected quirks among {', '.join(QUIRKS)}, but got {unknown}.")
        self._cab_phase = rng.uniform(0.1, 0.6) * dt_s if self.quirks else 0.0
        self.ec1_every = round(EC1_PERIOD_S / dt_s)
        self.dm1_every = round(DM1_PERIOD_S / dt_s)

    def _jitter(self) -> float:
        return min(max(self.rng.gauss(0.0, 0.00015), -0.0009), 0.0009)

    def _quirk_frames(
        self, group: str, can_id: int, values: dict[str, float | None], t_s: float
    ) -> list[Frame]:
        """One CCVS1 or EEC2 as the quirks send it: the engine's (changed) and the cab's."""
        q = self.quirks
        encode = self.codec.encode
        cab_t = t_s - self._cab_phase / 2 + self._jitter()
        cab_id = self.codec.frame_id(group, CAB_CONTROLLER)
        out: list[Frame] = []
        if group == "EEC2":
            out.append((t_s + self._jitter(), can_id, encode(group, values)))
            if "two_eec2" in q:
                out.append((cab_t, cab_id, encode(group, {**values, "pedal_pct": None})))
            return out
        if "ccvs1_priority3" in q:
            can_id = can_id & ~(0x7 << 26) | (3 << 26)
        cab = {**values, "speed_mps": None, "clutch_switch": None}
        if "no_speed" in q:
            return [(cab_t, cab_id, encode(group, cab))]
        if "cab_ccvs1" in q:
            engine = {**values, "brake_switch": None, "clutch_switch": None}
            out.append((cab_t, cab_id, encode(group, cab)))
            out.append((t_s + self._jitter(), can_id, encode(group, engine)))
        else:
            out.append((t_s + self._jitter(), can_id, encode(group, values)))
        return out

    def address_claims(self) -> list[Frame]:
        """Each ECU claims its address at power-up, before any other traffic."""
        frames = []
        for i, (sa, name) in enumerate(ECU_NAMES.items()):
            can_id = build_id(PGN_ADDRESS_CLAIMED, sa, 6, GLOBAL)
            frames.append((self.t0_s + 0.0002 * (i + 1), can_id, name.to_bytes()))
        return frames

    def step(self, k: int, state: TruckState, parking_brake: bool) -> list[Frame]:
        t_step = self.t0_s + k * self.dt_s
        out: list[Frame] = []
        encode = self.codec.encode
        for group, can_id, every, offset, phase, producer in self.periodic:
            if k % every != offset:
                continue
            # CCVS1 (no producer of its own) also needs the parking brake
            values = self.ecus.ccvs1(state, parking_brake) if producer is None else producer(state)
            if self.quirks and group in ("CCVS1", "EEC2"):
                out.extend(self._quirk_frames(group, can_id, values, t_step + phase))
                continue
            out.append((t_step + phase + self._jitter(), can_id, encode(group, values)))
        if k % self.ec1_every == 1:
            payload = encode("EC1", self.ecus.ec1())[: self.ecus.config.ec1_length]
            pgn = self.codec.group("EC1").pgn
            self.pending.extend(bam_frames(pgn, payload, ENGINE, 6, t_step + 0.007, 0.05))
        if k % self.dm1_every == 3:
            for i, sa in enumerate(ECU_NAMES):
                out.append((t_step + 0.0071 + 0.0003 * i, build_id(PGN_DM1, sa, 6), DM1_NO_FAULT))
        for can_id, every, offset, base in self.background:
            if k % every == offset:
                data = bytes([k // every & 0xFF]) + base[1:]
                out.append((t_step + 0.0065 + self._jitter(), can_id, data))
        t_end = t_step + self.dt_s
        while self.pending and self.pending[0][0] < t_end:
            out.append(self.pending.popleft())
        out.sort()
        return out
