"""The grade the accelerometer senses, as a network input: the accelerometer less the wheel
speed's slope, less the accelerometer's own offset, estimated on the road.

An accelerometer (VDC2) senses a + g sin(grade) + its mounting offset; the wheel speed's slope
senses a alone. Their difference is the grade's specific force plus the offset (the simulated
one has a sigma of 0.02 m/s^2, 0.2 % of grade, as much as a 5 % mass error in a 10-s pull). The
offset is what the difference averages to over distance: weighted by distance, the grade
averages to the height gained over the distance driven. Summed from the start of the trip,

    H(x) = sum s v dt - sum d(v^2 / 2) = offset * x + g * (height at x - height at 0)

(s the accelerometer, v the wheel speed, x the distance; the sum of a v dt is the change of
v^2 / 2, taken from the speed itself), so the offset is H's slope against x. `AccelOffset`
fits that slope by least squares over every tick the truck moves (each weighted by its
distance): the road's height enters as its covariance with x over the trip, not as the height
at the trip's end, so hills that come and go average out. H(x) / x alone (before
this change) is off by g times the height gained over the distance.

Before this change the ticks where the wheel speed's slope passed 0.5 m/s^2 were left out, against a
lag the estimate seemed to have on the WLTC's city driving. That lag was the simulator's (its
clutch stepped the speed without the accelerometer feeling it: vlsd.sim.truck.CLUTCH_FELT_S), and
the rule let the grade in: on hills the truck accelerates harder downhill than up, so the ticks
left out were more often downhill. Measured on simulated tailored WLTC cycles with the clutch
felt, the pipeline's ticks recorded and replayed through each estimator offline, |error| in
mm/s^2 at the paper's T1-T3 windows (mean / worst):

- tuned on seeds 31000, 31001, 47000, 47001 (7.0 and 9.0 t), hills of +-1.5 % / +-3 %: the
  old rule 2.11 / 7.00 and 3.63 / 11.74 (the windows and the cycle's end together); every
  tick, H(x) / x 1.18 / 2.62 and 1.94 / 4.48; every tick, the slope 0.45 / 1.04 and 0.43 / 1.04;
- held out, seeds 59000, 59001, 73000, 73001: flat, +-1.5 %, +-3 %: H(x) / x with the old rule
  0.60 / 1.42, 1.89 / 5.18, 4.01 / 11.74 (the windows and the cycle's end together); the slope
  0.35 / 0.83, 0.28 / 0.79, 0.35 / 0.78; a previous trip's offset (the cycle's end, +-1.5 %
  hills) 2.23 / 3.57 -> 0.59 / 0.89.

What is left is mostly the accelerometer's sample-period mean lagging the speed. A climb that
does not come back, a whole trip on a constant grade, still reads as offset: such a trip's
grade is not seen.
"""

from __future__ import annotations

import math

import numpy as np

GRADE_FEATURE = "grade_mps2"
# Distance before the offset counts as known: on rolling hills of +-1.5 % every 1 km the
# distance-weighted mean is within g * 2 * 2.4 m / D of the offset (the hills' height swing),
# 0.009 m/s^2 after 5 km.
MIN_DISTANCE_M = 5000.0
MIN_SPEED_MPS = 1.0  # below this the truck is taken as standing (the sums stop)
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
        "_fit",
        "_carried",
        "_carried_m",
    )

    def __init__(self, dt: float, min_distance_m: float = MIN_DISTANCE_M):
        self.dt = dt
        self.min_distance_m = min_distance_m
        self._sv = 0.0  # this trip's sum of s v dt
        self._distance = 0.0  # this trip's sum of v dt
        self._kinetic = 0.0  # this trip's sum of d(v^2 / 2) between consecutive ticks
        self._v_prev = math.nan
        self._t_prev = -math.inf
        # the fit of H = sum (s v dt) - sum d(v^2 / 2) against the distance x, each tick
        # weighted by its distance: sums of w, w x, w x^2, w H, w x H
        self._fit = [0.0] * 5
        self._carried = math.nan  # the offset earlier trips established (`restore`)
        self._carried_m = 0.0  # the distance behind it

    def tick(self, t: float, speed: float, sensed: float) -> None:
        """One tick at t: the wheel speed and the accelerometer (NaN: not held fresh)."""
        if not (speed >= MIN_SPEED_MPS and sensed == sensed):
            self._v_prev = math.nan  # NaN fails every comparison
            return
        dt = self.dt
        if t - self._t_prev < 1.5 * dt and self._v_prev == self._v_prev:
            self._kinetic += 0.5 * (speed * speed - self._v_prev * self._v_prev)
        self._v_prev, self._t_prev = speed, t
        w = speed * dt
        self._sv += sensed * w
        x = self._distance = self._distance + w
        h = self._sv - self._kinetic
        fit = self._fit
        fit[0] += w
        fit[1] += w * x
        fit[2] += w * x * x
        fit[3] += w * h
        fit[4] += w * x * h

    def _trip_offset(self) -> float:
        """This trip's offset: the slope of H against x (NaN before two ticks apart)."""
        w, wx, wxx, wh, wxh = self._fit
        spread = w * wxx - wx * wx
        return (w * wxh - wx * wh) / spread if spread > 0.0 else math.nan

    def _offset(self) -> float:
        """The earlier trips' offset and this trip's, weighted by their distances (NaN with
        neither)."""
        trip, carried_m = self._trip_offset(), self._carried_m
        if trip != trip:
            return self._carried if carried_m > 0.0 else math.nan
        if carried_m <= 0.0:
            return trip
        return (self._carried * carried_m + trip * self._distance) / (carried_m + self._distance)

    @property
    def distance_m(self) -> float:
        """The distance behind the estimate: this trip's and what was carried into it."""
        return self._carried_m + self._distance

    def carried(self) -> dict[str, float]:
        """What a later trip starts from (`restore`): the running offset, unclipped, and the
        distance behind it."""
        offset = self._offset()
        return {"offset_mps2": offset if offset == offset else 0.0, "distance_m": self.distance_m}

    def restore(self, carried: dict[str, float]) -> None:
        """Start from an earlier trip's `carried` (at most MAX_CARRIED_M of it); raises
        ValueError, one line, for values that cannot be an offset estimate. Where it covers
        MIN_DISTANCE_M, `value` is that offset for the rest of the trip: a trip's own grade (a
        long climb reads as offset) does not move it; the trip's own fit adds to what is
        carried into the next (`carried`), weighted by its distance."""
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
        self._carried_m = min(float(distance), MAX_CARRIED_M)
        self._carried = float(offset)

    def value(self) -> float:
        """The offset in m/s^2: the one carried from earlier trips where it covers
        MIN_DISTANCE_M, else the carried and this trip's together; NaN before MIN_DISTANCE_M, and
        where beyond MAX_OFFSET_MPS2."""
        if self._carried_m >= self.min_distance_m:
            offset = self._carried
        elif self.distance_m < self.min_distance_m:
            return math.nan
        else:
            offset = self._offset()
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
    "MAX_CARRIED_M",
    "MAX_OFFSET_MPS2",
    "MIN_DISTANCE_M",
    "AccelOffset",
    "grade_column",
]
