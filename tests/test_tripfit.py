"""The trip fit (vlsd.tripfit) and how the aggregator publishes it (published_from)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlsd.aggregate import ActivationRule, AggregateConfig, Aggregator
from vlsd.pipeline.config import FEATURES, gear_rpm_per_mps
from vlsd.tripfit import FitEstimate, TripFit, TripFitConfig, _solved, _Sums
from vlsd.truck import REFERENCE_TRUCK

DT = 0.1
G = REFERENCE_TRUCK.gravity_mps2


def _torque_for(fit: TripFit, force_n: np.ndarray, speed: np.ndarray, rpm: np.ndarray):
    """Engine torque that gives `force_n` of net force (the driveline model inverted)."""
    grid = np.linspace(-400.0, 2500.0, 5801)
    out = np.empty_like(force_n)
    for i, (f, v, n) in enumerate(zip(force_n, speed, rpm, strict=True)):
        forces = fit.model.net_force_n(np.full_like(grid, v), np.full_like(grid, n), grid)
        out[i] = np.interp(f, forces, grid)
    return out


def _drive(
    mass_kg,
    seconds=400,
    grade_pct=3.0,
    wind_force_n=0.0,
    offset=0.0,
    seed=0,
    head_wind_mps=0.0,
    pulls=False,
    cruise=False,
):
    """Gated samples of a truck on rolling hills: rows in FEATURES order and (wheel slope,
    accelerometer) — the balance of vlsd.tripfit exactly, plus sensor noise. A head wind adds
    its drag beyond the still air's, rho CdA (w v + w^2 / 2). `pulls`: 20-s pulls from 18 m/s
    whose acceleration falls as the speed rises, as a truck's does (the braking and the gear
    changes between them are what the gate leaves out)."""
    rng = np.random.default_rng(seed)
    fit = TripFit()
    n = int(seconds / DT)
    t = np.arange(n) * DT
    if pulls:
        into = t % 20.0
        a = 0.55 - 0.02 * into + 0.1 * np.sin(2 * np.pi * t / 7.0)
        per = round(20.0 / DT)
        speed = np.concatenate([18.0 + np.cumsum(a[k : k + per]) * DT for k in range(0, n, per)])
    else:
        a = 0.25 * np.sin(2 * np.pi * t / 37.0) + 0.1 * np.sin(2 * np.pi * t / 11.0)
        if cruise:  # a constant speed: only the grade varies
            a = np.zeros(n)
        speed = 22.0 + np.cumsum(a) * DT
    sin_grade = grade_pct / 100.0 * np.sin(2 * np.pi * t / 45.0)
    p = REFERENCE_TRUCK
    rpm = speed * gear_rpm_per_mps(p.gear_ratios, p.final_drive, p.wheel_radius_m)[p.top_gear - 1]
    mu = 0.006
    rho_cda = p.air_density_kgpm3 * p.cda_m2
    wind_force_n = wind_force_n + rho_cda * head_wind_mps * (speed + head_wind_mps / 2.0)
    force = fit.model.m_rot * a + mass_kg * (a + G * sin_grade + G * mu) + wind_force_n
    torque = _torque_for(fit, force, speed, rpm)
    x = np.zeros((n, len(FEATURES)))
    x[:, FEATURES.index("speed_mps")] = speed
    x[:, FEATURES.index("accel_mps2")] = a
    x[:, FEATURES.index("engine_speed_rpm")] = rpm
    x[:, FEATURES.index("engine_torque_nm")] = torque
    x[:, FEATURES.index("pedal_pct")] = 50.0
    aux = np.stack([a, a + G * sin_grade + offset + rng.normal(0.0, 0.05, n)], axis=1)
    return t, x, aux


def _feed(fit: TripFit, t, x, aux, gated=True):
    for k in range(len(t)):
        fit.add_sample(float(t[k]), (*x[k].tolist(), *aux[k].tolist()), gated)


def test_sums_recover_an_exact_line() -> None:
    sums = _Sums()
    for s in np.linspace(-0.5, 0.5, 50):
        z = np.array((s, 1.0))
        sums.add(z, z, 9000.0 * s + 700.0)
    solved = sums.solve()
    assert solved is not None
    m, d, se = solved
    assert m == pytest.approx(9000.0)
    assert d == pytest.approx(700.0)
    assert se == pytest.approx(0.0, abs=1e-3)


def test_many_states_solve_each_as_alone() -> None:
    """States side by side (the bulk path's estimates) solve exactly as each alone, a nearly
    singular one (numpy's LU) and an undetermined one among them."""
    rng = np.random.default_rng(3)
    states = []
    for kind in ("plain", "three", "near_singular", "too_few", "plain"):
        sums = _Sums(3 if kind == "three" else 2)
        for _ in range(2 if kind == "too_few" else 40):
            s = rng.normal(0.0, 0.3)
            z = (s, 1.0) if kind != "near_singular" else (1e-9 * s + 1.0, 1.0)
            z = (s, rng.uniform(15, 25), 1.0) if kind == "three" else z
            sums.add(z, z, 9000.0 * z[0] + 500.0 + rng.normal(0.0, 100.0))
        states.append(sums)
    for k in (2, 3):
        mine = [s for s in states if s.k == k]
        columns = mine[0].columns()
        for other in mine[1:]:
            one = other.columns()
            columns = type(columns)(
                k,
                *(
                    np.concatenate([getattr(columns, f), getattr(one, f)])
                    for f in ("n", "za", "zz", "aa", "zy", "ay", "yy")
                ),
            )
        ok, slope, intercept, se = _solved(columns)
        for j, sums in enumerate(mine):
            alone = sums.solve()
            got = (float(slope[j]), float(intercept[j]), float(se[j])) if ok[j] else None
            assert got == alone
    assert states[3].solve() is None  # two observations of a two-term fit
    assert states[0].solve() is not None and states[2].solve() is not None


def test_hills_wind_and_accelerometer_offset_move_only_the_intercept() -> None:
    t, x, aux = _drive(9400.0, wind_force_n=800.0, offset=0.05)
    fit = TripFit()
    _feed(fit, t, x, aux)
    est = fit.estimate()
    assert est is not None and est.source == "accelerometer"
    assert est.mass_kg == pytest.approx(9400.0, rel=0.01)
    # the intercept holds wind, rolling resistance and the offset: 800 + m (g mu - offset)
    assert est.intercept_n == pytest.approx(800.0 + 9400.0 * (G * 0.006 - 0.05), abs=150.0)
    assert fit.publishable(est)


def test_at_a_constant_speed_over_hills_the_grade_alone_tells_the_mass() -> None:
    # the wheel speed's slope is zero throughout; the instrument's grade (the previous second's
    # accelerometer minus wheel slope) still moves with the accelerometer, not with its noise
    t, x, aux = _drive(9400.0, cruise=True, offset=0.05, wind_force_n=500.0)
    fit = TripFit(config=TripFitConfig(speed_term=False))
    _feed(fit, t, x, aux)
    est = fit.estimate()
    assert est is not None and est.source == "accelerometer"
    assert est.mass_kg == pytest.approx(9400.0, rel=0.01)
    assert fit.publishable(est)


def test_the_speed_term_takes_a_steady_winds_share_of_the_drag() -> None:
    # in pulls on a flat road the acceleration falls as the speed rises, so a wind's drag, which
    # goes with the speed, leans on the slope unless the fit has a term in the speed
    masses: dict[tuple[float, bool], float] = {}
    for wind in (0.0, -5.0, 5.0):  # still air, 5 m/s tail and head wind
        t, x, aux = _drive(9400.0, grade_pct=0.0, head_wind_mps=wind, pulls=True)
        for term in (False, True):
            fit = TripFit(config=TripFitConfig(speed_term=term))
            _feed(fit, t, x, aux)
            est = fit.estimate()
            assert est is not None
            masses[wind, term] = est.mass_kg
    # with the term, the wind's drag (linear in the speed, plus a constant) drops out exactly
    assert masses[-5.0, True] == pytest.approx(masses[0.0, True], rel=1e-6)
    assert masses[5.0, True] == pytest.approx(masses[0.0, True], rel=1e-6)
    assert masses[0.0, True] == pytest.approx(9400.0, rel=0.015)
    # without it, a 5 m/s wind moves the mass by more than 3 %
    assert abs(masses[-5.0, False] - 9400.0) > 0.03 * 9400.0
    assert abs(masses[5.0, False] - 9400.0) > 0.03 * 9400.0


def test_the_speed_term_waits_for_its_seconds() -> None:
    # short of speed_term_seconds: the intercept-only fit, whatever speed_term says; then the term's
    needed = TripFitConfig().speed_term_seconds
    t, x, aux = _drive(9400.0, seconds=200, head_wind_mps=5.0, pulls=True)
    on, off = TripFit(), TripFit(config=TripFitConfig(speed_term=False))
    short = round((needed - 5) / DT)
    for fit in (on, off):
        _feed(fit, t[:short], x[:short], aux[:short])
    a, b = on.estimate(), off.estimate()
    assert a is not None and b is not None and a.seconds < needed
    assert a.mass_kg == b.mass_kg
    for fit in (on, off):
        _feed(fit, t[short:], x[short:], aux[short:])
    a, b = on.estimate(), off.estimate()
    assert a is not None and b is not None and a.seconds >= needed
    assert a.mass_kg != b.mass_kg


def test_whole_seconds_of_light_gears_at_speed_only() -> None:
    t, x, aux = _drive(8000.0, seconds=60)
    fit = TripFit()
    _feed(fit, t, x, aux)
    assert fit.seconds == 60
    # a missing sample every 1.5 s: each run of 14 gives one second, its last 4 samples none
    kept = np.arange(len(t)) % 15 != 14
    fit = TripFit()
    _feed(fit, t[kept], x[kept], aux[kept])
    assert fit.seconds == 40
    # below the fit's speed (30 km/h): none
    slow = x.copy()
    slow[:, FEATURES.index("speed_mps")] = 8.0
    fit = TripFit()
    _feed(fit, t, slow, aux)
    assert fit.seconds == 0
    # the engine turning as in 2nd gear, whose rotating parts weigh 5.7 t (over 20 % of the
    # curb mass): none; in 4th (1.1 t) they count
    p = REFERENCE_TRUCK
    per_mps = gear_rpm_per_mps(p.gear_ratios, p.final_drive, p.wheel_radius_m)
    assert TripFit().gears == (4, 5, 6)
    for gear, seconds in ((2, 0), (4, 60)):
        geared = x.copy()
        geared[:, FEATURES.index("engine_speed_rpm")] = per_mps[gear - 1] * x[:, 0]
        fit = TripFit()
        _feed(fit, t, geared, aux)
        assert fit.seconds == seconds


def test_without_accelerometer_the_wheel_fit_is_used() -> None:
    t, x, aux = _drive(8000.0, grade_pct=0.0)
    aux[:, 1] = math.nan  # no VDC2 on this truck
    fit = TripFit()
    _feed(fit, t, x, aux)
    est = fit.estimate()
    assert est is not None and est.source == "wheel"
    assert est.mass_kg == pytest.approx(8000.0, rel=0.02)


def test_without_accelerometer_the_fit_reads_the_settled_gated_seconds_only() -> None:
    t, x, aux = _drive(8000.0, grade_pct=0.0, seconds=60)
    aux[:, 1] = math.nan
    ungated = TripFit()
    _feed(ungated, t, x, aux, gated=False)  # a lower gear, say: the accelerometer's fit only
    assert ungated.seconds == 60 and ungated.estimate() is None
    gated = TripFit()
    _feed(gated, t, x, aux)
    est = gated.estimate()
    # the first two seconds after the gate opened are the shift's in the wheel speed's slope
    assert est is not None and est.source == "wheel" and est.seconds == 58
    assert TripFitConfig().wheel_settle_s == 2.0


def test_the_fit_waits_for_seconds_of_the_networks_gate_where_asked() -> None:
    """`min_gated_seconds` (10 by default): seconds the network's gate did not pass (a lower
    gear, say) make the fit sure but not publishable; it is once enough settled gated seconds
    come in."""
    t, x, aux = _drive(9000.0, seconds=300)
    lower = TripFit(config=TripFitConfig(min_gated_seconds=0))
    waiting = TripFit(config=TripFitConfig(min_gated_seconds=20))
    for fit in (lower, waiting):
        _feed(fit, t, x, aux, gated=False)
    sure = lower.estimate()
    assert sure is not None and sure.gated_seconds == 0 and lower.publishable(sure)
    assert not waiting.publishable(waiting.estimate())
    more = _drive(9000.0, seconds=30, seed=1)
    _feed(waiting, more[0] + 400.0, *more[1:])  # after a gap: 2 s to settle, then 28 s
    est = waiting.estimate()
    assert est is not None and est.gated_seconds == 28 and waiting.publishable(est)


def test_reset_forgets_the_load() -> None:
    t, x, aux = _drive(8000.0, seconds=100)
    fit = TripFit(config=TripFitConfig(min_seconds=20))
    _feed(fit, t, x, aux)
    assert fit.estimate() is not None
    fit.reset()
    assert fit.estimate() is None


def _two_loads(first_kg: float, second_kg: float, config: TripFitConfig | None = None):
    """A fit over 200 s at `first_kg`, a new load, then 60 s at `second_kg` (other noise): the
    estimate after each of the second load's seconds."""
    fit = TripFit(config=config)
    _feed(fit, *_drive(first_kg, seconds=200, seed=1))
    fit.new_load()
    t, x, aux = _drive(second_kg, seconds=60, seed=2)
    out = []
    for k in range(len(t)):
        seconds = fit.seconds
        fit.add_sample(float(t[k]), (*x[k].tolist(), *aux[k].tolist()))
        if fit.seconds != seconds:
            out.append(fit.estimate())
    return fit, out


CARRY = TripFitConfig(carry_sigmas=2.0)


def test_a_new_load_that_agrees_takes_the_earlier_seconds_back() -> None:
    fit, out = _two_loads(9000.0, 9000.0, CARRY)
    assert len(out) == fit.seconds == 60  # one estimate per second of the new load
    # (a fit's seconds: the grade instrument's fit has one fewer per load than there are)
    merged = [e is not None and e.seconds > 60 for e in out]
    first = merged.index(True)
    # not before the new load's own fit can tell, and from then on every second before counts
    assert first + 1 >= CARRY.min_seconds
    assert all(merged[first:])
    last = out[-1]
    assert last is not None and last.seconds >= 258
    assert last.mass_kg == pytest.approx(9000.0, rel=0.01)
    assert fit.publishable(last)
    # with carry_sigmas 0 the new load starts afresh
    _, alone = _two_loads(9000.0, 9000.0, TripFitConfig(carry_sigmas=0.0))
    assert all(e is None or e.seconds <= 60 for e in alone)


def test_a_new_load_that_differs_forgets_the_earlier_seconds() -> None:
    fit, out = _two_loads(7000.0, 10000.0, CARRY)
    assert all(e is None or e.seconds <= 60 for e in out)
    last = out[-1]
    assert last is not None and last.mass_kg == pytest.approx(10000.0, rel=0.02)


GOOD = np.tile([22.0, 0.3, 1400.0, 800.0, 60.0], (100, 1))


def _fit(mass, se, seconds=100):
    return FitEstimate(mass, se, seconds, "accelerometer", 0.0)


def _network(agg: Aggregator, mass: float, n: int = 5) -> None:
    for k in range(n):
        agg.add_window(10.0 * k, mass + (-1) ** k * 5.0, GOOD)


RULE = ActivationRule(min_mean_accel_mps2=-10.0)


def test_fused_takes_the_network_only_where_the_fit_agrees() -> None:
    agg = Aggregator(AggregateConfig(activation=RULE))
    _network(agg, 9000.0)
    assert agg.current().mass_kg is None  # no fit yet: the network alone is never published
    agg.add_fit(_fit(9100.0, 250.0), publishable=False)  # agrees (within 2 sigma), not yet sure
    p = agg.current()
    assert (p.mass_kg, p.source) == (pytest.approx(9000.0, abs=10.0), "network")
    agg.add_fit(_fit(10500.0, 300.0), publishable=False)  # contradicts: nothing new published
    p = agg.current()
    assert (p.state, p.source) == ("held", "network")
    agg.add_fit(_fit(10500.0, 60.0), publishable=True)  # the fit, sure and contradicting
    p = agg.current()
    assert (p.mass_kg, p.source, p.state) == (10500.0, "fit", "converged")


def test_fused_weighs_both_where_they_agree() -> None:
    agg = Aggregator(AggregateConfig(activation=RULE))
    _network(agg, 9000.0)
    agg.add_fit(_fit(9060.0, 60.0), publishable=True)
    p = agg.current()
    assert p.source == "both"
    assert 9000.0 < (p.mass_kg or 0.0) < 9060.0
    # the fit's variance counts its floor (fit_floor_pct 1.5 %: the torque-map error its standard
    # error does not show), the network's its own (0.5 %): the network's median (9,005 kg)
    # weighs 0.92, so the mix is 9,009.6 kg (by the standard error alone it would be 9,024.8)
    assert (p.mass_kg or 0.0) == pytest.approx(9009.6, abs=0.5)


def test_the_taper_takes_the_network_out_smoothly_as_the_fit_moves_away() -> None:
    def published(fit_kg: float, taper: float) -> tuple[float, str | None]:
        agg = Aggregator(AggregateConfig(activation=RULE, agreement_taper_sigmas=taper))
        _network(agg, 9000.0)  # the network's median: 9,005 kg
        agg.add_fit(_fit(fit_kg, 60.0), publishable=True)
        p = agg.current()
        assert p.mass_kg is not None
        return p.mass_kg, p.source

    fits = np.arange(9005.0, 9800.0, 5.0)  # from agreeing to 5 of the fit's sigmas off
    for taper, most_step in ((0.0, 100.0), (2.0, 15.0)):
        values = [published(f, taper) for f in fits]
        steps = np.abs(np.diff([m for m, _ in values]))
        # without a taper the fit is published alone the moment it stops agreeing (a jump
        # of some 130 kg here); with one, it moves by at most three times the fit's 5-kg steps
        assert (steps.max() > most_step) == (taper == 0.0)
        assert values[-1] == (fits[-1], "fit")  # far off: the fit alone either way
        assert values[0][1] == "both"


def test_the_fit_alone_waits_for_a_network_taking_the_roads_windows() -> None:
    def gated_fit(mass: float, gated: int) -> FitEstimate:
        return FitEstimate(mass, 40.0, 100, "accelerometer", 0.0, gated_seconds=gated)

    flat_aux = np.zeros((len(GOOD), 2))  # a steady speed, the accelerometer sensing no grade
    hill_aux = flat_aux + [0.0, 0.3]  # 3 % of grade: a flat-road network's windows refused
    for waits in (0.0, 20.0):
        agg = Aggregator(AggregateConfig(activation=RULE, network_wait_gated_s=waits))
        assert agg.add_window(10.0, 9000.0, GOOD, flat_aux)  # one window: not converged
        agg.add_fit(gated_fit(9300.0, 12), publishable=True)
        assert agg.current().mass_kg == (None if waits else 9300.0)
        agg.add_fit(gated_fit(9300.0, 20), publishable=True)  # waited long enough
        assert (agg.current().mass_kg, agg.current().source) == (9300.0, "fit")
    # on a hill the network's latest window is refused for its grade: the fit does not wait
    agg = Aggregator(AggregateConfig(activation=RULE, network_wait_gated_s=20.0))
    agg.add_window(10.0, 9000.0, GOOD, flat_aux)
    assert not agg.add_window(14.0, 9000.0, GOOD, hill_aux)
    assert agg.last_reason == "on_grade"
    agg.add_fit(gated_fit(9300.0, 12), publishable=True)
    assert agg.current().mass_kg == 9300.0


def test_published_from_network_and_fit_ignore_the_other() -> None:
    net = Aggregator(AggregateConfig(activation=RULE, published_from="network"))
    fit = Aggregator(AggregateConfig(activation=RULE, published_from="fit"))
    for agg in (net, fit):
        _network(agg, 9000.0)
        agg.add_fit(_fit(10000.0, 50.0), publishable=True)
    assert (net.current().mass_kg, net.current().source) == (pytest.approx(9000, abs=10), "network")
    assert (fit.current().mass_kg, fit.current().source) == (10000.0, "fit")


def test_fit_outside_the_bounds_is_refused_and_counted() -> None:
    agg = Aggregator(AggregateConfig(activation=RULE, mass_bounds_kg=(6000.0, 12000.0)))
    agg.add_fit(_fit(15000.0, 50.0), publishable=True)
    assert agg.current().mass_kg is None
    assert agg.refused["fit_out_of_bounds"] == 1


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="published_from"):
        AggregateConfig(published_from="lstm")
    with pytest.raises(ValueError, match="max_se_pct"):
        TripFitConfig(max_se_pct=0.0)
    with pytest.raises(ValueError, match="carry_sigmas"):
        TripFitConfig(carry_sigmas=-1.0)


def test_a_calibrations_fit_gain_is_the_fits_own_correction(tmp_path) -> None:
    from vlsd.calibration import Calibration, Trip, fit_gain, load_calibration, save_calibration

    t, x, aux = _drive(9000.0, seconds=200)
    raw, own = TripFit(), TripFit(calibration=Calibration(torque_gain=1.2, fit_gain=1.05))
    for fit in (raw, own):
        _feed(fit, t, x, aux)
    a, b = raw.estimate(), own.estimate()
    assert a is not None and b is not None
    # the network's torque gain is not applied to the fit where it has a gain of its own
    assert b.mass_kg == pytest.approx(1.05 * a.mass_kg, rel=1e-12)
    assert b.se_kg == pytest.approx(1.05 * a.se_kg, rel=1e-12)

    def trip(mass, fitted):
        return Trip("t", mass, np.zeros((0, 1, 1)), np.zeros(0), 0, fitted)

    # trips whose fit reads 4 % high: the gain takes it back; no fit anywhere: no gain
    assert fit_gain([trip(7000.0, 7280.0), trip(9000.0, 9360.0)]) == pytest.approx(1 / 1.04)
    assert fit_gain([trip(7000.0, None)]) is None
    assert fit_gain([trip(7000.0, 14000.0)]) is None  # not plausible: not a calibration
    path = tmp_path / "truck.cal.yaml"
    save_calibration(path, Calibration(fit_gain=0.97))
    assert load_calibration(path).fit_gain == pytest.approx(0.97)
    save_calibration(path, Calibration())
    assert load_calibration(path).fit_gain is None


def test_an_accelerometer_averaged_over_each_period_is_centred_on_the_tick() -> None:
    """The pipeline gives the fit each sample period's mean of the accelerometer, which lags the
    sample's force by half a period; the wheel speed's slope, the instrument, lags by half a
    second. Uncentred that lag moves the mass (here 1.4 % from the fit on the tick's own
    accelerometer); `sensed_period_mean` takes it back (this sample's and the next's mean)."""
    n = int(400 / DT)
    t = np.arange(n) * DT
    parts = [(0.3, 2 * np.pi / 7.0), (0.2, 2 * np.pi / 3.0)]  # two: a speed term absorbs one

    def wave(lag_s: float = 0.0):
        return sum(amp * np.sin(w * (t - lag_s)) for amp, w in parts)

    a = wave()
    speed = 22.0 - sum(amp / w * np.cos(w * t) for amp, w in parts)
    # the mean over (t - DT, t] of each sine
    period_mean = sum(amp * (np.cos(w * (t - DT)) - np.cos(w * t)) / (w * DT) for amp, w in parts)
    p = REFERENCE_TRUCK
    rpm = speed * gear_rpm_per_mps(p.gear_ratios, p.final_drive, p.wheel_radius_m)[p.top_gear - 1]
    probe = TripFit()
    force = probe.model.m_rot * a + 9000.0 * (a + G * 0.006)
    x = np.zeros((n, len(FEATURES)))
    columns = {"speed_mps": speed, "accel_mps2": a, "engine_speed_rpm": rpm, "pedal_pct": 50.0}
    for name, col in columns.items():
        x[:, FEATURES.index(name)] = col
    x[:, FEATURES.index("engine_torque_nm")] = _torque_for(probe, force, speed, rpm)
    wheel = wave(lag_s=0.5)
    errors = {}
    for name, sensed, centred in (
        ("tick", a, False),
        ("mean", period_mean, False),
        ("centred", period_mean, True),
    ):
        fit = TripFit(sensed_period_mean=centred)
        _feed(fit, t, x, np.stack([wheel, sensed], axis=1))
        est = fit.estimate()
        assert est is not None and est.source == "accelerometer"
        errors[name] = 100 * (est.mass_kg / 9000.0 - 1)
    assert abs(errors["mean"] - errors["tick"]) > 1.0, errors
    assert abs(errors["centred"] - errors["tick"]) < 0.3, errors


def _troubled_samples(seed: int) -> list[tuple[float, tuple[float, ...], bool]]:
    """A trip fit's samples with everything its seconds may meet: gaps, stretches below its
    speed, seconds without the accelerometer, a gear too heavy for the fit, the network's gate
    opening and closing."""
    rng = np.random.default_rng(seed)
    t, x, aux = _drive(9000.0, seconds=260, seed=seed)
    keep = np.ones(len(t), dtype=bool)
    for start in rng.integers(0, len(t) - 40, 12):  # gaps of 0.2-3 s
        keep[start : start + rng.integers(2, 30)] = False
    slow = rng.integers(0, len(t) - 40, 6)
    for start in slow:
        x[start : start + rng.integers(1, 25), FEATURES.index("speed_mps")] = 5.0
    for start in rng.integers(0, len(t) - 40, 6):
        aux[start : start + rng.integers(1, 40), 1] = math.nan
    heavy = rng.integers(0, len(t) - 60)  # first gear's engine speed: a heavy gear's seconds
    x[heavy : heavy + 50, FEATURES.index("engine_speed_rpm")] *= 8.0
    gated = rng.random(len(t)) > 0.03
    for start in rng.integers(0, len(t) - 40, 8):
        gated[start : start + rng.integers(5, 60)] = False
    return [
        (float(t[k]), (*x[k].tolist(), *aux[k].tolist()), bool(gated[k]))
        for k in np.flatnonzero(keep)
    ]


@pytest.mark.parametrize(
    ("centred", "seed", "calibrated"),
    [(False, 3, False), (True, 3, False), (False, 4, False), (True, 4, False), (True, 5, True)],
)
def test_samples_on_arrays_equal_one_at_a_time(centred: bool, seed: int, calibrated: bool) -> None:
    """`add_samples` (the bulk path's, a batch of steps on arrays) gives what a session's
    sample-by-sample steps give: per step whether it took a second and the estimate after it,
    across batches that end anywhere (mid-second, mid-run) and new loads between them (with a
    calibration, one sample at a time)."""
    from vlsd.calibration import Calibration

    samples = _troubled_samples(seed)
    rng = np.random.default_rng(seed + 100)
    sizes = rng.choice([0, 1, 1, 1, 1, 2, 3], size=len(samples))  # samples per step
    ends = np.cumsum(sizes)
    ends = ends[ends <= len(samples)].tolist()
    calibration = Calibration(torque_gain=0.97, fit_gain=1.01) if calibrated else None
    one, batched = (
        TripFit(config=CARRY, sensed_period_mean=centred, calibration=calibration) for _ in range(2)
    )
    want, got = [], []
    start, step = 0, 0
    carried = False  # an estimate with more seconds than its load's own
    while step < len(ends):
        batch = ends[step : step + int(rng.integers(1, 90))]
        for end in batch:
            seconds = one.seconds
            for sample in samples[start:end]:
                one.add_sample(*sample)
            took = one.seconds != seconds
            want.append((took, one.estimate() if took else None))
            est = want[-1][1]
            carried |= est is not None and est.seconds > one.seconds
            start = end
        first = ends[step - 1] if step else 0
        got += batched.add_samples(samples[first : batch[-1]], [e - first for e in batch])
        step += len(batch)
        if rng.random() < 0.1:  # a loading stop
            one.new_load()
            batched.new_load()
    assert sum(took for took, _ in want) > 100
    assert carried
    assert len(got) == len(want)
    for k, ((took, est), (took_b, est_b)) in enumerate(zip(want, got, strict=True)):
        assert took == took_b, k
        if est is None or est_b is None:
            assert est is est_b, k
            continue
        assert (est.seconds, est.source, est.gated_seconds) == (
            est_b.seconds,
            est_b.source,
            est_b.gated_seconds,
        ), k
        for a, b in ((est.mass_kg, est_b.mass_kg), (est.se_kg, est_b.se_kg)):
            assert a == pytest.approx(b, rel=1e-12), k
    assert one.estimate() == pytest.approx(batched.estimate())
