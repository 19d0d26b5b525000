"""From window estimates to the published mass: activation, robust combination, convergence.

The seed paper (section 4, Figures 8-11) finds the network's error small while the truck
accelerates under pedal and large where "the gas pedal is released, and the engine brake is
used"; it suggests "a very simple logic to activate the network" from the error's distribution
over acceleration and pedal. `ActivationRule` is that logic, parameterised so its thresholds can
be set from the evaluation's figures. Its acceleration is the wheel speed's slope, and where the
accelerometer's offset is known (a grade input) also the one the force balance sees, a + g
sin(theta): what the accelerometer senses less its offset. A pull down a hill is pulled by the
grade: the wheel speed rises with little wheel force at any mass, and no estimator can tell the
mass from it (bench/grade_input.py: on such windows of the paper's T1-T3 on hills of +-3 %, the
networks that read the grade were up to 56 % off).

Combination. The used windows' estimates (the last `history` of them) are combined by their
median; the spread is the scaled median absolute deviation, 1.4826 * MAD, which estimates the
standard deviation for normal errors and ignores a minority of wild windows.

Overlap. Successive windows share most of their samples (10 s windows hopping 1 s share 90 %),
so their estimates are strongly correlated: ten windows from one 19 s stretch are not ten
measurements. Every used window enters the median (overlap does not bias a median, it only
weights the longer stretches more), but convergence counts only *distinct* windows: a window
counts when it ends at least `min_separation_s` after the last counted one. Without this the
spread of a few seconds of driving, tiny because its windows nearly coincide, would declare
convergence. The default, 3 distinct windows 4 s apart (18 s of driving at the least), was
chosen by the convergence scan of `bench/activation.py` (run it for the time to publish and the
worst published error against other separations; the README quotes its figures).

Publishing. Nothing (`mass_kg` None) until the estimate converges: at least `min_windows`
distinct windows and a spread within `max_spread_pct` of the estimate. A held value (the
last converged estimate from the state file, or the one before a loading stop) is published
with state "held" until a new estimate converges. If a converged estimate later loses its
convergence (the spread grows: the load changed unseen), its last converged value is held.

What is published (`AggregateConfig.published_from`). "network": the windows' median as above
(the paper's way). "fit": the trip fit (vlsd.tripfit: every second of its own gate in the trip,
force against the accelerometer, so grade and a steady wind stay out of the mass) once its standard
error is within `fit.max_se_pct`. "fused", the default: the fit; before it is sure, the network's
converged median where it lies within `agreement_sigmas` of the fit's uncertainty (standard error
and `fit_floor_pct` of the mass), and both weighted where both count; past agreeing, the
network's weight falls to nothing over `agreement_taper_sigmas` more, so the published mass does
not jump to the fit alone the moment the two stop agreeing. A network trained on flat
roads knows nothing of grades, and a window cannot tell a steady wind from mass: the fit says
where the network may be believed. `bench/published.py` compares the rules on tuning cycles.

A grade model. A network trained on flat roads refuses the windows on a grade (ON_GRADE); a
session may pair it with a network that reads the grade (vlsd.pipeline.grade, N4g), whose
estimate `add_window` then takes for such a window instead, where it has one (the grade known:
the accelerometer's offset estimated). Every other reason still refuses the window, and the
flat network keeps the windows it accepts: held out, it is the better of the two on the flat
(README, "N4 with N4g on the grades").

Bounds. Only a mass a truck can have, and one the model was trained for, is published:
`AggregateConfig.mass_bounds_kg`, by default (`mass_bounds`) the model's trained mass range
intersected with the truck's curb..maximum mass and widened by MASS_MARGIN (10 %) each way, for
the model's error at its range's ends. An estimate that converges outside them is refused and
counted (`Aggregator.refused["estimate_out_of_bounds"]`), and so is a held value from the state
file outside them (`"held_out_of_bounds"`): nothing is published instead.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from vlsd.pipeline.config import FEATURES
from vlsd.tripfit import FitEstimate, TripFitConfig

GRAVITY_MPS2 = 9.81
MAD_TO_SIGMA = 1.4826  # 1 / Phi^-1(3/4): MAD of a normal sample times this is its sigma

_PEDAL = FEATURES.index("pedal_pct")
_ACCEL = FEATURES.index("accel_mps2")
_SPEED = FEATURES.index("speed_mps")

STATES = ("no_estimate", "converging", "converged", "held")
# What the published mass comes from: the network's windows (the paper's way), the trip fit
# (vlsd.tripfit), or the fit with the network's median taken early where the two agree.
PUBLISHED_FROM = ("network", "fit", "fused")
MASS_MARGIN = 0.10  # the published range: the trained and the truck's mass range, +- 10 %


def mass_bounds(
    trained_kg: tuple[float, float],
    curb_mass_kg: float | None = None,
    max_mass_kg: float | None = None,
    margin: float = MASS_MARGIN,
) -> tuple[float, float]:
    """The masses that may be published: the model's trained range within the truck's
    curb..maximum mass (where known), widened by `margin` each way."""
    lo, hi = trained_kg
    if curb_mass_kg is not None:
        lo = max(lo, curb_mass_kg)
    if max_mass_kg is not None:
        hi = min(hi, max_mass_kg)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"Expected a mass range 0 < low <= high, but got {lo} and {hi}.")
    return lo * (1.0 - margin), hi * (1.0 + margin)


# The activation rule's per-window reasons, in the order of their VlsdMainRejection codes 9..12
# (vlsd.publish); `ActivationRule.accepts` tests "invalid" first.
ACTIVATION_REASONS = ("pedal_low", "accel_low", "pedal_released", "invalid")
# A window on a grade (the accelerometer against the wheel speed's slope) for a network trained
# on flat roads; VlsdMainRejection has no code left for it: 13, "other, implausible or on grade"
# (vlsd.publish).
ON_GRADE = "on_grade"


def _mean(values: np.ndarray) -> tuple[float, bool]:
    """Whether every value is finite and, where they are, `values.mean()` (float64: numpy's sum
    over the count, as its mean works it out, without its per-call cost)."""
    if not np.isfinite(values).all():
        return math.nan, False
    if values.dtype != np.float64 or not len(values):
        return float(values.mean()) if len(values) else math.nan, True
    return float(np.add.reduce(values)) / len(values), True


@dataclass(frozen=True)
class ActivationRule:
    """Which windows the estimate may use: driven on the pedal, accelerating, pedal not let go.

    `max_pedal_release_pct` bounds the largest drop of the pedal within the window (its
    maximum drawdown, percentage points), which catches a release in an otherwise pressed
    window that the mean alone lets through.
    """

    # Derived by `bench/activation.py` from N4's errors on gated windows of the tailored WLTC at
    # five masses: of the rules keeping >= 30 % of the windows, the one with the lowest worst error
    # (run it for the figures). The paper's finding: the estimate is good while the truck
    # accelerates, not when the pedal is let go.
    min_mean_pedal_pct: float = 0.0
    min_mean_accel_mps2: float = 0.15
    max_pedal_release_pct: float = 40.0
    # the grade the window's accelerometer senses beyond the wheel speed's slope, mean over the
    # window, in %: a network trained on flat roads is not used beyond it (inf: never refused;
    # no accelerometer: not checked). 0.5 % is 0.05 m/s2, above an accelerometer's offset; where
    # the pipeline knows the offset (a grade input: a pair, vlsd.session), it is taken off first.
    max_grade_pct: float = 0.5

    def __post_init__(self) -> None:
        for name in ("min_mean_pedal_pct", "min_mean_accel_mps2", "max_pedal_release_pct"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"Expected a finite {name}, but got {value}.")
        if not self.max_grade_pct > 0:  # NaN fails too
            raise ValueError(f"Expected max_grade_pct > 0, but got {self.max_grade_pct}.")
        if self.max_pedal_release_pct < 0:
            raise ValueError(
                f"Expected max_pedal_release_pct >= 0, but got {self.max_pedal_release_pct}."
            )

    def accepts(
        self,
        x: np.ndarray,
        aux: np.ndarray | None = None,
        dt_s: float = 0.1,
        offset_mps2: float = math.nan,
    ) -> str | None:
        """None if window `x` (T, F in FEATURES order, then any further input such as the
        grade; samples `dt_s` apart; `aux`: the pipeline's accelerations,
        vlsd.pipeline.windows.AUX) may be used, else the reason why not. `offset_mps2`: the
        accelerometer's offset where it is known (vlsd.pipeline.grade), taken off what it
        senses before the grade is judged; `min_mean_accel_mps2` then judges both the wheel
        speed's slope and what the accelerometer senses (a + g sin(theta)), else the slope."""
        if x.ndim != 2 or x.shape[1] < len(FEATURES) or x.shape[0] < 1:
            raise ValueError(
                f"Expected a window of shape (T, {len(FEATURES)} or more), but got {x.shape}."
            )
        pedal = x[:, _PEDAL]
        pedal_mean, pedal_finite = _mean(pedal)
        accel_mean, accel_finite = _mean(x[:, _ACCEL])
        if not (pedal_finite and accel_finite):
            return "invalid"
        if pedal_mean < self.min_mean_pedal_pct:
            return "pedal_low"
        sensed_mean, sensed_finite = math.nan, False
        if aux is not None and len(x) > 1:
            sensed_mean, sensed_finite = _mean(aux[1:, 1])
        if sensed_finite and offset_mps2 == offset_mps2:  # the offset known (not NaN)
            sensed_mean -= offset_mps2
            # also the acceleration the force balance sees: on a grade a + g sin(theta), what
            # the accelerometer senses less its offset. A pull down a hill is pulled by the
            # grade: its wheel force is near nought at any mass and tells none
            # (bench/grade_input.py)
            judged = min(accel_mean, sensed_mean)
        else:
            judged = accel_mean
        if judged < self.min_mean_accel_mps2:
            return "accel_low"
        release = float(np.maximum.reduce(np.maximum.accumulate(pedal) - pedal))
        if release > self.max_pedal_release_pct:
            return "pedal_released"
        if sensed_finite and math.isfinite(self.max_grade_pct):  # (so len(x) > 1)
            # the window's mean acceleration is its change of speed over its length (no lag)
            speed = x[:, _SPEED]
            mean_accel = float(speed[-1] - speed[0]) / ((len(x) - 1) * dt_s)
            grade_pct = 100.0 * (sensed_mean - mean_accel) / GRAVITY_MPS2
            if abs(grade_pct) > self.max_grade_pct:
                return ON_GRADE
        return None


@dataclass(frozen=True)
class AggregateConfig:
    activation: ActivationRule = field(default_factory=ActivationRule)
    min_windows: int = 3  # distinct windows needed before anything is published
    max_spread_pct: float = 2.0  # spread (robust sigma) as a share of the estimate, in %
    history: int = 40  # used windows kept (the most recent)
    loading_stop_s: float = 60.0  # standstill with the parking brake set this long: new load
    standstill_mps: float = 0.3
    min_separation_s: float = 4.0  # windows ending this far apart count as distinct
    # published only within these (kg); None: the session's default (`mass_bounds`)
    mass_bounds_kg: tuple[float, float] | None = None
    published_from: str = "fused"  # one of PUBLISHED_FROM
    fit: TripFitConfig = field(default_factory=TripFitConfig)
    # "fused": the network's converged median is published where it lies within this many of
    # the fit's uncertainty of the fit (its standard error and fit_floor_pct of the mass for
    # what the fit's model misses: the engine's torque-map error, in root sum of squares), once
    # the standard error is within agreement_max_se_pct
    agreement_sigmas: float = 1.0
    agreement_max_se_pct: float = 3.0
    # "fused": beyond agreement_sigmas, while the fit is publishable, the network still counts
    # for this many more sigmas, its weight falling linearly to nothing (0: the fit alone at
    # once). On tuning seed 16 the fit, sure by its standard error but 2 % off on the flat at
    # 6.9 t, was published alone at 1.5 sigmas from a network 0.6 % off: 2.13 %, with the taper
    # 0.63 %; seed 14 and the other conditions unchanged (3 sigmas: the head wind 1.54 -> 1.68 %)
    agreement_taper_sigmas: float = 2.0
    fit_floor_pct: float = 1.5
    # "fused": where the two agree, the network's estimate counts with its spread and this
    # share of the mass as its standard deviation, against the fit's standard error and
    # fit_floor_pct
    network_floor_pct: float = 0.5
    # "fused": while the network is taking the road's windows (its latest window used by the
    # activation rule) but has not converged yet, the fit alone waits for it until it has
    # this many seconds of the network's gate (0: it does not wait). On the flat the network is
    # the surer of the two in its first seconds (the fit's lower-gear seconds carry the torque
    # map's error); on hills its windows are refused and the fit is published as before. Tuning
    # seeds 14 and 16 (bench/published.py, 6 + 3 masses, 7 conditions): flat 0.61 -> 0.60 % and
    # 0.59 -> 0.47 %, first estimates on the flat and in wind 6-9 s later (at most 24 s of gated
    # driving), hills and grades unchanged; 25 s gave the same
    network_wait_gated_s: float = 20.0

    def __post_init__(self) -> None:
        if self.min_windows < 1 or self.history < 1:
            raise ValueError(
                f"Expected min_windows >= 1 and history >= 1, but got {self.min_windows} and "
                f"{self.history}."
            )
        if not self.max_spread_pct > 0:
            raise ValueError(f"Expected max_spread_pct > 0, but got {self.max_spread_pct}.")
        if not (self.loading_stop_s > 0 and self.standstill_mps >= 0):
            raise ValueError(
                f"Expected loading_stop_s > 0 and standstill_mps >= 0, but got "
                f"{self.loading_stop_s} and {self.standstill_mps}."
            )
        if self.min_separation_s < 0:
            raise ValueError(f"Expected min_separation_s >= 0, but got {self.min_separation_s}.")
        if self.published_from not in PUBLISHED_FROM:
            raise ValueError(
                f"Expected published_from one of {', '.join(PUBLISHED_FROM)}, but got "
                f"{self.published_from!r}."
            )
        for name in (
            "agreement_sigmas",
            "agreement_max_se_pct",
            "agreement_taper_sigmas",
            "fit_floor_pct",
            "network_floor_pct",
            "network_wait_gated_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Expected {name} >= 0, but got {value}.")
        bounds = self.mass_bounds_kg
        if bounds is not None and not (0 < bounds[0] <= bounds[1] < math.inf):
            raise ValueError(f"Expected mass bounds 0 < low <= high in kg, but got {bounds}.")


def _median(values: list[float]) -> float:
    """np.median's value of a few finite floats (the middle one, or the middle two's mean),
    without its cost per call."""
    ordered = sorted(values)
    half = len(ordered) // 2
    return ordered[half] if len(ordered) % 2 else (ordered[half - 1] + ordered[half]) / 2.0


@dataclass
class Published:
    """What the product says about the mass right now (`mass_kg` None: not available)."""

    mass_kg: float | None
    spread_kg: float | None
    windows_used: int  # used windows in the current estimate (all, overlapping or not)
    state: str  # one of STATES
    last_window_mass_kg: float | None  # the latest used window's own estimate
    t_s: float | None  # time of the latest window or observation
    distinct_windows: int = 0  # used windows ending >= min_separation_s apart
    source: str | None = None  # what the mass comes from: network, fit, both (None: nothing)
    fit_mass_kg: float | None = None  # the trip fit now, publishable or not
    fit_se_kg: float | None = None


class Aggregator:
    """Window estimates in, a published mass out. One per estimate: a loading stop or a power
    cycle (a new Aggregator given the state file's value) starts the next one."""

    def __init__(self, config: AggregateConfig | None = None, held_mass_kg: float | None = None):
        self.config = config or AggregateConfig()
        if held_mass_kg is not None and not (math.isfinite(held_mass_kg) and held_mass_kg > 0):
            raise ValueError(f"Expected a positive held mass in kg, but got {held_mass_kg}.")
        self.refused: Counter[str] = Counter()  # masses not published: out of bounds
        if held_mass_kg is not None and not self._within(held_mass_kg):
            self.refused["held_out_of_bounds"] += 1
            held_mass_kg = None
        self.held_mass_kg = held_mass_kg
        self.rejections: Counter[str] = Counter()  # activation reasons, over all estimates
        self.windows_seen = 0
        self.windows_used_total = 0
        self.loading_stops = 0
        self.last_reason: str | None = None  # the latest window's rejection (None: used)
        self.last_on_grade = False  # the latest window used the grade model's mass
        self.grade_windows = 0  # windows used with the grade model's mass
        self._t_s: float | None = None
        self._standstill_since: float | None = None
        self._stop_counted = False
        self._clear()

    def _clear(self) -> None:
        self._history: deque[tuple[float, float]] = deque(maxlen=self.config.history)
        self._combined: tuple[float | None, float | None, int] | None = None  # of _history
        self._used = 0
        self._last_mass_kg: float | None = None
        # the last value that met the publishing rule: (mass, spread, source)
        self._converged: tuple[float, float, str] | None = None
        self._fit: FitEstimate | None = None
        self._fit_ok = False  # the fit meets its own rule (TripFit.publishable)

    # -- input
    def add_window(
        self,
        t_end_s: float,
        mass_kg: float,
        x: np.ndarray,
        aux: np.ndarray | None = None,
        dt_s: float = 0.1,
        grade_mass_kg: float = math.nan,
        offset_mps2: float = math.nan,
    ) -> bool:
        """Offer one window and its estimate (`aux`, `dt_s`, `offset_mps2`:
        ActivationRule.accepts); True if the activation rule let it in. `grade_mass_kg`: a
        model's that reads the grade, taken instead (`last_on_grade`) where the window is
        refused only for its grade."""
        self.windows_seen += 1
        self._t_s = t_end_s
        reason = self.config.activation.accepts(x, aux, dt_s, offset_mps2)
        self.last_on_grade = reason == ON_GRADE and math.isfinite(grade_mass_kg)
        if self.last_on_grade:
            reason, mass_kg = None, grade_mass_kg
            self.grade_windows += 1
        if reason is None and not math.isfinite(mass_kg):
            reason = "invalid"
        self.last_reason = reason
        if reason is not None:
            self.rejections[reason] += 1
            return False
        self._history.append((t_end_s, mass_kg))
        self._combined = None
        self._used += 1
        self.windows_used_total += 1
        self._last_mass_kg = mass_kg
        combined = self._combine()
        if self.config.published_from != "fit":
            estimate = combined[0]
            if self._converges(*combined) and not self._within(estimate or 0.0):
                self.refused["estimate_out_of_bounds"] += 1
        self._note_rule(combined)
        return True

    def add_fit(self, fit: FitEstimate | None, publishable: bool) -> None:
        """The trip fit after the latest window (vlsd.tripfit) and whether it meets its rule."""
        self._fit, self._fit_ok = fit, publishable
        if (
            publishable
            and fit is not None
            and self.config.published_from != "network"
            and not self._within(fit.mass_kg)
        ):
            self.refused["fit_out_of_bounds"] += 1
        self._note_rule(self._combine())

    def _note_rule(self, combined: tuple[float | None, float | None, int]) -> None:
        now = self._rule(combined)
        if now is not None:
            self._converged = now

    def _rule(
        self, combined: tuple[float | None, float | None, int]
    ) -> tuple[float, float, str] | None:
        """(mass, spread, source) if something is publishable now (`combined`: the windows'
        `_combine()`), else None."""
        cfg = self.config
        mode = cfg.published_from
        fit = self._fit
        fit_ok = fit is not None and self._fit_ok and self._within(fit.mass_kg)
        if mode == "fit" or (mode == "fused" and fit is None):
            return (fit.mass_kg, fit.se_kg, "fit") if fit is not None and fit_ok else None
        estimate, spread, distinct = combined
        net_ok = self._meets_rule(estimate, spread, distinct)
        if mode == "network":
            return (estimate, spread, "network") if net_ok else None  # type: ignore[return-value]
        assert fit is not None
        # the fit's uncertainty: its standard error and the floor for what its model misses
        sigma_f = math.hypot(fit.se_kg, cfg.fit_floor_pct / 100 * fit.mass_kg)
        off = math.inf  # how many sigma_f the network lies from the fit
        if net_ok and fit.seconds >= cfg.fit.min_seconds and fit.se_pct <= cfg.agreement_max_se_pct:
            gap = abs((estimate or 0.0) - fit.mass_kg)
            off = gap / sigma_f if sigma_f > 0 else (0.0 if gap == 0 else math.inf)
        agree, taper = cfg.agreement_sigmas, cfg.agreement_taper_sigmas
        if off >= agree + taper or (off > agree and not fit_ok):
            # the network where the fit does not contradict it, or the fit alone
            waits = not net_ok and self._waits(fit)
            return (fit.mass_kg, fit.se_kg, "fit") if fit_ok and not waits else None
        assert estimate is not None and spread is not None
        if not fit_ok:
            return estimate, spread, "network"
        # both, weighted by their variances; each has a floor for the error its spread or
        # standard error does not show (the network's model error; the fit's driveline and
        # torque-map error, the same floor the agreement test allows it)
        var_n = spread**2 + (cfg.network_floor_pct / 100.0 * estimate) ** 2
        var_f = sigma_f**2
        w = var_f / (var_n + var_f)  # the network's weight
        if off > agree:  # past agreeing: the network's weight falls to nothing over the taper
            w *= (agree + taper - off) / taper
        spread_kg = math.sqrt(w * w * var_n + (1 - w) ** 2 * var_f)
        return w * estimate + (1 - w) * fit.mass_kg, spread_kg, "both"

    def _waits(self, fit: FitEstimate) -> bool:
        """The fit alone waits for a network (not converged yet) that is taking the road's
        windows, until the fit has `network_wait_gated_s` of gated seconds."""
        return (
            self._used > 0
            and self.last_reason is None
            and self._converged is None
            and fit.gated_seconds < self.config.network_wait_gated_s
        )

    def _within(self, mass_kg: float) -> bool:
        bounds = self.config.mass_bounds_kg
        return bounds is None or bounds[0] <= mass_kg <= bounds[1]

    def observe(self, t_s: float, speed_mps: float | None, parking_brake: float | None) -> None:
        """Held speed and parking brake at t_s (None: not known); detects loading stops."""
        if self._t_s is None or t_s >= self._t_s:
            self._t_s = t_s
        cfg = self.config
        still = (
            speed_mps is not None
            and parking_brake is not None
            and speed_mps <= cfg.standstill_mps
            and parking_brake >= 0.5
        )
        if not still:
            self._standstill_since = None
            self._stop_counted = False
            return
        since = self._standstill_since
        if since is None or t_s < since:  # a new standstill, or time went back
            self._standstill_since = t_s
            self._stop_counted = False
            return
        if not self._stop_counted and t_s - since >= cfg.loading_stop_s:
            self._stop_counted = True
            self.loading_stops += 1
            self.new_estimate()

    def new_estimate(self) -> None:
        """Forget the current estimate's windows; what was published is held until the next
        estimate converges."""
        published = self.current().mass_kg
        if published is not None:
            self.held_mass_kg = published
        self._clear()

    # -- output
    def _combine(self) -> tuple[float | None, float | None, int]:
        """Median, robust spread and the number of distinct windows in the history (worked out
        once per change of the history: the fit and `current()` ask again)."""
        if self._combined is not None:
            return self._combined
        if not self._history:
            return None, None, 0
        masses = [m for _, m in self._history]
        median = _median(masses)
        spread = MAD_TO_SIGMA * _median([abs(m - median) for m in masses])
        distinct = 0
        last: float | None = None
        separation = self.config.min_separation_s
        for t_end_s, _ in self._history:  # greedy, in arrival order
            if last is None or t_end_s - last >= separation or t_end_s < last:
                distinct += 1
                last = t_end_s
        self._combined = median, spread, distinct
        return self._combined

    def _converges(self, estimate: float | None, spread: float | None, distinct: int) -> bool:
        if estimate is None or spread is None or estimate <= 0:
            return False
        cfg = self.config
        return distinct >= cfg.min_windows and spread <= cfg.max_spread_pct / 100.0 * estimate

    def _meets_rule(self, estimate: float | None, spread: float | None, distinct: int) -> bool:
        """Converged, and within the bounds: publishable."""
        return self._converges(estimate, spread, distinct) and self._within(float(estimate or 0))

    def current(self) -> Published:
        combined = self._combine()
        distinct = combined[2]
        mass_kg, spread_kg, source = None, None, None
        now = self._rule(combined)
        if now is not None:
            state = "converged"
            mass_kg, spread_kg, source = now
        elif self._converged is not None:  # was converged; no longer meets the rule
            state = "held"
            mass_kg, spread_kg, source = self._converged
        elif self.held_mass_kg is not None:
            state, mass_kg = "held", self.held_mass_kg
        else:
            fitting = self._fit is not None and self.config.published_from != "network"
            state = "converging" if self._used or fitting else "no_estimate"
        fit = self._fit
        return Published(
            mass_kg=mass_kg,
            spread_kg=spread_kg,
            windows_used=self._used,
            state=state,
            last_window_mass_kg=self._last_mass_kg,
            t_s=self._t_s,
            distinct_windows=distinct,
            source=source,
            fit_mass_kg=fit.mass_kg if fit is not None else None,
            fit_se_kg=fit.se_kg if fit is not None else None,
        )


__all__ = [
    "ACTIVATION_REASONS",
    "PUBLISHED_FROM",
    "MASS_MARGIN",
    "ON_GRADE",
    "ActivationRule",
    "AggregateConfig",
    "Aggregator",
    "Published",
    "STATES",
    "mass_bounds",
]
