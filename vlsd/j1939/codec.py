"""Decode and encode vlsd's J1939 groups, as laid out in our DBC (loaded with cantools).

cantools reads the DBC; the per-frame work is compiled from its signal definitions into plain
integer operations, because the daemon and the simulator see hundreds of frames a second and
cantools alone neither maps J1939's "not available" / "error" raw values to missing nor matches
frames by PGN across source addresses (see shared design notes).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import cantools

from vlsd.j1939.ids import GLOBAL, build_id
from vlsd.j1939.signals import SIGNAL_NAMES


@dataclass(frozen=True)
class Field:
    """One signal: where its raw bits sit, how raw maps to the feature's unit, what is valid."""

    feature: str
    spn: int | None
    start: int
    length: int
    scale: float  # DBC scale times the unit factor
    offset: float  # DBC offset times the unit factor
    max_valid: int  # largest raw value that is data, not an error or "not available"

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    def packed(self) -> tuple[str, int, int, float, float, int]:
        """The fields the per-frame loops need, as one flat tuple."""
        return (self.feature, self.start, self.mask, self.scale, self.offset, self.max_valid)

    def to_raw(self, value: float | None) -> int:
        if value is None:
            return self.mask  # all ones: "not available"
        raw = round((value - self.offset) / self.scale)
        return min(max(raw, 0), self.max_valid)


def max_valid_raw(length: int) -> int:
    """Largest raw value that carries data, per J1939-71's ranges for the field's size."""
    if length == 1:
        return 1
    if length == 2:
        return 1  # 00, 01 data; 10 error; 11 not available
    if length < 8:
        return (1 << length) - 3  # all ones − 1 error, all ones not available
    # 0xFA, 0xFAFF, 0xFAFFFFFF: the rest is parameter-specific, error or not available
    return (0xFB << (length - 8)) - 1


@dataclass(frozen=True)
class Group:
    name: str
    pgn: int
    priority: int
    length: int
    cycle_time_ms: int | None
    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "_packed", tuple(f.packed() for f in self.fields))

    def field(self, feature: str) -> Field:
        for f in self.fields:
            if f.feature == feature:
                return f
        raise KeyError(f"Expected a signal of {self.name}, but got {feature!r}.")


class Decoded(NamedTuple):
    group: str
    pgn: int
    sa: int
    values: dict[str, float | None]


def default_dbc_path() -> Path:
    return Path(str(resources.files("vlsd") / "data" / "vlsd.dbc"))


class Codec:
    """Groups of our DBC, indexed once by PGN, so any source address and priority match."""

    _default: Codec | None = None

    @classmethod
    def default(cls) -> Codec:
        """The packaged DBC's codec, loaded once per process."""
        if cls._default is None:
            cls._default = cls()
        return cls._default

    def __init__(self, dbc_path: str | Path | None = None) -> None:
        path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
        db = cantools.database.load_file(str(path), strict=True)
        if not isinstance(db, cantools.database.can.Database):
            raise ValueError(f"Expected a CAN database, but {path} is not one.")
        self.db = db
        self.groups: dict[str, Group] = {}
        self.by_pgn: dict[int, Group] = {}
        for message in self.db.messages:
            pgn = (message.frame_id >> 8) & 0x3FFFF
            table = SIGNAL_NAMES.get(message.name, {})
            fields = []
            for sig in message.signals:
                if sig.byte_order != "little_endian" or sig.is_signed:
                    raise ValueError(
                        f"Expected little-endian unsigned signals, but {message.name}."
                        f"{sig.name} is not."
                    )
                feature, factor = table.get(sig.name, (sig.name, 1.0))
                fields.append(
                    Field(
                        feature=feature,
                        spn=sig.spn,
                        start=sig.start,
                        length=sig.length,
                        scale=float(sig.scale) * factor,
                        offset=float(sig.offset) * factor,
                        max_valid=max_valid_raw(sig.length),
                    )
                )
            group = Group(
                name=message.name,
                pgn=pgn,
                priority=(message.frame_id >> 26) & 0x7,
                length=message.length,
                cycle_time_ms=message.cycle_time,
                fields=tuple(fields),
            )
            self.groups[group.name] = group
            self.by_pgn[pgn] = group

    def group(self, name: str) -> Group:
        try:
            return self.groups[name]
        except KeyError:
            raise KeyError(
                f"Expected one of {', '.join(sorted(self.groups))}, but got {name!r}."
            ) from None

    def decode_payload(self, group: Group, data: bytes) -> dict[str, float | None]:
        """Values in the features' units; error, not-available and absent bytes give None."""
        if len(data) < group.length:  # short payloads (EC1): missing bytes read as 0xFF
            data = bytes(data) + b"\xff" * (group.length - len(data))
        bits = int.from_bytes(data, "little")
        values: dict[str, float | None] = {}
        for feature, start, mask, scale, offset, max_valid in group._packed:  # type: ignore[attr-defined]
            raw = (bits >> start) & mask
            values[feature] = raw * scale + offset if raw <= max_valid else None
        return values

    def decode(self, pgn: int, sa: int, data: bytes) -> Decoded | None:
        """Decode a frame of a known group (None for PGNs not in our DBC)."""
        group = self.by_pgn.get(pgn)
        if group is None:
            return None
        return Decoded(group.name, pgn, sa, self.decode_payload(group, data))

    def encode(self, name: str, values: Mapping[str, float | None]) -> bytes:
        """The payload of group `name`: unused bits 1, missing values "not available"."""
        group = self.groups.get(name) or self.group(name)
        bits = (1 << (8 * group.length)) - 1
        for feature, start, mask, scale, offset, max_valid in group._packed:  # type: ignore[attr-defined]
            if feature not in values:
                continue
            value = values[feature]
            if value is None:
                continue  # all ones already: "not available"
            raw = round((value - offset) / scale)
            raw = 0 if raw < 0 else (max_valid if raw > max_valid else raw)
            bits ^= (mask ^ raw) << start  # the field holds all ones: flip to raw
        return bits.to_bytes(group.length, "little")

    def frame_id(self, name: str, sa: int, priority: int | None = None, da: int = GLOBAL) -> int:
        group = self.group(name)
        return build_id(group.pgn, sa, group.priority if priority is None else priority, da)
