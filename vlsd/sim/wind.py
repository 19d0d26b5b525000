"""Wind for the simulated truck: head wind (positive) or tail wind (negative) along the road, m/s.

`parse_wind` reads the CLI's `--wind SPEC`:

- `calm`: no wind.
- `head:V` / `tail:V`: a constant wind of V m/s against / with the truck.
- `gusts:MEAN:SIGMA[:TAU]`: MEAN m/s (head positive) plus gusts, a first-order Gauss-Markov
  process of standard deviation SIGMA m/s and correlation time TAU s (default 2 s), seeded.

The gust process. u(t) is stationary with autocorrelation σ² exp(−|Δt|/τ), i.e. the one-sided
power spectral density S(f) = 4 σ² τ / (1 + (2π f τ)²) (∫ S df = σ²): the first-order form of
the Dryden longitudinal gust spectrum (MIL-HDBK-1797, MIL-F-8785C), written in time. For a
vehicle at speed V, Dryden's length scale L_u gives τ = L_u / V; the low-altitude scale
L_u = h / (0.177 + 0.000823 h)^1.2 (h, L_u in ft) is about 23 m at h = 3 m, about 1 s at
80 km/h, so the default 2 s is a calm-ish, slowly varying wind. It is sampled exactly every
`GUST_STEP_S` (u[k+1] = φ u[k] + σ √(1 − φ²) n[k], φ = exp(−Δt/τ), n standard normal; u[0]
drawn from the stationary distribution) and linear between samples.
"""

from __future__ import annotations

import math
import random

from vlsd.truck import interpolate

MAX_WIND_MPS = 40.0  # `Truck`'s bound: a storm
GUST_STEP_S = 0.1
DEFAULT_TAU_S = 2.0
KINDS = "calm, head:V, tail:V or gusts:MEAN:SIGMA[:TAU]"


class GustyWind:
    """`mean_mps` plus a seeded first-order Gauss-Markov gust process (see the module).

    Called with the time since the run started (s); samples are drawn as time advances, so the
    values depend on the seed only, not on how often or in which order it is asked."""

    def __init__(
        self, mean_mps: float, sigma_mps: float, tau_s: float = DEFAULT_TAU_S, seed: int = 0
    ) -> None:
        if not (math.isfinite(mean_mps) and abs(mean_mps) <= MAX_WIND_MPS):
            raise ValueError(
                f"Expected a mean wind within +-{MAX_WIND_MPS:g} m/s, but got {mean_mps!r}."
            )
        if not (math.isfinite(sigma_mps) and 0.0 <= sigma_mps <= 10.0):
            raise ValueError(f"Expected a gust sigma in [0, 10] m/s, but got {sigma_mps!r}.")
        if not (math.isfinite(tau_s) and tau_s >= GUST_STEP_S):
            raise ValueError(
                f"Expected a gust time constant >= {GUST_STEP_S} s, but got {tau_s!r}."
            )
        self.mean_mps = float(mean_mps)
        self.sigma_mps = float(sigma_mps)
        self.tau_s = float(tau_s)
        self._rng = random.Random(f"wind:{seed}")
        self._phi = math.exp(-GUST_STEP_S / self.tau_s)
        self._kick = self.sigma_mps * math.sqrt(1.0 - self._phi * self._phi)
        self._t: list[float] = [0.0]
        self._u: list[float] = [self._rng.gauss(0.0, self.sigma_mps)]

    def __call__(self, t_s: float) -> float:
        while self._t[-1] < t_s:
            self._u.append(self._phi * self._u[-1] + self._kick * self._rng.gauss(0.0, 1.0))
            self._t.append(len(self._t) * GUST_STEP_S)
        u = interpolate(self._t, self._u, t_s)
        return max(-MAX_WIND_MPS, min(MAX_WIND_MPS, self.mean_mps + u))


def parse_wind(spec: str, seed: int = 0) -> float | GustyWind:
    """The wind of a `--wind` SPEC: a constant head wind in m/s, or a `GustyWind`."""
    text = spec.strip().lower()
    kind, _, rest = text.partition(":")
    if kind == "calm" and not rest:
        return 0.0
    try:
        values = [float(v) for v in rest.split(":")] if rest else []
    except ValueError:
        values = []
    if kind in ("head", "tail") and len(values) == 1:
        v = values[0]
        if not (math.isfinite(v) and 0.0 <= v <= MAX_WIND_MPS):
            raise ValueError(f"Expected a wind speed in [0, {MAX_WIND_MPS:g}] m/s, but got {v:g}.")
        return v if kind == "head" else -v
    if kind == "gusts" and len(values) in (2, 3):
        tau_s = values[2] if len(values) == 3 else DEFAULT_TAU_S
        return GustyWind(values[0], values[1], tau_s, seed=seed)
    raise ValueError(f"Expected a wind {KINDS} (numbers after the colons), but got {spec!r}.")


__all__ = ["GustyWind", "parse_wind"]
