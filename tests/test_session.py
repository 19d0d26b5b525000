"""The session: pipeline -> model -> aggregator, as the daemon and replay both run it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from support import TOP_GEAR_NORMALISATION, write_tiny_model

from vlsd.aggregate import ActivationRule, AggregateConfig
from vlsd.errors import DataError
from vlsd.j1939.codec import Codec
from vlsd.model import LstmModel, load_model
from vlsd.models import shipped
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.session import Session
from vlsd.sim.cycle import SpeedTrace, tailored_wltc
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun, ManoeuvreRun, RunSpec
from vlsd.tripfit import TripFitConfig

# Thresholds the short simulated manoeuvres here meet (the shipped default asks for more). The
# tiny model's weights are random, so these tests publish from the network alone: the default
# (fused) would rightly refuse a network the trip fit contradicts (tests/test_tripfit.py).
RULE = ActivationRule(min_mean_pedal_pct=30.0, min_mean_accel_mps2=0.05, max_pedal_release_pct=20.0)
CONFIG = AggregateConfig(activation=RULE, min_separation_s=10.0, published_from="network")


def tiny_model(path: Path, config: PipelineConfig | None = None, **override: Any) -> Path:
    """A random-weight model whose metadata fits `config`'s pipeline (or is overridden)."""
    return write_tiny_model(path, config, **{"normalisation": TOP_GEAR_NORMALISATION, **override})


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_model(tmp_path_factory.mktemp("model") / "tiny.npz")


@pytest.fixture(scope="module")
def drive() -> list[can.Message]:
    """31 s in top gear at a steady half pedal: 21 windows, three of them 10 s apart."""
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3), Manoeuvre(62.0, 0.5, 0.5, 1.0, 30.0))
    return [to_message(frame, "can0") for frame in run.frames()]


def test_estimates_are_the_models_on_the_pipelines_windows(
    model_path: Path, drive: list[can.Message]
) -> None:
    session = Session.from_path(model_path, aggregate_config=CONFIG)
    got = []
    for msg in drive:
        got += session.feed(msg)
    model = load_model(str(model_path))
    pipeline = Pipeline()
    windows = [w for m in drive for w in pipeline.feed(m.timestamp, m.arbitration_id, m.data)]
    assert len(got) == len(windows) == 21
    for (estimate, _), window in zip(got, windows, strict=True):
        assert estimate.t_end_s == window.t_end_s
        assert estimate.mass_kg == pytest.approx(model.predict_one(window.x), abs=1e-9)
        assert estimate.reason is None  # steady pedal, accelerating: all used
    published = [p for _, p in got]
    assert all(p.mass_kg is None and p.state == "converging" for p in published[:20])
    last = published[-1]
    assert last.state == "converged" and last.distinct_windows == 3
    masses = [e.mass_kg for e, _ in got]
    assert last.mass_kg == pytest.approx(float(np.median(masses)))


def test_feed_gives_one_published_per_window(model_path: Path, drive: list[can.Message]) -> None:
    session = Session.from_path(model_path, aggregate_config=CONFIG)
    published = [p for msg in drive for _, p in session.feed(msg)]
    assert len(published) == 21
    stats = session.stats()
    assert stats.messages == len(drive)
    assert stats.windows == 21 and stats.windows_used == 21
    assert stats.activation_rejections == {}
    assert stats.published.state == "converged"
    assert stats.reference_torque_source == "EC1"
    assert stats.to_dict()["published"]["state"] == "converged"


def test_activation_rejections_reach_the_summary(
    model_path: Path, drive: list[can.Message]
) -> None:
    strict = AggregateConfig(
        activation=ActivationRule(min_mean_pedal_pct=80.0), published_from="network"
    )
    session = Session.from_path(model_path, aggregate_config=strict)
    results = [r for msg in drive for r in session.feed(msg)]
    assert {e.reason for e, _ in results} == {"pedal_low"}
    assert session.stats().activation_rejections == {"pedal_low": 21}
    assert session.current().state == "no_estimate"


def test_a_model_that_does_not_fit_the_pipeline_is_refused(tmp_path: Path) -> None:
    short = tiny_model(tmp_path / "short.npz", window_len=50)
    with pytest.raises(DataError, match="window_len"):
        Session.from_path(short)
    model = load_model(str(short))
    with pytest.raises(DataError, match="window_len"):
        Session(model)
    vdc2 = tiny_model(tmp_path / "vdc2.npz", PipelineConfig(accel_source="vdc2"))
    with pytest.raises(DataError, match="gate"):
        Session.from_path(vdc2, PipelineConfig(accel_source="wheel"))
    wheel = tiny_model(tmp_path / "wheel.npz", PipelineConfig(accel_source="wheel"))
    assert isinstance(
        Session.from_path(wheel, PipelineConfig(accel_source="wheel")).model, LstmModel
    )


def standstill(t0_s: float, seconds: float) -> list[can.Message]:
    codec = Codec.default()
    data = codec.encode(
        "CCVS1", {"speed_mps": 0.0, "parking_brake": 1.0, "brake_switch": 0.0, "clutch_switch": 0.0}
    )
    can_id = codec.frame_id("CCVS1", 0)
    return [
        can.Message(timestamp=t0_s + 0.1 * k, arbitration_id=can_id, data=data, is_extended_id=True)
        for k in range(int(seconds * 10))
    ]


def test_a_loading_stop_holds_the_estimate_and_starts_anew(
    model_path: Path, drive: list[can.Message]
) -> None:
    session = Session.from_path(model_path, aggregate_config=CONFIG)
    for msg in drive:
        session.feed(msg)
    converged = session.current()
    assert converged.state == "converged"
    t_end = drive[-1].timestamp
    for msg in standstill(t_end + 0.1, 30.0):  # a short stop: nothing changes
        session.feed(msg)
    assert session.stats().loading_stops == 0
    for msg in standstill(t_end + 30.1, 40.0):  # now 70 s with the parking brake set
        session.feed(msg)
    assert session.stats().loading_stops == 1
    held = session.current()
    assert (held.state, held.mass_kg, held.windows_used) == ("held", converged.mass_kg, 0)


def _pull(mass_kg: float, seed: int, start_s: float) -> list[can.Message]:
    """A 60-s pull in top gear from 62 km/h, the pedal ramped up (the trip fit: ~1.3 %)."""
    spec = RunSpec(mass_kg=mass_kg, seed=seed, start_s=start_s)
    return [
        to_message(f, "can0")
        for f in ManoeuvreRun(spec, Manoeuvre(62.0, 0.2, 1.0, 30.0, 60.0)).frames()
    ]


@pytest.mark.parametrize(("second_kg", "carried"), [(9000.0, True), (11000.0, False)])
def test_after_a_loading_stop_the_fit_takes_the_same_loads_seconds_back(
    model_path: Path, second_kg: float, carried: bool
) -> None:
    """The same load after the stop: the trip fit reads both pulls (a smaller standard error
    than the second's alone); another load: the second pull alone."""
    first = _pull(9000.0, 3, 1000.0)
    t_end = first[-1].timestamp
    second = _pull(second_kg, 4, t_end + 71.0)
    fits = []
    for carry_sigmas in (2.0, 0.0):
        fit = TripFitConfig(carry_sigmas=carry_sigmas, carry_max_se_pct=3.0)
        session = Session.from_path(model_path, aggregate_config=AggregateConfig(fit=fit))
        for msg in [*first, *standstill(t_end + 0.1, 70.0), *second]:
            session.feed(msg)
        assert session.stats().loading_stops == 1
        fits.append(session.current())
    both, alone = fits
    assert alone.fit_mass_kg == pytest.approx(second_kg, rel=0.03)
    if carried:
        assert both.fit_se_kg < 0.8 * alone.fit_se_kg
        assert both.fit_mass_kg == pytest.approx(9000.0, rel=0.02)
    else:
        assert (both.fit_mass_kg, both.fit_se_kg) == (alone.fit_mass_kg, alone.fit_se_kg)


def test_held_mass_is_published_until_convergence(
    model_path: Path, drive: list[can.Message]
) -> None:
    session = Session.from_path(model_path, aggregate_config=CONFIG, held_mass_kg=8123.0)
    assert session.current().state == "held" and session.current().mass_kg == 8123.0
    states = [p.state for msg in drive for _, p in session.feed(msg)]
    assert states == ["held"] * 20 + ["converged"]


def test_a_held_mass_outside_what_may_be_published_is_not_published() -> None:
    """A state file holding 1e300 kg (CVW saturated at 642,550 kg before): refused, counted."""
    from vlsd import models
    from vlsd.model import load_model

    model = load_model(str(models.shipped()))
    session = Session(model, PipelineConfig.for_model(model.metadata), held_mass_kg=1e300)
    stats = session.stats()
    assert stats.published.mass_kg is None
    assert stats.mass_refused["held_out_of_bounds"] == 1
    assert stats.mass_bounds_kg == pytest.approx((6120.0, 11880.0))  # 6,800-10,800 kg +- 10 %


@pytest.mark.parametrize("shift_s", [120.0, -1000.0], ids=["quiet-bus", "time-ran-back"])
def test_a_power_cycle_starts_the_next_estimate_as_a_restarted_daemon(
    model_path: Path, drive: list[can.Message], shift_s: float
) -> None:
    """The drive, then the bus quiet for 2 min (or the logger restarted, its time run back) and
    the drive again: after the power cycle the session publishes what a new session given the
    converged mass (the daemon restarted from its state file) publishes on the second drive."""
    session = Session.from_path(model_path, aggregate_config=CONFIG)
    for msg in drive:
        session.feed(msg)
    converged = session.current()
    assert converged.state == "converged"
    offset = drive[-1].timestamp - drive[0].timestamp + shift_s if shift_s > 0 else shift_s
    again = [
        can.Message(
            timestamp=m.timestamp + offset,
            arbitration_id=m.arbitration_id,
            data=m.data,
            is_extended_id=True,
        )
        for m in drive
    ]
    after = [p for msg in again for _, p in session.feed(msg)]
    restarted = Session.from_path(
        model_path, aggregate_config=CONFIG, held_mass_kg=converged.mass_kg
    )
    expected = [p for msg in again for _, p in restarted.feed(msg)]
    assert len(after) == len(expected) == 21
    assert [(p.state, p.mass_kg, p.windows_used) for p in after] == [
        (p.state, p.mass_kg, p.windows_used) for p in expected
    ]
    assert after[0].state == "held" and after[0].mass_kg == converged.mass_kg
    assert session.stats().events["power_cycles"] == 1


def test_the_trip_fit_is_sure_from_lower_gears_but_waits_for_the_networks_gate() -> None:
    """The tailored WLTC's first 420 s never hold the top gear at 60 km/h, but the trip fit's
    own gate (4th to 6th from 30 km/h) sees enough of its accelerations to be sure (to 1 %
    here). By default it is not published before 10 of its seconds are the network's gate's
    (the lower gears alone are less right than their standard error says); without that it is
    published alone."""
    whole = tailored_wltc()
    keep = whole.t_s <= 420.0
    trace = SpeedTrace(whole.t_s[keep], whole.speed_mps[keep])
    model = load_model(str(shipped()))
    frames = [to_message(f) for f in CycleRun(RunSpec(mass_kg=9300.0, seed=3), trace).frames()]
    published = {}
    for gated in (10, 0):
        sure = AggregateConfig(fit=TripFitConfig(max_se_pct=1.0, min_gated_seconds=gated))
        session = Session(model, PipelineConfig.for_model(model.metadata), sure)
        for msg in frames:
            session.feed(msg)
        stats = session.stats()
        assert stats.windows == 0 and stats.samples_accepted == 0  # the network saw nothing
        published[gated] = session.current()
    waiting, alone = published[10], published[0]
    assert waiting.mass_kg is None and waiting.fit_mass_kg == alone.fit_mass_kg
    assert alone.state == "converged" and alone.source == "fit"
    assert alone.mass_kg is not None
    assert abs(alone.mass_kg - 9300.0) < 0.015 * 9300.0
