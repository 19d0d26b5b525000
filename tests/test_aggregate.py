"""Aggregation: activation rule, robust combination, convergence, held values, loading stops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlsd.aggregate import ActivationRule, AggregateConfig, Aggregator, mass_bounds
from vlsd.pipeline import FEATURES

# The thresholds these synthetic windows were built around (the shipped default is derived from
# the evaluation, bench/activation.py); the mechanics under test do not depend on them.


def network_config(**settings: object) -> AggregateConfig:
    """The paper's way: the network's windows alone (what these tests are about)."""
    return AggregateConfig(published_from="network", **settings)  # type: ignore[arg-type]


RULE = ActivationRule(min_mean_pedal_pct=30.0, min_mean_accel_mps2=0.05, max_pedal_release_pct=20.0)

T = 100
PEDAL = FEATURES.index("pedal_pct")
ACCEL = FEATURES.index("accel_mps2")


def window(pedal_pct: float = 60.0, accel_mps2: float = 0.3) -> np.ndarray:
    x = np.zeros((T, len(FEATURES)))
    x[:, FEATURES.index("speed_mps")] = 20.0
    x[:, FEATURES.index("engine_speed_rpm")] = 1400.0
    x[:, FEATURES.index("engine_torque_nm")] = 800.0
    x[:, PEDAL] = pedal_pct
    x[:, ACCEL] = accel_mps2
    return x


GOOD = window()


def feed(agg: Aggregator, masses: list[float], t0_s: float = 0.0, step_s: float = 1.0) -> None:
    for k, mass in enumerate(masses):
        assert agg.add_window(t0_s + k * step_s, mass, GOOD)


# -- activation
def test_activation_accepts_a_pressed_accelerating_window() -> None:
    assert RULE.accepts(GOOD) is None


def test_activation_reasons() -> None:
    rule = RULE
    assert rule.accepts(window(pedal_pct=10.0)) == "pedal_low"
    assert rule.accepts(window(accel_mps2=-0.2)) == "accel_low"
    released = window(pedal_pct=80.0)
    released[60:, PEDAL] = 40.0  # mean 64 %, but let go by 40 points
    assert rule.accepts(released) == "pedal_released"
    pressed_later = window(pedal_pct=40.0)
    pressed_later[60:, PEDAL] = 80.0  # rising pedal is no release
    assert rule.accepts(pressed_later) is None
    bad = window()
    bad[5, ACCEL] = math.nan
    assert rule.accepts(bad) == "invalid"


def test_activation_thresholds_are_parameters() -> None:
    x = window(pedal_pct=25.0, accel_mps2=0.02)
    assert RULE.accepts(x) == "pedal_low"
    assert ActivationRule(min_mean_pedal_pct=20.0, min_mean_accel_mps2=0.0).accepts(x) is None


def test_activation_refuses_a_wrong_shape() -> None:
    with pytest.raises(ValueError, match="Expected a window of shape"):
        RULE.accepts(np.zeros((T, 3)))


def test_rejections_are_counted_and_not_used() -> None:
    agg = Aggregator(network_config(activation=RULE))
    assert not agg.add_window(1.0, 9000.0, window(pedal_pct=0.0))
    assert not agg.add_window(2.0, 9000.0, window(pedal_pct=0.0))
    assert not agg.add_window(3.0, 9000.0, window(accel_mps2=0.0))
    assert not agg.add_window(4.0, math.nan, GOOD)
    assert agg.rejections == {"pedal_low": 2, "accel_low": 1, "invalid": 1}
    assert agg.last_reason == "invalid"
    assert agg.current().windows_used == 0
    assert agg.current().state == "no_estimate"


# -- convergence
def test_not_available_until_three_distinct_windows() -> None:
    agg = Aggregator(network_config(activation=RULE, min_windows=3, min_separation_s=10.0))
    assert agg.current().mass_kg is None
    assert agg.current().state == "no_estimate"
    rng = np.random.default_rng(1)
    masses = list(9000.0 + rng.normal(0.0, 20.0, 21))
    feed(agg, masses[:20])  # t = 0..19 s: distinct at 0 and 10 only
    p = agg.current()
    assert (p.mass_kg, p.state, p.windows_used, p.distinct_windows) == (
        None,
        "converging",
        20,
        2,
    )
    assert p.last_window_mass_kg == pytest.approx(masses[19])
    agg.add_window(20.0, masses[20], GOOD)  # the third window sharing no sample
    p = agg.current()
    assert p.state == "converged"
    assert p.distinct_windows == 3
    assert p.mass_kg == pytest.approx(float(np.median(masses)))
    assert p.spread_kg is not None and 5.0 < p.spread_kg < 60.0
    assert p.t_s == 20.0


def test_overlapping_windows_alone_never_converge() -> None:
    agg = Aggregator(network_config(activation=RULE, min_windows=3, min_separation_s=10.0))
    feed(agg, [9000.0] * 10, step_s=1.0)  # ten windows, all within one 19 s stretch
    assert agg.current().state == "converging"
    assert agg.current().mass_kg is None


def test_wide_spread_is_not_published() -> None:
    masses = [8000.0, 10000.0, 9000.0, 8500.0, 9500.0] * 2  # robust sigma 740 kg, 8 % of 9000
    agg = Aggregator(network_config(activation=RULE, max_spread_pct=2.0, min_separation_s=1.0))
    for k, mass in enumerate(masses):
        agg.add_window(float(k), mass, GOOD)
        assert agg.current().state == "converging" and agg.current().mass_kg is None
    assert agg.current().spread_kg is None
    loose = Aggregator(network_config(activation=RULE, max_spread_pct=10.0, min_separation_s=1.0))
    feed(loose, masses)
    assert loose.current().state == "converged"
    assert loose.current().spread_kg == pytest.approx(1.4826 * 500.0)


def test_median_ignores_a_minority_of_wild_windows() -> None:
    agg = Aggregator(network_config(activation=RULE, min_separation_s=1.0))
    feed(agg, [9000.0, 9010.0, 8990.0, 20000.0, 9005.0, 1000.0, 8995.0])
    p = agg.current()
    assert p.state == "converged"
    assert p.mass_kg == pytest.approx(9000.0)
    assert p.spread_kg == pytest.approx(1.4826 * 10.0)  # MAD of the seven is 10 kg


def test_history_keeps_the_most_recent_windows() -> None:
    agg = Aggregator(network_config(activation=RULE, history=5, min_separation_s=1.0))
    feed(agg, [7000.0] * 10 + [9000.0] * 5)
    p = agg.current()
    assert p.mass_kg == pytest.approx(9000.0)
    assert p.windows_used == 15


def test_lost_convergence_holds_the_last_converged_value() -> None:
    agg = Aggregator(network_config(activation=RULE, history=6, min_separation_s=1.0))
    feed(agg, [9000.0] * 6)
    assert agg.current().state == "converged"
    feed(agg, [7000.0, 11000.0, 7000.0], t0_s=10.0)  # spread blows up: load changed unseen
    p = agg.current()
    assert p.state == "held"
    assert p.mass_kg == pytest.approx(9000.0)


# -- held values and new estimates
def test_held_value_until_a_new_estimate_converges() -> None:
    agg = Aggregator(network_config(activation=RULE, min_separation_s=10.0), held_mass_kg=8000.0)
    p = agg.current()
    assert (p.mass_kg, p.state, p.spread_kg) == (8000.0, "held", None)
    feed(agg, [10000.0] * 11)  # two distinct windows: not yet
    assert agg.current().state == "held"
    assert agg.current().mass_kg == 8000.0
    feed(agg, [10000.0] * 10, t0_s=11.0)
    assert agg.current().state == "converged"
    assert agg.current().mass_kg == pytest.approx(10000.0)


def test_held_value_must_be_a_mass() -> None:
    with pytest.raises(ValueError, match="positive held mass"):
        Aggregator(held_mass_kg=-5.0)


def test_new_estimate_holds_what_was_published() -> None:
    agg = Aggregator(network_config(activation=RULE, min_separation_s=1.0))
    feed(agg, [9000.0] * 4)
    agg.new_estimate()
    p = agg.current()
    assert (p.state, p.mass_kg, p.windows_used) == ("held", 9000.0, 0)
    agg2 = Aggregator(network_config(activation=RULE, min_separation_s=1.0))
    agg2.new_estimate()  # nothing published: nothing to hold
    assert agg2.current().state == "no_estimate"


def stand(agg: Aggregator, t0_s: float, seconds: float, parking_brake: float | None = 1.0) -> None:
    for k in range(int(seconds * 10) + 1):
        agg.observe(t0_s + k * 0.1, 0.0, parking_brake)


def test_loading_stop_starts_a_new_estimate() -> None:
    agg = Aggregator(network_config(activation=RULE, min_separation_s=1.0, loading_stop_s=60.0))
    feed(agg, [9000.0] * 5)
    stand(agg, 100.0, 61.0)
    assert agg.loading_stops == 1
    p = agg.current()
    assert (p.state, p.mass_kg, p.windows_used) == ("held", 9000.0, 0)
    stand(agg, 161.1, 100.0)  # the same stop goes on: still one
    assert agg.loading_stops == 1
    agg.observe(300.0, 15.0, 0.0)  # drives off
    feed(agg, [11000.0] * 5, t0_s=310.0)
    p = agg.current()
    assert (p.state, p.mass_kg) == ("converged", pytest.approx(11000.0))


def test_short_stops_and_stops_without_parking_brake_keep_the_estimate() -> None:
    agg = Aggregator(network_config(activation=RULE, min_separation_s=1.0, loading_stop_s=60.0))
    feed(agg, [9000.0] * 5)
    stand(agg, 100.0, 50.0)  # traffic light, parking brake set: too short
    agg.observe(150.5, 10.0, 0.0)
    stand(agg, 200.0, 120.0, parking_brake=0.0)  # long wait on the service brake
    stand(agg, 400.0, 120.0, parking_brake=None)  # parking brake not known
    for k in range(1300):  # speed not known
        agg.observe(600.0 + k * 0.1, None, 1.0)
    assert agg.loading_stops == 0
    assert agg.current().state == "converged"
    assert agg.current().windows_used == 5


def test_publishable_bounds_are_the_trained_and_the_trucks_range_with_a_margin() -> None:
    assert mass_bounds((6800.0, 10800.0)) == pytest.approx((6120.0, 11880.0))
    assert mass_bounds((6000.0, 14000.0), 6800.0, 11990.0) == pytest.approx((6120.0, 13189.0))
    with pytest.raises(ValueError, match="Expected a mass range"):
        mass_bounds((10800.0, 6800.0))


def test_an_estimate_outside_the_bounds_is_refused_and_counted() -> None:
    """Constant nonsense that passes the gate and converges below the curb mass (4,597 kg on
    a 6,800 kg truck) is not published."""
    agg = Aggregator(network_config(mass_bounds_kg=(6120.0, 11880.0)))
    feed(agg, [4597.0] * 12, step_s=5.0)
    assert agg.current().mass_kg is None
    assert agg.refused["estimate_out_of_bounds"] > 0
    feed(agg, [9000.0] * 40, t0_s=100.0, step_s=5.0)  # a real estimate then converges
    assert agg.current().mass_kg == pytest.approx(9000.0)


@pytest.mark.parametrize("held", [1e300, 4000.0])
def test_a_held_value_outside_the_bounds_is_not_published(held: float) -> None:
    agg = Aggregator(network_config(mass_bounds_kg=(6120.0, 11880.0)), held_mass_kg=held)
    assert agg.current().mass_kg is None and agg.current().state == "no_estimate"
    assert agg.refused["held_out_of_bounds"] == 1
    inside = Aggregator(network_config(mass_bounds_kg=(6120.0, 11880.0)), held_mass_kg=9000.0)
    assert inside.current().mass_kg == 9000.0
