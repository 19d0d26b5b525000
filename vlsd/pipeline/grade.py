"""The grade the accelerometer senses, as a network input: the accelerometer less the wheel
speed's slope, less the accelerometer's own offset, estimated on the road.

An accelerometer (VDC2) senses a + g sin(grade) + its mounting offset; the wheel speed's slope
senses a alone. Their difference is the grade's specific force plus the offset (the simulated
one has a sigma of 0.02 m/s^2, 0.2 % of grade, as much as a 5 % mass error in a 10-s pull). The
offset is what the difference averages to over distance: weighted by distance, the grade
averages to the height gained over the distance driven, which is small on any road that comes
back down,

    offset ~= (sum s v dt - sum d(v^2 / 2)) / sum v dt

(s the accelerometer, v the wheel speed; the sum of a v dt is the change of v^2 / 2, taken from
the speed itself so the slope's half-second lag does not enter). The wheel speed still lags the
accelerometer (on the simulated truck by about 0.17 s: its CCVS1 is sent every 100 ms), which
leaves -lag * mean(a^2) / mean(v) in the sum, -0.002 to -0.003 m/s^2 over a WLTC cycle's city
driving; so ticks where the wheel speed's slope exceeds MAX_ACCEL_MPS2 are left out, each tick
judged by the slope of half a span later (the slope's own lag). Measured on 9 simulated tailored
WLTC cycles (seeds 5000-5002, 7.2 / 9.0 / 10.6 t, flat and rolling hills of +-1.5 % and +-3 %),
the error at the cycle's end: every tick counted -0.0106 .. +0.0028 m/s^2, flat and +-1.5 %
within 0.0069; with the rule -0.0064 .. +0.0029, flat and +-1.5 % within 0.0019 (a limit of
0.2 m/s^2 lets the grade's own pattern in). A climb that does not come back, a whole trip on a
constant grade, reads as offset: such a trip's grade is not seen.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

GRADE_FEATURE = "grade_mps2"
# Distance before the offset counts as known: on rolling hills of +-1.5 % every 1 km the
# distance-weighted mean is within g * 2 * 2.4 m / D of the offset (the hills' height swing),
# 0.009 m/s^2 after 5 km.
MIN_DISTANCE_M = 5000.0
MIN_SPEED_MPS = 1.0  # below this the truck is taken as standing (the sums stop)
MAX_ACCEL_MPS2 = 0.5  # ticks accelerating or braking harder than this are left out
# An offset beyond this is not taken (the grade input is NaN, the network's windows refused):
# 0.1 m/s^2 is a sensor tilted by 0.6 degrees, five sigmas of the simulated one; more is a trip
# on a long grade (a constant 2 % reads as 0.196) or a sensor mounted askew.
MAX_OFFSET_MPS2 = 0.1
# The distance carried over from earlier trips (`AccelOffset.restore`) is capped: the estimate
# keeps learning, so a sensor remounted or knocked askew is relearned within about as far.
MAX_CARRIED_M = 200_000.0


class AccelOffset:
    """The accelerometer's offset from every sample-period tick where the wheel speed and the
    accelerometer are both held fresh and the truck moves: `tick` each period, `value` any time
    (NaN until MIN_DISTANCE_M are driven). Kept across loading stops and power cycles: the
    offset is the sensor's mounting, not the load; and across trips, in the daemon's state
    file (`carried`, `restore`)."""

    __slots__ = (
        "dt",
        "min_distance_m",
        "_sv",
        "_distance",
        "_kinetic",
        "_v_prev",
        "_t_prev",
        "_late",
        "_carried",
    )

    def __init__(self, dt: float, slope_lag_s: float, min_distance_m: float = MIN_DISTANCE_M):
        self.dt = dt
        self.min_distance_m = min_distance_m
        # the wheel speed's slope describes the speed slope_lag_s earlier: each tick waits that
        # long for its own (speed, accelerometer) to be judged by the slope then
        self._late: deque[tuple[float, float, float]] = deque(maxlen=round(slope_lag_s / dt) + 1)
        self._sv = 0.0  # sum of s v dt
        self._distance = 0.0  # sum of v dt
        self._kinetic = 0.0  # sum of d(v^2 / 2) between consecutive ticks
        self._v_prev = math.nan
        self._t_prev = -math.inf
        self._carried = math.nan  # the offset earlier trips established (`restore`)

    def tick(self, t: float, speed: float, a_wheel: float, sensed: float) -> None:
        """One tick at t: the wheel speed, its slope and the accelerometer (NaN: not held
        fresh)."""
        late = self._late
        late.append((t, speed, sensed))
        if len(late) < late.maxlen:  # type: ignore[operator]
            return
        t, speed, sensed = late[0]
        if not (speed >= MIN_SPEED_MPS and abs(a_wheel) <= MAX_ACCEL_MPS2 and sensed == sensed):
            self._v_prev = math.nan  # NaN fails every comparison
            return
        dt = self.dt
        if t - self._t_prev < 1.5 * dt and self._v_prev == self._v_prev:
            self._kinetic += 0.5 * (speed * speed - self._v_prev * self._v_prev)
        self._v_prev, self._t_prev = speed, t
        self._sv += sensed * speed * dt
        self._distance += speed * dt

    @property
    def distance_m(self) -> float:
        return self._distance

    def carried(self) -> dict[str, float]:
        """What a later trip starts from (`restore`): the running offset, unclipped, and the
        distance behind it."""
        distance = self._distance
        offset = (self._sv - self._kinetic) / distance if distance > 0 else 0.0
        return {"offset_mps2": offset, "distance_m": distance}

    def restore(self, carried: dict[str, float]) -> None:
        """Start from an earlier trip's `carried` (at most MAX_CARRIED_M of it), as if that
        distance had been driven now; raises ValueError, one line, for values that cannot be an
        offset estimate. Where it covers MIN_DISTANCE_M, `value` is that offset for the rest of
        the trip: a trip's own grade (a long climb reads as offset) does not move it; the trip
        adds to what is carried into the next (`carried`)."""
        offset, distance = carried.get("offset_mps2"), carried.get("distance_m")
        if not (
            isinstance(offset, int | float)
            and isinstance(distance, int | float)
            and math.isfinite(offset)
            and abs(offset) <= 10 * MAX_OFFSET_MPS2
            and math.isfinite(distance)
            and distance >= 0
        ):
            raise ValueError(
                f"Expected offset_mps2 within +-{10 * MAX_OFFSET_MPS2:g} and distance_m >= 0, "
                f"but got {carried!r:.120}"
            )
        distance = min(float(distance), MAX_CARRIED_M)
        self._distance = distance
        self._sv = float(offset) * distance
        self._kinetic = 0.0
        self._carried = float(offset) if distance >= self.min_distance_m else math.nan

    def value(self) -> float:
        """The offset in m/s^2: the one carried from earlier trips, else this trip's; NaN
        before MIN_DISTANCE_M, and where beyond MAX_OFFSET_MPS2."""
        offset = self._carried
        if offset != offset:  # NaN: nothing carried
            if self._distance < self.min_distance_m:
                return math.nan
            offset = (self._sv - self._kinetic) / self._distance
        return offset if abs(offset) <= MAX_OFFSET_MPS2 else math.nan


def grade_column(x: np.ndarray, aux: np.ndarray | None, offset_mps2: float) -> np.ndarray:
    """A window's FEATURES `x` with the grade input appended: per sample the averaged
    accelerometer less the wheel speed's slope (the window's `aux`: its first and third
    columns) less the offset (NaN where either is not held, or the offset not yet known: the
    model refuses such a window as invalid)."""
    if aux is None or aux.shape[1] < 3:
        return np.column_stack([x, np.full(len(x), math.nan)])
    return np.column_stack([x, aux[:, 2] - aux[:, 0] - offset_mps2])


__all__ = [
    "GRADE_FEATURE",
    "MAX_ACCEL_MPS2",
    "MAX_CARRIED_M",
    "MAX_OFFSET_MPS2",
    "MIN_DISTANCE_M",
    "AccelOffset",
    "grade_column",
]
