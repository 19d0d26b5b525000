"""The bulk path (vlsd.bulk) against the streaming one on the same logs: the same frames read,
the same values decoded, the same windows, counts, estimates and summary."""

from __future__ import annotations

import dataclasses
import gzip
import random
from collections import Counter
from pathlib import Path
from typing import cast

import can
import numpy as np
import pytest
from sim_drives import Frame, pulls
from support import REAL_LOGS_DIR, write_tiny_model

from vlsd import models
from vlsd.bulk.asc import read_asc
from vlsd.bulk.blf import read_blf
from vlsd.bulk.frames import KIND_J1939, decode, read_frames
from vlsd.bulk.pipeline import BulkPipeline
from vlsd.bulk.replay import (
    MASS_REL_TOL,
    MODEL_BATCH,
    BulkSession,
    difference,
    masses,
    replay_bulk,
)
from vlsd.bulk.trips import bulk_log_trips
from vlsd.cli import main as vlsd
from vlsd.fleet.simulate import simulate_fleet
from vlsd.fleet.trips import FleetJob, log_trips
from vlsd.j1939.codec import Codec
from vlsd.logs import read_log
from vlsd.model.file import read_metadata
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.pipeline.config import gear_rpm_per_mps
from vlsd.pipeline.windows import Window
from vlsd.replay import run_replay
from vlsd.session import Session
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import write_log
from vlsd.sim.scenario import ManoeuvreRun, RunSpec
from vlsd.truck import REFERENCE_TRUCK

REAL = sorted(REAL_LOGS_DIR.glob("*.log")) + sorted(REAL_LOGS_DIR.glob("*.MF4"))


# the simulated truck's engine rpm per m/s in each gear
RATIOS = gear_rpm_per_mps(
    REFERENCE_TRUCK.gear_ratios, REFERENCE_TRUCK.final_drive, REFERENCE_TRUCK.wheel_radius_m
)


def model_config(**overrides: object) -> PipelineConfig:
    return PipelineConfig.for_model(read_metadata(models.shipped()), **overrides)


def drive(quirks: tuple[str, ...] = (), gearbox: str = "manual", seed: int = 3) -> list[Frame]:
    """A 62 km/h drive with a pedal step, long enough for windows."""
    sensors = SensorConfig(gearbox=gearbox, quirks=quirks)
    spec = RunSpec(mass_kg=12000.0, seed=seed, sensors=sensors, background=True)
    return list(ManoeuvreRun(spec, Manoeuvre(66.0, 0.3, 0.8, 1.0, 40.0)).frames())


def troubled(frames: list[Frame], seed: int = 1) -> list[Frame]:
    """The same drive with what real logs carry: a backward time jump, frames reordered within
    the tolerance, a quiet gap, a second sender of valid speed and engine speed that takes over
    when the first goes quiet, short and "not available" frames."""
    rng = random.Random(seed)
    codec = Codec.default()
    ccvs1, eec1 = codec.group("CCVS1").pgn, codec.group("EEC1").pgn
    out: list[Frame] = []
    n = len(frames)
    for k, (t, can_id, data) in enumerate(frames):
        pgn = (can_id >> 8) & 0x3FFFF
        if n // 5 < k < n // 5 + 400 and pgn in (ccvs1, eec1):
            out.append((t + 0.002, (can_id & ~0xFF) | 0x42, data))  # a second sender
            if k % 3:
                continue  # ...while the first one falls silent now and then
        if k % 97 == 0 and pgn == eec1:
            data = data[:5]  # short frame
        if k % 89 == 0 and pgn == ccvs1:
            data = b"\xff" * 8  # every field "not available"
        out.append((t, can_id, data))
    for k in range(100, len(out) - 1, 311):  # swapped neighbours, a few ms apart
        out[k], out[k + 1] = out[k + 1], out[k]
    cut = 2 * len(out) // 5
    out = (
        out[:cut]
        + [(t - 30.0, i, d) for t, i, d in out[cut : 3 * len(out) // 5]]
        + [(t + 65.0, i, d) for t, i, d in out[3 * len(out) // 5 :]]
    )
    out.insert(len(out) // 2, (-1.0, out[0][1], out[0][2]))  # a negative timestamp
    rng.shuffle(out[10:14])
    return out


def messages(frames: list[Frame]) -> list[can.Message]:
    """The frames as messages, with an error frame, an 11-bit and a remote frame among them."""
    msgs = [can.Message(timestamp=t, arbitration_id=i, data=d) for t, i, d in frames]
    t0 = frames[0][0]
    msgs.insert(3, can.Message(timestamp=t0, arbitration_id=0x123, is_extended_id=False))
    msgs.insert(5, can.Message(timestamp=t0, arbitration_id=0x1, is_error_frame=True))
    msgs.insert(7, can.Message(timestamp=t0, arbitration_id=0x18EA00FE, is_remote_frame=True))
    return msgs


def candump_line(m: can.Message) -> str:
    """candump -L, written here: python-can's writer clamps times before the first frame."""
    if m.is_error_frame:
        return f"({m.timestamp:f}) can0 {m.arbitration_id | 0x20000000:08X}#0000000000000000\n"
    can_id = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
    payload = "R" if m.is_remote_frame else bytes(m.data).hex().upper()
    return f"({m.timestamp:f}) can0 {can_id}#{payload} R\n"


def save(path: Path, msgs: list[can.Message]) -> Path:
    if path.suffix == ".log":
        path.write_text("".join(candump_line(m) for m in msgs))
        return path
    with can.Logger(str(path)) as logger:
        for m in msgs:
            logger.on_message_received(m)
    return path


def stream_windows(path: Path, config: PipelineConfig) -> tuple[list[Window], Pipeline]:
    p = Pipeline(config)
    out: list[Window] = []
    for m in read_log(path):
        if m.is_extended_id and not m.is_error_frame and not m.is_remote_frame:
            out += p.feed(m.timestamp, m.arbitration_id, bytes(m.data))
    return out, p


def bulk_windows(path: Path, config: PipelineConfig) -> tuple[list[Window], BulkPipeline]:
    frames, _ = read_frames(path)
    b = BulkPipeline(config)
    out: list[Window] = []
    for row in b.prepare(frames):
        b.at(row)
        out += b.feed(float(frames.t[row]), int(frames.can_id[row]), frames.payload(row))
    b.finish()
    return out, b


def assert_same_windows(a: list[Window], b: list[Window]) -> None:
    assert len(a) == len(b)
    for wa, wb in zip(a, b, strict=True):
        assert (wa.t_start_s, wa.t_end_s, wa.flags) == (wb.t_start_s, wb.t_end_s, wb.flags)
        np.testing.assert_allclose(wb.x, wa.x, rtol=0, atol=1e-9)
        if wa.aux is not None or wb.aux is not None:  # type: ignore[attr-defined]
            np.testing.assert_allclose(wb.aux, wa.aux, rtol=0, atol=1e-9)  # type: ignore[attr-defined]


def assert_same_replay(path: Path, config: PipelineConfig, model: Path | None = None) -> int:
    """Replay and bulk replay of one log agree window by window and in the summary; the number
    of windows."""
    shipped = model or models.shipped()
    stream, bulk = Session.from_path(shipped, config), BulkSession.from_path(shipped, config)
    a = run_replay(path, stream)
    b = replay_bulk(path, cast(BulkSession, bulk))
    assert_close(b.windows, a.windows)
    assert_close(b.summary, a.summary)
    assert_close(bulk.stats(), stream.stats())
    return len(a.windows)


def assert_close(got: object, want: object) -> None:
    """The bulk path's results are the stream's, masses within the batched model's rounding."""
    assert difference(got, want) is None, difference(got, want)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bulk")
    plain = drive()
    quirky = drive(("cab_ccvs1", "two_eec2", "ccvs1_priority3"), "automated", seed=4)
    out = {
        "plain": folder / "plain.log",
        "quirks": folder / "quirks.log",
        "troubled": save(folder / "troubled.log", messages(troubled(plain))),
        "pulls": folder / "pulls.log",
    }
    write_log(out["plain"], plain)
    write_log(out["quirks"], quirky)
    write_log(out["pulls"], list(pulls(9000.0, SensorConfig())))
    return out


@pytest.mark.parametrize("block, chunk", [(1 << 20, 1 << 14), (1 << 20, 2), (97, 1 << 14)])
def test_candump_lines_read_as_the_line_parser_reads_them(
    block: int, chunk: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("vlsd.bulk.frames.BLOCK_BYTES", block)  # lines across block ends too
    monkeypatch.setattr("vlsd.bulk.text.CHUNK_LINES", chunk)  # a layout's lines in chunks too
    text = (
        "(1700000000.000100) can0 18FEF100#0011223344556677 R\n"
        "(1700000000.000200) can0 18FEF100#00112233\r\n"
        "\n"
        "  (1700000000.000300) can0 0CF00400#FF00FF00FF00FF00\n"
        "(1700000000.000400) can1 123#DEADBEEF T\n"
        "(1700000000.000500) can0 18EA00FE#R\n"
        "(1700000000.000600) can0 20000080#0000000000000000\n"
        "(1700000000.000700) can0 18FEF100##1001122334455667788\n"
        "(1700000000.0008) can0  18FEF100#0011\n"
        "(1700000000.000900) can\u00a00 18FEF100#0011\n"
        "(1700000000.001000) can0 18FEF100#001\n"
        "(-1.5) can0 18FEF100#00\n"
        "(99999999999.0) can0 18FEF100#00\n"
        "(1e9) can0 18FEF100#0011\n"
        "(1700000000.001100) can0 18FEF100#XX11\n"
        "(1700000000.00:100) can0 18FEF100#0011\n"
        "(1700000000.001150) can0 18FEG100#0011\n"
        "(1700000000.001160) can0 18fef100#aabbccdd\n"
        "(1700000000.001170) can0 18FEF100#00@1\n"
        "garbage\n"
        "(1700000000.001200) can0 18FEF100#\n"
        "(1700000000.001300) can0 1FFFFFFF#0102030405060708\n"
    )
    # lines of one layout, many of them (in chunks where `chunk` is small)
    text += "".join(f"(1700000001.{k:06d}) can0 18FEF1{k:02X}#{k * 997:016X}\n" for k in range(40))
    path = tmp_path / "odd.log.gz"
    with gzip.open(path, "wb") as f:
        f.write(text.encode())
    counts_stream: Counter[str] = Counter()
    want = list(read_log(path, counts_stream))
    counts: Counter[str] = Counter()
    frames, fmt = read_frames(path, counts)
    assert fmt == "candump-l" and counts == counts_stream and counts["bad_lines"] >= 3
    assert len(frames) == len(want)
    for k, m in enumerate(want):
        assert frames.t[k] == m.timestamp and frames.can_id[k] == m.arbitration_id
        assert frames.payload(k) == bytes(m.data)
        j1939 = m.is_extended_id and not m.is_error_frame and not m.is_remote_frame
        assert (frames.kind[k] == KIND_J1939) == j1939


def test_decode_equals_the_codec_on_random_payloads() -> None:
    codec = Codec.default()
    rng = np.random.default_rng(5)
    data = rng.integers(0, 256, size=(500, 8), dtype=np.uint8)
    data[::7] = 0xFF  # all "not available"
    groups = [g for g in codec.groups.values() if g.length <= 8]
    assert {"EEC1", "EEC2", "CCVS1", "ETC1", "ETC2", "VDC2", "ACCS"} <= {g.name for g in groups}
    for group in groups:
        got = decode(group, data)
        for k in range(len(data)):
            want = codec.decode_payload(group, data[k].tobytes())
            for feature, value in want.items():
                v = got[feature][k]
                assert (value is None and np.isnan(v)) or v == value, (group.name, feature)


@pytest.mark.parametrize("name", ["plain", "quirks", "troubled", "pulls"])
@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"accel_source": "vdc2", "gearbox": "auto"},
        {"accel_source": "accs", "sources": {"CCVS1": 0x00, "pedal_pct": 0x00}},
        {"flag_only": ("braking",), "gap_s": 0.5},
        {"gear_rpm_per_mps": RATIOS},  # the gate's gear check on the engine speed
        {"gear_rpm_per_mps": tuple(1.3 * k for k in RATIOS)},  # ...which fails every sample
        {"grade_input": True, "grade_min_distance_m": 100.0},  # the offset at every tick
    ],
    ids=["default", "vdc2-auto", "accs-sources", "flag-gap", "ratios", "ratios-off", "grade"],
)
def test_windows_and_counts_equal_the_streaming_pipeline(
    logs: dict[str, Path], name: str, overrides: dict[str, object]
) -> None:
    config = dataclasses.replace(PipelineConfig(reference_torque_nm=None), **overrides)
    want, stream = stream_windows(logs[name], config)
    got, bulk = bulk_windows(logs[name], config)
    assert_same_windows(want, got)
    assert bulk.stats() == stream.stats()
    if name != "troubled" and not overrides:
        assert want, "a drive that gives no window tests little"
    if name != "troubled" and "grade_input" in overrides:  # a grade input, and a known offset
        assert want and all(np.isfinite(w.x[:, -1]).all() for w in want[-3:])


def test_troubled_log_takes_every_branch(logs: dict[str, Path]) -> None:
    """The perturbed log exercises what it is meant to (else the equality above says little)."""
    _, stream = stream_windows(logs["troubled"], PipelineConfig())
    events = stream.stats().events
    for key in ("time_jump", "gap", "bad_timestamp", "short_frame", "other_sender"):
        assert events[key] > 0, key
    session = Session.from_path(models.shipped(), model_config(reference_torque_nm=None))
    summary = run_replay(logs["troubled"], session).summary
    assert summary is not None and summary["events"]["power_cycles"] == 2
    assert summary["events"]["error_frames"] == summary["events"]["not_j1939"] - 1 == 1


@pytest.mark.parametrize("name", ["plain", "quirks", "troubled", "pulls"])
def test_replay_equals_streaming_replay(logs: dict[str, Path], name: str) -> None:
    windows = assert_same_replay(logs[name], model_config(reference_torque_nm=None))
    assert windows > 0 or name == "troubled"


def test_replay_with_a_grade_input_equals_streaming_replay(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    """A model that reads the grade (vlsd.pipeline.grade): the same masses on both paths."""
    config = PipelineConfig(grade_input=True, grade_min_distance_m=100.0)
    model = write_tiny_model(tmp_path / "grade.npz", config)
    assert assert_same_replay(logs["plain"], config, model) > 0
    session = Session.from_path(model, config)
    windows = run_replay(logs["plain"], session).windows
    assert any(np.isfinite(w.mass_kg) for w, _ in windows)  # the grade known: masses


def test_binary_and_compressed_logs_through_the_reader(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    msgs = list(read_log(logs["quirks"]))
    for suffix in (".blf", ".asc", ".log.gz"):
        path = save(tmp_path / f"quirks{suffix}", msgs)
        assert assert_same_replay(path, model_config(reference_torque_nm=None)) > 0


@pytest.mark.skipif(not REAL, reason="no real captures beside the checkout")
@pytest.mark.parametrize("path", REAL, ids=[p.name for p in REAL])
def test_real_captures(path: Path) -> None:
    if path.suffix == ".MF4":
        pytest.importorskip("asammdf")
    assert_same_replay(path, model_config(reference_torque_nm=None))
    for overrides in ({}, {"reference_torque_nm": 2000.0, "accel_source": "vdc2"}):
        config = dataclasses.replace(PipelineConfig(), **overrides)
        want, stream = stream_windows(path, config)
        got, bulk = bulk_windows(path, config)
        assert_same_windows(want, got)
        assert bulk.stats() == stream.stats()


@pytest.fixture(scope="module")
def fleet_day(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One simulated truck's day: trips split by loading stops and power cycles."""
    folder = tmp_path_factory.mktemp("bulk-fleet")
    simulate_fleet(folder, trucks=1, days=1, seed=3)
    return next(folder.glob("*.log"))


TINY = {
    "one": "(1700000000.000100) can0 18FEF100#0011223344556677 R\n",
    "no-j1939": "(1700000000.1) can0 20000080#0000000000000000\n(1700000000.2) can0 123#00\n",
    "cycles": "(1700000000.1) can0 18FEF100#00112233 R\n(1700000100.1) can0 18FEF100#00 R\n"
    "(1700000000.1) can0 18FEF100#0011223344556677 R\n",
}


@pytest.mark.parametrize("name", sorted(TINY))
def test_tiny_logs(name: str, tmp_path: Path) -> None:
    path = tmp_path / f"{name}.log"
    path.write_text(TINY[name])
    assert assert_same_replay(path, model_config(reference_torque_nm=None)) == 0


def test_fleet_trips_equal_the_streaming_task(
    logs: dict[str, Path], fleet_day: Path, tmp_path: Path
) -> None:
    job = FleetJob(str(models.shipped()), model_config(reference_torque_nm=None))
    (tmp_path / "empty.log").write_text("")
    paths = [fleet_day, logs["troubled"], logs["pulls"], *REAL, tmp_path / "missing.log"]
    paths += [tmp_path / "empty.log"]
    for name, text in TINY.items():
        (tmp_path / f"{name}.log").write_text(text)
        paths.append(tmp_path / f"{name}.log")
    for path in paths:
        want = log_trips(str(path), job)
        assert difference(bulk_log_trips(str(path), job), want) is None, path.name
    trips = log_trips(str(fleet_day), job)
    assert {t["ended_by"] for t in trips} >= {"loading stop", "end of log"}
    assert trips[-1]["mass_kg"] is not None


def test_fleet_replay_reader_option(logs: dict[str, Path], tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    tables = {}
    for reader in ("bulk", "stream"):
        out = tmp_path / f"{reader}.parquet"
        args = [str(logs["pulls"]), str(logs["troubled"]), "-o", str(out), "--no-progress"]
        assert vlsd(["fleet", "replay", *args, "--reader", reader]) == 0
        tables[reader] = pq.read_table(out).to_pylist()
    assert tables["bulk"] == tables["stream"] and len(tables["bulk"]) >= 2


# time steps: none (the same time), back within the tolerance, back 5 s, a 2 s gap, or (None)
# a random step of 0-4 ms
STEPS = (0.0, -0.005, -5.0, 2.0, None)


def random_log(path: Path, seed: int, n: int = 20000) -> Path:
    """Frames of the tracked groups (and BAM, others) from several senders, random payloads and
    times that mostly advance but also stall, reorder, jump back and go quiet."""
    rng = random.Random(seed)
    codec = Codec.default()
    pgns = [codec.group(g).pgn for g in ("EEC1", "EEC2", "CCVS1", "ETC1", "ETC2", "VDC2", "ACCS")]
    pgns += [0xEC00, 0xEB00, 0xFEF2, 0xEE00]
    lines = []
    t = 1_700_000_000.0
    for _ in range(n):
        step = rng.choices(STEPS, weights=(50, 30, 1, 2, 917))[0]
        t += rng.uniform(0, 0.004) if step is None else step
        pgn = rng.choice(pgns)
        sa = rng.choice((0x00, 0x00, 0x00, 0x03, 0x21, 0x42))
        if pgn == 0xEC00:  # a BAM announcing EC1 (40 bytes, 6 packets) to all
            payload = bytes([0x20, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0x00])
        elif pgn == 0xEB00:
            payload = bytes([rng.randint(1, 6)]) + bytes(rng.randrange(256) for _ in range(7))
        else:
            size = 8 if rng.random() < 0.95 else rng.randint(0, 7)
            pick = rng.random()
            payload = bytes(0xFF if pick < 0.2 else rng.randrange(256) for _ in range(size))
        can_id = (6 << 26) | ((pgn | 0xFF if pgn < 0xF000 else pgn) << 8) | sa
        lines.append(f"({t:.6f}) can0 {can_id:08X}#{payload.hex().upper()} R\n")
    path.write_text("".join(lines))
    return path


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_frames_give_the_same_counts(seed: int, tmp_path: Path) -> None:
    path = random_log(tmp_path / "random.log", seed)
    for overrides in ({}, {"accel_source": "vdc2", "gearbox": "auto", "sources": {"EEC2": 0}}):
        config = dataclasses.replace(PipelineConfig(reference_torque_nm=2000.0), **overrides)
        want, stream = stream_windows(path, config)
        got, bulk = bulk_windows(path, config)
        assert_same_windows(want, got)
        assert bulk.stats() == stream.stats()
    assert stream.stats().events["time_jump"] > 0 and stream.stats().events["other_sender"] > 0
    assert_same_replay(path, model_config(reference_torque_nm=None))


def test_batched_masses_equal_one_window_at_a_time(logs: dict[str, Path]) -> None:
    model = Session.from_path(models.shipped(), model_config()).model
    rng = np.random.default_rng(2)
    lo, hi = model.feature_min, model.feature_max
    windows = list(lo + (hi - lo) * rng.random((2 * MODEL_BATCH + 3, model.window_len, len(lo))))
    windows[5] = windows[5].copy()
    windows[5][7, 1] = np.nan  # refused by predict_one: NaN, the others still estimated
    got = masses(model, windows)
    for k, x in enumerate(windows):
        if k == 5:
            assert np.isnan(got[k])
        else:
            assert got[k] == pytest.approx(model.predict_one(x), rel=MASS_REL_TOL)


@pytest.mark.parametrize("batch, queue", [(1, 3), (5, 40)])
def test_what_waits_for_the_model_is_done_in_order(
    logs: dict[str, Path], fleet_day: Path, batch: int, queue: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Windows and the calls between them wait and are done at many points (every few windows,
    a few observations): the same results, trips split by loading stops and power cycles too."""
    monkeypatch.setattr("vlsd.bulk.replay.MODEL_BATCH", batch)
    monkeypatch.setattr("vlsd.bulk.replay.MAX_QUEUE", queue)
    assert assert_same_replay(logs["pulls"], model_config(reference_torque_nm=None)) > 0
    assert_same_replay(logs["troubled"], model_config(reference_torque_nm=None))
    job = FleetJob(str(models.shipped()), model_config(reference_torque_nm=None))
    trips = bulk_log_trips(str(fleet_day), job)
    assert difference(trips, log_trips(str(fleet_day), job)) is None
    assert {t["ended_by"] for t in trips} >= {"loading stop", "end of log"}


def written(path: Path, msgs: list[can.Message], **writer: int) -> Path:
    """The messages written by python-can's writer for the suffix (gzipped for .gz)."""
    plain = path.with_suffix("") if path.suffix == ".gz" else path
    make = {".blf": can.BLFWriter, ".asc": can.ASCWriter}[plain.suffix]
    with make(str(plain), **writer) as out:
        for m in msgs:
            out.on_message_received(m)
    if plain != path:
        path.write_bytes(gzip.compress(plain.read_bytes()))
    return path


ERROR = can.Message(arbitration_id=0x1, is_error_frame=True)
REMOTE = can.Message(arbitration_id=0x18EA00FE, is_remote_frame=True, dlc=3)
LOBJ = can.Message(arbitration_id=0x18FEF100, data=b"xLOBJxxx")
FAST_CASES = {  # name: (file, writer options, extra message, read by arrays)
    "blf, small containers": ("log.blf", {"max_container_size": 1000}, REMOTE, True),
    "blf uncompressed": ("log.blf", {"compression_level": 0}, None, True),
    "blf, an error frame": ("log.blf", {}, ERROR, False),
    "blf, LOBJ in a payload": ("log.blf", {}, LOBJ, False),
    "asc": ("log.asc", {}, None, True),
    "asc gzipped": ("log.asc.gz", {}, None, True),
    "asc, an error frame": ("log.asc", {}, ERROR, False),
    "asc, a remote frame": ("log.asc", {}, REMOTE, False),
}


@pytest.mark.parametrize("case", sorted(FAST_CASES))
def test_blf_and_asc_read_as_python_can_reads_them(
    logs: dict[str, Path], tmp_path: Path, case: str
) -> None:
    name, writer, extra, by_arrays = FAST_CASES[case]
    msgs = list(read_log(logs["quirks"]))[:3000]
    t0 = msgs[0].timestamp
    msgs[10:10] = [
        can.Message(timestamp=t0, arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
        can.Message(timestamp=t0 + 1e-7, arbitration_id=0x0CF00400, data=b"\x07" * 5),
        can.Message(timestamp=t0 + 2e-7, arbitration_id=0x0CF00400, data=b""),
    ]
    if extra is not None:
        extra.timestamp = t0
        msgs.insert(20, extra)
    path = written(tmp_path / name, msgs, **writer)
    fast = read_asc(path) if ".asc" in name else read_blf(path)
    assert (fast is not None) == by_arrays
    counts_stream: Counter[str] = Counter()
    want = list(read_log(path, counts_stream))
    counts: Counter[str] = Counter()
    frames, _ = read_frames(path, counts)
    assert counts == counts_stream and len(frames) == len(want) > 3000
    for k, m in enumerate(want):
        assert frames.t[k] == m.timestamp and frames.can_id[k] == m.arbitration_id
        assert frames.payload(k) == bytes(m.data)
        j1939 = m.is_extended_id and not m.is_error_frame and not m.is_remote_frame
        assert (frames.kind[k] == KIND_J1939) == j1939


ASC_HEAD = (
    "date Tue Dec 15 16:39:21.943 2026\nbase hex  timestamps absolute\ninternal events logged\n"
    "Begin Triggerblock Sat Dec 06 05:46:40.0 2025\n 0.000000 Start of measurement\n"
)
ASC_LINES = (
    " 0.000100 1  18FEF100x       Rx   d 8 00 11 22 33 44 55 66 77\n"
    " 0.000200 1  18FEF100x       Rx   d 2 01 02 03 04 05 06 07 08\n"  # the DLC's bytes only
    " 0.000300 1  0CF00400X       Tx   d 4 aa bb cc dd\n"
    " 0.000400 2  123             Rx   d 1 0F\n"
    "   0.000500 1  18FEF100x       Rx   d 8 00 11 22 33 44 55 66 77\n"
    "// a comment\n"
    " 0.000600 1  18FEF100x       Rx   d F 00 11 22 33 44 55 66 77\n"  # DLC 15: 8 bytes here
    "12.000700 1  18FEF100x       Rx   d 0\n"
)


@pytest.mark.parametrize(
    "extra, by_arrays",
    [
        ("", True),
        (" 0.000800 1  18FEF100x       Rx   d 8 00 11\n", False),  # fewer bytes than its DLC
        (" 0.000800 1  18FEF100x\tRx   d 1 00\n", False),  # a tab
        ("Begin Triggerblock Sat Dec 06 05:46:41.0 2025\n", False),  # a second start time
    ],
)
def test_asc_lines_read_as_python_can_reads_them(
    extra: str, by_arrays: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("vlsd.bulk.text.CHUNK_LINES", 3)  # a layout's lines in chunks
    path = tmp_path / "hand.asc"
    path.write_text(ASC_HEAD + ASC_LINES + extra + ASC_LINES + "End TriggerBlock\n")
    assert (read_asc(path) is not None) == by_arrays
    want = list(read_log(path))
    frames, _ = read_frames(path)
    assert len(frames) == len(want) >= 14
    for k, m in enumerate(want):
        assert frames.t[k] == m.timestamp and frames.can_id[k] == m.arbitration_id
        assert frames.payload(k) == bytes(m.data)
        assert (frames.kind[k] == KIND_J1939) == m.is_extended_id
