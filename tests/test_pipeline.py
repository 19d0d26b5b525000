"""The pipeline on hand-made J1939 traffic: gate reasons, staleness, time jumps, clutch rules."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest

from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import build_id
from vlsd.j1939.tp import bam_frames
from vlsd.pipeline import FEATURES, Pipeline, PipelineConfig, Window
from vlsd.pipeline.signals import DerivedAccel

CODEC = Codec.default()
Values = dict[str, dict[str, float | None]]

CRUISE: Values = {
    "EEC1": {"engine_speed_rpm": 1500.0, "actual_torque_pct": 60.0},
    "EEC2": {"pedal_pct": 55.0},
    "CCVS1": {"speed_mps": 22.0, "clutch_switch": 0.0, "brake_switch": 0.0, "parking_brake": 0.0},
    "ETC1": {"driveline_engaged": 1.0, "shift_in_process": 0.0},
    "ETC2": {"current_gear": 6.0},
    "VDC2": {"accel_mps2": 0.3},
    "ACCS": {"accel_mps2": 0.31},
}
PERIODS = {"EEC1": 0.01, "EEC2": 0.05, "CCVS1": 0.1, "ETC1": 0.01, "ETC2": 0.1, "VDC2": 0.01,
           "ACCS": 0.02}  # fmt: skip
SA = {"EEC1": 0, "EEC2": 0, "CCVS1": 0, "ETC1": 3, "ETC2": 3, "VDC2": 0x0B, "ACCS": 0x0B}


def traffic(
    duration_s: float,
    values: Callable[[float], Values] = lambda t: CRUISE,
    t0: float = 1000.0,
    skip: Callable[[str, float], bool] = lambda g, t: False,
    ec1: bool = True,
) -> Iterator[tuple[float, int, bytes]]:
    """Frames of each group at its period (offset so groups interleave), EC1 by BAM first."""
    frames: list[tuple[float, int, bytes]] = []
    if ec1:
        payload = CODEC.encode("EC1", {"reference_torque_nm": 1000.0})
        frames += bam_frames(CODEC.group("EC1").pgn, payload, 0, 6, t0, 0.001)
    for group, period in PERIODS.items():
        n = int(duration_s / period)
        for k in range(n):
            t = t0 + 0.0013 + k * period + 0.0001 * list(PERIODS).index(group)
            if skip(group, t - t0):
                continue
            v = values(t - t0)[group]
            frames.append((t, CODEC.frame_id(group, SA[group]), CODEC.encode(group, v)))
    frames.sort()
    yield from frames


def run(frames: Iterator[tuple[float, int, bytes]], **cfg: object) -> tuple[Pipeline, list[Window]]:
    """Through a pipeline reading VDC2's acceleration unless `accel_source` says otherwise."""
    p = Pipeline(PipelineConfig(**{"accel_source": "vdc2", **cfg}))  # type: ignore[arg-type]
    out: list[Window] = []
    for t, can_id, data in frames:
        out.extend(p.feed(t, can_id, data))
    return p, out


def with_values(change: Values) -> Callable[[float], Values]:
    merged = {g: {**v, **change.get(g, {})} for g, v in CRUISE.items()}
    return lambda t: merged


def test_cruise_gives_windows_with_features_in_si_units() -> None:
    p, ws = run(traffic(25.0))
    assert p.stats().windows == len(ws) > 10
    w = ws[0]
    assert w.x.shape == (100, len(FEATURES))
    np.testing.assert_allclose(w.x[0], [22.0, 0.3, 1500.0, 600.0, 55.2], atol=0.02)
    assert w.t_end_s - w.t_start_s == pytest.approx(9.9)
    assert ws[1].t_start_s - ws[0].t_start_s == pytest.approx(1.0)  # hop
    assert sum(p.stats().rejections.values()) <= 2  # only before the first frames of each group
    assert p.stats().reference_torque_source == "EC1"


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"CCVS1": {"clutch_switch": 1.0}}, "clutch_open"),
        ({"ETC2": {"current_gear": 5.0}}, "not_top_gear"),
        ({"CCVS1": {"brake_switch": 1.0}}, "braking"),
        ({"CCVS1": {"speed_mps": 15.0}}, "speed_low"),
        ({"CCVS1": {"speed_mps": 27.0}}, "speed_high"),
        ({"EEC1": {"engine_speed_rpm": None}}, "invalid:engine_speed_rpm"),
        ({"EEC2": {"pedal_pct": None}}, "invalid:pedal_pct"),
        ({"VDC2": {"accel_mps2": None}}, "invalid:accel_mps2"),
    ],
)
def test_each_gate_reason_rejects_and_is_counted(change: Values, reason: str) -> None:
    p, ws = run(traffic(15.0, with_values(change)))
    assert ws == []
    assert p.stats().rejections[reason] > 100
    assert p.stats().rejections and next(iter(p.stats().rejections)) == reason


def test_no_reference_torque_without_ec1_unless_configured() -> None:
    p, ws = run(traffic(15.0, ec1=False))
    assert ws == [] and p.stats().rejections["no_reference_torque"] > 100
    p, ws = run(traffic(15.0, ec1=False), reference_torque_nm=956.0)
    assert ws and ws[0].x[0, 3] == pytest.approx(0.60 * 956.0)
    assert p.stats().reference_torque_source == "config"


def test_staleness_ends_a_window_and_names_the_signal() -> None:
    # EEC2 silent between 6 s and 6.4 s: pedal older than its 0.25 s limit
    p, ws = run(traffic(30.0, skip=lambda g, t: g == "EEC2" and 6.0 < t < 6.4))
    assert p.stats().rejections["stale:pedal_pct"] >= 1
    for w in ws:  # no window spans the hole
        assert not (w.t_start_s < 1006.3 < w.t_end_s)
    assert any(w.t_start_s > 1006.3 for w in ws)


def test_short_holes_within_the_staleness_limit_are_held() -> None:
    # one missing CCVS1 (100 ms period, 0.35 s limit): zero-order hold bridges it
    p, ws = run(traffic(25.0, skip=lambda g, t: g == "CCVS1" and 5.0 < t < 5.15))
    assert not any(r.startswith("stale") for r in p.stats().rejections)
    assert len(ws) == len(run(traffic(25.0))[1])


def test_backward_time_jump_ends_the_window_and_forgets_state() -> None:
    first = list(traffic(8.0))
    second = list(traffic(25.0, t0=500.0))  # the clock jumps back
    p, ws = run(iter(first + second))
    assert p.stats().events["time_jump"] == 1
    assert ws and all(w.t_start_s >= 500.0 for w in ws)


def test_gap_in_traffic_ends_the_window() -> None:
    frames = [f for f in traffic(30.0) if not 1008.0 < f[0] < 1010.0]
    p, ws = run(iter(frames))
    assert p.stats().events["gap"] == 1
    assert all(not (w.t_start_s < 1009.0 < w.t_end_s) for w in ws)


def test_automated_gearbox_uses_etc1_when_clutch_switch_not_available() -> None:
    auto = {"CCVS1": {"clutch_switch": None}}
    p, ws = run(traffic(15.0, with_values(auto)))
    assert ws, p.stats().rejections  # driveline engaged, no shift: the clutch counts as engaged
    shifting = {"CCVS1": {"clutch_switch": None}, "ETC1": {"shift_in_process": 1.0}}
    p, ws = run(traffic(15.0, with_values(shifting)))
    assert ws == [] and p.stats().rejections["clutch_open"] > 100
    open_ = {"CCVS1": {"clutch_switch": None}, "ETC1": {"driveline_engaged": 0.0}}
    p, ws = run(traffic(15.0, with_values(open_)))
    assert ws == [] and p.stats().rejections["clutch_open"] > 100


@pytest.mark.parametrize(("source", "expected"), [("vdc2", 0.3), ("accs", 0.31)])
def test_acceleration_source_setting(source: str, expected: float) -> None:
    _, ws = run(traffic(12.0), accel_source=source)
    assert ws[0].x[:, 1].mean() == pytest.approx(expected, abs=0.01)


def test_acceleration_derived_from_wheel_speed() -> None:
    def ramp(t: float) -> Values:  # 0.25 m/s^2 from 20 m/s, no accelerometer at all
        v = {g: dict(d) for g, d in CRUISE.items()}
        v["CCVS1"]["speed_mps"] = 20.0 + 0.25 * t
        v["VDC2"]["accel_mps2"] = None
        return v

    p, ws = run(traffic(14.0, ramp), accel_source="wheel")
    assert ws, p.stats().rejections
    assert ws[0].x[:, 1].mean() == pytest.approx(0.25, abs=0.01)


def test_same_frames_same_windows() -> None:
    _, a = run(traffic(20.0))
    _, b = run(traffic(20.0))
    assert len(a) == len(b) and all(np.array_equal(x.x, y.x) for x, y in zip(a, b, strict=True))


def test_garbage_frames_are_counted_never_raised() -> None:
    rng = np.random.default_rng(0)
    p = Pipeline()
    t = 0.0
    for _ in range(3000):
        t += 0.001
        can_id = int(rng.integers(0, 1 << 29))
        data = bytes(rng.integers(0, 256, int(rng.integers(0, 9))).tolist())
        p.feed(t, can_id, data)
    for group in ("EEC1", "CCVS1"):  # our groups, too short
        p.feed(t + 0.01, build_id(CODEC.group(group).pgn, 0), b"\x01")
    assert p.stats().events["short_frame"] == 2
    assert p.stats().frames == 3002


def test_flag_only_reasons_mark_windows_instead_of_ending_them() -> None:
    braking = with_values({"CCVS1": {"brake_switch": 1.0}})
    p, ws = run(traffic(15.0, braking), flag_only=("braking",))
    assert ws and all(w.flags == frozenset({"braking"}) for w in ws)
    assert p.stats().rejections["flagged:braking"] > 100 and p.stats().rejections["braking"] == 0


def test_config_errors_are_one_line() -> None:
    with pytest.raises(ValueError, match="accel_source"):
        PipelineConfig(accel_source="gps")
    with pytest.raises(ValueError, match="flag_only"):
        PipelineConfig(flag_only=("stale",))


def _two_pass_slope(hist: list[tuple[float, float]]) -> float:
    """The least-squares slope as the pipeline computed it before it kept running sums."""
    n = len(hist)
    mt = sum(t for t, _ in hist) / n
    mv = sum(v for _, v in hist) / n
    den = sum((t - mt) ** 2 for t, _ in hist)
    return sum((t - mt) * (v - mv) for t, v in hist) / den


def test_derived_acceleration_running_sums_equal_the_two_pass_slope() -> None:
    """O(1) per frame, the same slope within 1e-9 over an hour of epoch-sized timestamps."""
    rng = np.random.default_rng(3)
    accel = DerivedAccel(1.0)
    hist: list[tuple[float, float]] = []
    t, v = 1.765e9, 20.0
    worst = 0.0
    for k in range(36_000):
        t += 0.1 + rng.uniform(-0.001, 0.001) if k % 7 else 0.01  # bursts too
        v += rng.normal(0.0, 0.05)
        hist = [(ti, vi) for ti, vi in hist if ti >= t - 1.0] + [(t, v)]
        got = accel.update(t, v)
        if len(hist) >= 3 and t - hist[0][0] >= 0.6:
            assert got is not None
            worst = max(worst, abs(got - _two_pass_slope(hist)))
        else:
            assert got is None
    assert worst < 1e-9


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 2e10])
def test_absurd_timestamps_are_counted_and_dropped(bad: float) -> None:
    """One CCVS1 with a NaN (or absurd) time neither raises nor stops the estimation."""
    frames = list(traffic(25.0))
    ccvs1 = next(i for i, (_, cid, _) in enumerate(frames) if (cid >> 8) & 0xFFFF == 0xFEF1)
    _, cid, data = frames[ccvs1]
    p_ref, ws_ref = run(iter(frames))
    frames[ccvs1] = (bad, cid, data)
    p = Pipeline(PipelineConfig(accel_source="vdc2"))
    first = p.feed(bad, cid, data)  # as the very first frame too
    ws = first + [w for t, c, d in frames for w in p.feed(t, c, d)]
    assert p.stats().events["bad_timestamp"] == 2
    assert len(ws) == len(ws_ref) > 10


def test_reference_torque_is_the_engines_and_refuses_changes_and_nonsense() -> None:
    ec1 = CODEC.group("EC1").pgn

    def ec1_from(sa: int, nm: float, t0: float) -> list[tuple[float, int, bytes]]:
        return bam_frames(ec1, CODEC.encode("EC1", {"reference_torque_nm": nm}), sa, 6, t0, 0.001)

    frames = list(traffic(30.0))  # the engine (0x00) sends EEC1 and EC1 with 1000 N*m
    frames += ec1_from(0x31, 1200.0, 1005.0)  # a spoofer's EC1 from another address
    frames += ec1_from(0x00, 1200.0, 1010.0)  # a later change from the engine's address
    frames += ec1_from(0x00, 35175.0, 1015.0)  # no engine has this
    frames.sort()
    p, ws = run(iter(frames))
    stats = p.stats()
    assert stats.reference_torque_nm == 1000.0 and stats.reference_torque_sa == 0x00
    assert stats.events["ec1_other_source"] == 1
    assert stats.events["ec1_changed"] == 1
    assert stats.events["ec1_implausible"] == 1
    assert len(stats.warnings) == 3 and "35175" in stats.warnings[2]
    assert ws and all(w.x[:, FEATURES.index("engine_torque_nm")].max() < 700 for w in ws)
    p.new_load()  # a loading stop: the engine's next value is taken
    for t, cid, data in ec1_from(0x00, 1200.0, 1031.0):
        p.feed(t, cid, data)
    assert p.stats().reference_torque_nm == 1200.0
    p, _ = run(iter(frames), sources={"reference_torque": 0x31})
    assert p.stats().reference_torque_nm == 1200.0


def test_acceleration_inconsistent_with_the_change_of_speed_is_refused() -> None:
    """A VDC2 saying 3 m/s^2 while the wheel speed holds 22 m/s is not the truck's."""
    p, ws = run(traffic(15.0, with_values({"VDC2": {"accel_mps2": 3.0}})))
    assert not ws and p.stats().rejections["implausible:accel_mps2"] > 100
    p, ws = run(traffic(15.0, with_values({"VDC2": {"accel_mps2": 0.8}})))  # a 8 % grade's
    assert ws and p.stats().conditions["implausible:accel_mps2"] == 0


def test_a_speed_jump_no_truck_makes_is_refused() -> None:
    jump = with_values({"CCVS1": {"speed_mps": 40.0}})
    p, _ = run(traffic(15.0, lambda t: jump(t) if 5.0 <= t < 5.05 else CRUISE))
    assert p.stats().events["implausible:speed_mps"] == 1
    assert p.stats().rejections["invalid:speed_mps"] > 0


@pytest.mark.parametrize(
    ("change", "kept"),
    [
        ({}, True),  # gated: in windows and for the trip fit
        ({"ETC2": {"current_gear": 4.0}}, True),  # another gear: the fit picks its own
        ({"CCVS1": {"speed_mps": 12.0}}, True),  # below the network's speeds: the fit's own rule
        ({"CCVS1": {"speed_mps": 27.0}}, True),
        ({"CCVS1": {"brake_switch": 1.0}}, False),  # braking: the wheel force is not the engine's
        ({"CCVS1": {"clutch_switch": 1.0}}, False),
        ({"EEC2": {"pedal_pct": None}}, False),
    ],
)
def test_the_trip_fits_samples_are_the_gated_ones_in_any_gear_and_speed(
    change: Values, kept: bool
) -> None:
    p = Pipeline(PipelineConfig(accel_source="vdc2"))
    rows = p.keep_fit_samples()
    taken: list[tuple[float, tuple[float, ...], bool]] = []
    for t, can_id, data in traffic(15.0, with_values(change)):
        p.feed(t, can_id, data)
        taken += rows
        rows.clear()
    if not kept:
        assert taken == []
        return
    assert len(taken) > 140  # 10 Hz over 15 s, less the first frames of each group
    speed = {**CRUISE["CCVS1"], **change.get("CCVS1", {})}["speed_mps"]
    t0, row, _ = taken[0]
    assert row[:5] == pytest.approx((speed, 0.3, 1500.0, 600.0, 55.2), abs=0.02)
    assert len(row) == len(FEATURES) + 2  # then the wheel slope and the accelerometer
    # whether the network's gate itself passed it (the wheel speed's fit reads only those)
    assert {gated for _, _, gated in taken} == {not change}
    assert all(b[0] - a[0] == pytest.approx(0.1) for a, b in zip(taken, taken[1:], strict=False))


def test_the_trip_fit_reads_every_accelerometer_frame() -> None:
    """With the wheel speed's slope as the network's acceleration, the fit's accelerometer is
    each sample period's mean of VDC2 (every 10 ms), not the last frame's: its noise is what
    the fit's residual mostly is. Here VDC2 alternates 0.2 and 0.4 m/s^2 frame by frame."""
    low, high = ({**CRUISE, "VDC2": {"accel_mps2": a}} for a in (0.2, 0.4))
    p = Pipeline(PipelineConfig(accel_source="wheel"))
    rows = p.keep_fit_samples()
    taken = []
    for t, can_id, data in traffic(15.0, lambda t: low if round(t * 100) % 2 else high):
        p.feed(t, can_id, data)
        taken += rows
        rows.clear()
    assert len(taken) > 100
    sensed = [row[len(FEATURES) + 1] for _, row, _ in taken[10:]]
    assert sensed == pytest.approx([0.3] * len(sensed), abs=0.011)


def test_without_asking_no_fit_samples_are_kept() -> None:
    p, _ = run(traffic(5.0))
    assert p._fit_rows is None
