"""The 64-bit J1939 NAME (J1939-81) that an address claim carries."""

from __future__ import annotations

from dataclasses import dataclass

# (field, first bit, width) in the NAME, least significant first.
LAYOUT = (
    ("identity_number", 0, 21),
    ("manufacturer_code", 21, 11),
    ("ecu_instance", 32, 3),
    ("function_instance", 35, 5),
    ("function", 40, 8),
    ("reserved", 48, 1),
    ("vehicle_system", 49, 7),
    ("vehicle_system_instance", 56, 4),
    ("industry_group", 60, 3),
    ("arbitrary_address_capable", 63, 1),
)


# The fields an integrator sets (a product's identity), with their widths in bits: all but the
# reserved bit and the arbitrary-address-capable flag (a node's behaviour, configured apart).
SETTABLE_FIELDS = tuple(
    (f, width) for f, _start, width in LAYOUT if f not in ("reserved", "arbitrary_address_capable")
)


@dataclass(frozen=True)
class Name:
    identity_number: int = 0
    manufacturer_code: int = 0
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 0
    reserved: int = 0
    vehicle_system: int = 0
    vehicle_system_instance: int = 0
    industry_group: int = 1  # on-highway
    arbitrary_address_capable: int = 1

    def __post_init__(self) -> None:
        for field, _start, width in LAYOUT:
            value = getattr(self, field)
            if not 0 <= value < (1 << width):
                raise ValueError(
                    f"Expected NAME {field} in 0..{(1 << width) - 1}, but got {value}."
                )

    def to_int(self) -> int:
        value = 0
        for field, start, _width in LAYOUT:
            value |= getattr(self, field) << start
        return value

    def to_bytes(self) -> bytes:
        return self.to_int().to_bytes(8, "little")

    @classmethod
    def from_int(cls, value: int) -> Name:
        kwargs = {f: (value >> start) & ((1 << width) - 1) for f, start, width in LAYOUT}
        return cls(**kwargs)

    @classmethod
    def from_bytes(cls, data: bytes) -> Name:
        return cls.from_int(int.from_bytes(data[:8], "little"))
