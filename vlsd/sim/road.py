"""Roads for the simulated truck: the grade against the distance driven.

A road is a callable `road(distance_m) -> grade angle (rad)`, uphill positive, as `Truck` takes it.
Grades are given in percent, 100 · tan(θ) (rise over horizontal run), as road signs and road
design guides state them. Kinds (`parse_road` reads them from the CLI's `--road SPEC`):

- `flat`: no grade.
- `grade:G`: a constant G % (negative downhill).
- `hills:A:L`: rolling hills, G(x) = A · sin(2π (x + x0) / L) %, amplitude A %, wavelength L m; the
  phase x0 is drawn from the seed.
- `pass:G[:L]`: a motorway pass: 500 m flat, a climb at G %, a descent at −G % (each L m, default
  4,000 m, reached and left over 300-m cosine ramps), then flat.
- `FILE.csv`: a measured or designed profile, `distance_m,grade_pct` (grade linear between rows)
  or `distance_m,altitude_m` (the grade of each segment, placed at its middle, linear between);
  held beyond the ends.
"""

from __future__ import annotations

import csv
import math
import random
from collections.abc import Sequence
from pathlib import Path

from vlsd.truck import interpolate

MAX_GRADE_PCT = 30.0  # steeper than any public road; a file beyond this is refused
MAX_PASS_GRADE_PCT = 10.0  # motorway design limits are 4-6 %
PASS_LEAD_M = 500.0
PASS_RAMP_M = 300.0
PASS_LENGTH_M = 4000.0
KINDS = "flat, grade:G, hills:A:L, pass:G[:L] or FILE.csv"


def grade_rad(grade_pct: float) -> float:
    """The angle of a grade given in percent (rise over run)."""
    return math.atan(grade_pct / 100.0)


class ConstantGrade:
    """The same grade everywhere."""

    def __init__(self, grade_pct: float) -> None:
        if not math.isfinite(grade_pct):
            raise ValueError(f"Expected a finite grade in %, but got {grade_pct!r}.")
        self.grade_pct = float(grade_pct)
        self._theta = grade_rad(self.grade_pct)

    def __call__(self, distance_m: float) -> float:
        return self._theta


class RollingHills:
    """A sine of grade against distance: amplitude `amplitude_pct`, wavelength `wavelength_m`,
    starting at phase `offset_m` (metres along one wavelength)."""

    def __init__(self, amplitude_pct: float, wavelength_m: float, offset_m: float = 0.0) -> None:
        if not (math.isfinite(amplitude_pct) and 0.0 < amplitude_pct <= MAX_GRADE_PCT):
            raise ValueError(
                f"Expected a hill amplitude in (0, {MAX_GRADE_PCT:g}] %, but got {amplitude_pct!r}."
            )
        if not (math.isfinite(wavelength_m) and wavelength_m >= 50.0):
            raise ValueError(f"Expected a hill wavelength >= 50 m, but got {wavelength_m!r}.")
        self.amplitude_pct = float(amplitude_pct)
        self.wavelength_m = float(wavelength_m)
        self.offset_m = float(offset_m)
        self._k = 2.0 * math.pi / self.wavelength_m

    def __call__(self, distance_m: float) -> float:
        return math.atan(
            self.amplitude_pct / 100.0 * math.sin(self._k * (distance_m + self.offset_m))
        )


class MountainPass:
    """Flat, a climb at `grade_pct`, a descent at -`grade_pct`, flat again (see the module)."""

    def __init__(self, grade_pct: float, length_m: float = PASS_LENGTH_M) -> None:
        if not (math.isfinite(grade_pct) and 0.0 < abs(grade_pct) <= MAX_PASS_GRADE_PCT):
            raise ValueError(
                f"Expected a pass grade within +-{MAX_PASS_GRADE_PCT:g} % (not 0), "
                f"but got {grade_pct!r}."
            )
        if not (math.isfinite(length_m) and length_m >= 2.0 * PASS_RAMP_M):
            raise ValueError(
                f"Expected a climb length >= {2.0 * PASS_RAMP_M:g} m, but got {length_m!r}."
            )
        self.grade_pct = float(grade_pct)
        self.length_m = float(length_m)

    def grade_pct_at(self, distance_m: float) -> float:
        x = distance_m - PASS_LEAD_M
        if x <= 0.0 or x >= 2.0 * self.length_m:
            return 0.0
        sign = 1.0
        if x >= self.length_m:
            x -= self.length_m
            sign = -1.0
        # Within one leg: cosine ramps up over the first and down over the last PASS_RAMP_M.
        edge = min(x, self.length_m - x)
        share = 1.0 if edge >= PASS_RAMP_M else 0.5 - 0.5 * math.cos(math.pi * edge / PASS_RAMP_M)
        return sign * self.grade_pct * share

    def __call__(self, distance_m: float) -> float:
        return grade_rad(self.grade_pct_at(distance_m))


class ProfileRoad:
    """Grade (%) at given distances, linear between them, held beyond the ends."""

    def __init__(self, distance_m: Sequence[float], grade_pct: Sequence[float]) -> None:
        if len(distance_m) != len(grade_pct) or len(distance_m) < 1:
            raise ValueError(
                "Expected distances and grades of one length (at least 1), "
                f"but got {len(distance_m)} and {len(grade_pct)}."
            )
        if any(b <= a for a, b in zip(distance_m, distance_m[1:], strict=False)):
            raise ValueError("Expected increasing distances, but got a profile that is not.")
        self.distance_m = [float(x) for x in distance_m]
        self.grade_pct = [float(g) for g in grade_pct]

    def __call__(self, distance_m: float) -> float:
        return grade_rad(interpolate(self.distance_m, self.grade_pct, distance_m))


def read_profile(path: str | Path) -> ProfileRoad:
    """A road from a CSV file with a header `distance_m,grade_pct` or `distance_m,altitude_m`.

    Every row must hold two finite numbers, distances must increase and grades stay within
    +-MAX_GRADE_PCT; the first bad row is refused with its line number."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"Expected a readable road profile CSV, but got {path}: {exc}") from None
    header = [c.strip() for c in rows[0]] if rows else []
    if header not in (["distance_m", "grade_pct"], ["distance_m", "altitude_m"]):
        raise ValueError(
            f"Expected {path} to start with the header distance_m,grade_pct or "
            f"distance_m,altitude_m, but got {','.join(header) or 'an empty file'}."
        )
    xs: list[float] = []
    ys: list[float] = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            x, y = (float(c) for c in row)
        except ValueError:
            x = y = math.nan
        if not (math.isfinite(x) and math.isfinite(y)) or (xs and x <= xs[-1]):
            raise ValueError(
                f"Expected two numbers with the distance increasing on line {line} of {path}, "
                f"but got {','.join(row)!r}."
            )
        xs.append(x)
        ys.append(y)
    if header[1] == "altitude_m":
        if len(xs) < 2:
            raise ValueError(f"Expected at least 2 altitude rows in {path}, but got {len(xs)}.")
        mids = [0.5 * (a + b) for a, b in zip(xs, xs[1:], strict=False)]
        ys = [100.0 * (b - a) / (d - c) for a, b, c, d in zip(ys, ys[1:], xs, xs[1:], strict=False)]
        xs = mids
    if not xs:
        raise ValueError(f"Expected at least one row in {path}, but got none.")
    steep = [(x, g) for x, g in zip(xs, ys, strict=True) if abs(g) > MAX_GRADE_PCT]
    if steep:
        x, g = steep[0]
        raise ValueError(
            f"Expected grades within +-{MAX_GRADE_PCT:g} % in {path}, but got {g:g} % at {x:g} m."
        )
    return ProfileRoad(xs, ys)


Road = ConstantGrade | RollingHills | MountainPass | ProfileRoad


def parse_road(spec: str, seed: int = 0) -> Road | None:
    """The road of a `--road` SPEC (see the module); None for `flat`. `seed` places the hills."""
    text = spec.strip()
    kind, _, rest = text.partition(":")
    kind = kind.lower()
    if kind == "flat" and not rest:
        return None
    if kind in ("grade", "hills", "pass"):
        try:
            values = [float(v) for v in rest.split(":")] if rest else []
        except ValueError:
            values = []
        if kind == "grade" and len(values) == 1:
            if abs(values[0]) > MAX_GRADE_PCT:
                raise ValueError(
                    f"Expected a grade within +-{MAX_GRADE_PCT:g} %, but got {values[0]:g}."
                )
            return ConstantGrade(values[0])
        if kind == "hills" and len(values) == 2:
            wavelength = values[1]
            offset = random.Random(f"road:{seed}").uniform(0.0, wavelength)
            return RollingHills(values[0], wavelength, offset)
        if kind == "pass" and len(values) in (1, 2):
            return MountainPass(*values)
        raise ValueError(f"Expected a road {KINDS} (numbers after the colons), but got {spec!r}.")
    if text.lower().endswith(".csv"):
        return read_profile(text)
    raise ValueError(f"Expected a road {KINDS}, but got {spec!r}.")


__all__ = [
    "ConstantGrade",
    "MountainPass",
    "ProfileRoad",
    "Road",
    "RollingHills",
    "grade_rad",
    "parse_road",
    "read_profile",
]
