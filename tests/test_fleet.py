"""`vlsd fleet replay` on a simulated fleet and the real captures: one row per trip, the same
final mass as `vlsd replay --json`, failures as rows, resuming by digest, Ray equal to serial."""

from __future__ import annotations

import gzip
import json
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import REAL_LOGS_DIR, TOP_GEAR_NORMALISATION, write_tiny_model
from test_layout import imported_by_run, offenders

from vlsd.cli import main
from vlsd.fleet.simulate import MAX_LADEN_KG, simulate_fleet, truck_label
from vlsd.fleet.trips import PGN_VI
from vlsd.j1939.tp import bam_frames
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import write_log
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

pq = pytest.importorskip("pyarrow.parquet")

REAL = ("css-j1939-stationary-186s.log", "css-j1939-stationary-186s.MF4")
DRIVES = ("drive.log.gz", "drive.blf")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One truck's simulated day (overloaded on its first trip), a 31 s drive as gzipped
    candump and as BLF, and two real captures."""
    folder = tmp_path_factory.mktemp("fleet")
    simulate_fleet(folder, trucks=1, days=1, seed=3)
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=3), Manoeuvre(62.0, 0.7, 0.7, 1.0, 30.0))
    frames = list(run.frames())
    write_log(folder / "drive.blf", frames)
    write_log(folder / "drive.log", frames)
    with open(folder / "drive.log", "rb") as f, gzip.open(folder / "drive.log.gz", "wb") as z:
        shutil.copyfileobj(f, z)
    (folder / "drive.log").unlink()
    for name in REAL:
        shutil.copy(REAL_LOGS_DIR / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def ray_session() -> Iterator[None]:
    """One local Ray for the module (its start-up is the slow part)."""
    ray = pytest.importorskip("ray")
    from vlsd.fleet.engine import start_ray

    started = start_ray(2, None)
    yield
    if started:
        ray.shutdown()


# The simulated day's trips are 1-5 km: too short for the trip fit to confirm the network under
# the default rule (fused), which then leaves trips without a mass; these tests are about the
# batch, so they publish from the network, fleet and replay alike.
RULE = ["--published-from", "network"]


def fleet_replay(*args: str) -> int:
    return main(["fleet", "replay", *args, *RULE, "--no-progress"])


def table(path: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows


def replay_final_mass(log: Path, capsys: pytest.CaptureFixture[str]) -> float | None:
    capsys.readouterr()
    assert main(["replay", str(log), "--json", *RULE]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert summary["summary"] is True
    return summary["mass_kg"]  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def serial_table(fleet: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("out") / "trips.parquet"
    assert fleet_replay(str(fleet), "-o", str(out), "--masses", str(fleet / "masses.csv")) == 0
    return out


def test_trips_of_a_simulated_day(serial_table: Path) -> None:
    rows = [r for r in table(serial_table) if r["log"].endswith("-day01.log")]
    assert [r["trip"] for r in rows] == [1, 2, 3]
    # A loading stop after the first trip, the engine-off break after the second.
    assert [r["ended_by"] for r in rows] == ["loading stop", "power cycle", "end of log"]
    assert {r["truck"] for r in rows} == {truck_label(0)} and truck_label(1) != truck_label(0)
    assert all(r["truck_source"] == "name" for r in rows)
    for r in rows:
        assert r["status"] == "ok" and r["first_estimate_s"] is not None, r
        assert abs(r["error_pct"]) < 3.0, r
        assert 1.0 < r["distance_km"] < 5.0
        assert r["windows_used"] > 0 and r["start_time"] < r["end_time"]
        # each trip's estimate from its own windows: a power cycle starts the next one too
        assert f"from {r['windows_used']} windows" in r["reason"], r
    # Truck 0 carries more than its maximum laden mass on its first trip, and only then.
    assert [r["overloaded"] for r in rows] == [True, False, False]
    assert rows[0]["mass_kg"] > MAX_LADEN_KG > rows[1]["mass_kg"]


def test_last_trip_mass_equals_replay(
    fleet: Path, serial_table: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows = table(serial_table)
    logs = sorted({r["log"] for r in rows})
    assert {Path(log).name for log in logs} == {*REAL, *DRIVES, "truck000-day01.log"}
    drives = [r for r in rows if Path(r["log"]).name in DRIVES]
    assert [r["trip"] for r in drives] == [1, 1] and drives[0]["mass_kg"] is not None
    for log in logs:
        last = [r for r in rows if r["log"] == log][-1]
        assert last["status"] == "ok"
        assert last["mass_kg"] == replay_final_mass(Path(log), capsys), log
    real = [r for r in rows if Path(r["log"]).name in REAL]
    assert all(r["mass_kg"] is None and r["reason"].startswith("no estimate") for r in real)
    assert Path(serial_table).with_suffix(".csv").read_text().startswith("log,log_sha256,")


def test_the_daemons_configuration_reaches_every_log(
    fleet: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--config: each log is read with the truck section's sources and published under the
    aggregation section, as `vlsd replay --config` (and the daemon) would."""
    log = fleet / "drive.log.gz"
    config = tmp_path / "vlsd.yaml"
    rows = {}
    for name, text in {
        "network": "aggregation:\n  published_from: network\n",
        "speed from 0x31": "truck:\n  sources:\n    speed_mps: 0x31\n",
    }.items():
        config.write_text(text)
        out = tmp_path / f"{len(rows)}.parquet"
        args = [str(log), "-o", str(out), "--config", str(config), "--no-progress"]
        assert main(["fleet", "replay", *args]) == 0
        (rows[name],) = table(out)
    assert rows["network"]["mass_kg"] == replay_final_mass(log, capsys)  # RULE: the network
    assert rows["network"]["reason"].endswith("by the network")
    nothing = rows["speed from 0x31"]
    assert nothing["status"] == "ok" and nothing["mass_kg"] is None
    assert "stale:speed_mps 100 %" in nothing["reason"]


def test_the_daemons_model_and_grade_model_reach_every_log(
    fleet: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--config's model is the one every log is read with (as `vlsd replay --config`), and
    --model goes over it; a grade model the file names that is not there stops the batch."""
    log = fleet / "drive.log.gz"
    tiny = write_tiny_model(tmp_path / "tiny.npz", normalisation=TOP_GEAR_NORMALISATION)
    config = tmp_path / "vlsd.yaml"
    config.write_text(f"model: {tiny}\n")
    masses = {}
    for name, extra in {"config": [], "flag": ["--model", "N4"]}.items():
        out = tmp_path / f"{name}.parquet"
        assert fleet_replay(str(log), "-o", str(out), "--config", str(config), *extra) == 0
        (row,) = table(out)
        masses[name] = row["mass_kg"]
    capsys.readouterr()
    assert main(["replay", str(log), "--json", *RULE, "--model", str(tiny)]) == 0
    tiny_mass = json.loads(capsys.readouterr().out.splitlines()[-1])["mass_kg"]
    assert tiny_mass is not None
    assert masses["config"] == tiny_mass != masses["flag"] == replay_final_mass(log, capsys)
    config.write_text(f"grade_model: {tmp_path / 'absent.npz'}\n")
    out = tmp_path / "absent.parquet"
    assert fleet_replay(str(log), "-o", str(out), "--config", str(config)) == 65
    err = capsys.readouterr().err
    assert "absent.npz" in err and len(err.strip().splitlines()) == 1


def test_bad_logs_are_failed_rows_and_the_batch_resumes(fleet: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.parquet"
    garbage = tmp_path / "garbage.log"
    garbage.write_text("this is no CAN log\n" * 5)
    missing = tmp_path / "missing.log"
    good = fleet / REAL[0]
    assert fleet_replay(str(garbage), str(missing), str(good), "-o", str(out)) == 0
    table_before = table(out)
    rows = {Path(r["log"]).name: r for r in table_before}
    assert rows["garbage.log"]["status"] == "failed"
    assert "expected a CAN log" in rows["garbage.log"]["reason"]
    assert rows["missing.log"]["status"] == "failed" and rows["missing.log"]["trip"] is None
    assert rows[REAL[0]]["status"] == "ok"
    # Again, with a copy under another name and one more log: only the new one is replayed.
    renamed = tmp_path / "again.log"
    shutil.copy(good, renamed)  # same content: skipped by digest
    extra = fleet / REAL[1]
    assert fleet_replay(str(garbage), str(renamed), str(extra), "-o", str(out)) == 0
    after = table(out)
    assert after[: len(rows)] == table_before
    assert [Path(r["log"]).name for r in after[len(rows) :]] == [REAL[1]]


def test_ray_run_equals_serial_run(
    ray_session: None, fleet: Path, serial_table: Path, tmp_path: Path
) -> None:
    serial = [r for r in table(serial_table) if not r["log"].endswith(".MF4")]
    listing = tmp_path / "logs.txt"
    listing.write_text("\n".join(sorted({r["log"] for r in serial})) + "\n")
    out = tmp_path / "ray.parquet"
    masses = str(fleet / "masses.csv")
    assert fleet_replay(str(listing), "-o", str(out), "--workers", "2", "--masses", masses) == 0
    key = lambda r: (r["log"], r["trip"] or 0)  # noqa: E731
    assert sorted(table(out), key=key) == sorted(serial, key=key)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli_fleet_replay(*args: str) -> subprocess.CompletedProcess[str]:
    """`vlsd fleet replay` as its own process, as an outside check calls it (this process may
    hold the module's local Ray, which a second start would only reuse)."""
    command = [sys.executable, "-m", "vlsd", "fleet", "replay", *args, *RULE, "--no-progress"]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """A Ray cluster of its own, as an operator starts one (`ray start --head --block`, another
    process tree than these tests'); its address. Stopped by SIGINT (it ignores SIGTERM)."""
    pytest.importorskip("ray")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's sockets live under it
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
         "--disable-usage-stats", f"--temp-dir={temp}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None, "ray start --head exited"
                assert time.monotonic() < deadline, "the Ray head did not come up in 120 s"
                time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGINT)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
        shutil.rmtree(temp, ignore_errors=True)


def test_a_cluster_started_by_ray_start_runs_the_batch(
    ray_cluster: str, fleet: Path, serial_table: Path, tmp_path: Path
) -> None:
    """`--address` joins a running cluster: its workers replay the logs (absolute paths, readable
    there), and the table equals the serial run's."""
    serial = [r for r in table(serial_table) if not r["log"].endswith(".MF4")]
    listing = tmp_path / "logs.txt"
    listing.write_text("\n".join(sorted({r["log"] for r in serial})) + "\n")
    out = tmp_path / "cluster.parquet"
    masses = str(fleet / "masses.csv")
    done = _cli_fleet_replay(
        str(listing), "-o", str(out), "--address", ray_cluster, "--masses", masses
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"on the Ray cluster at {ray_cluster}, 2 CPUs;" in done.stdout  # its --num-cpus
    key = lambda r: (r["log"], r["trip"] or 0)  # noqa: E731
    assert sorted(table(out), key=key) == sorted(serial, key=key)


def test_an_address_where_no_cluster_answers_is_refused_in_one_line(
    fleet: Path, tmp_path: Path
) -> None:
    pytest.importorskip("ray")
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    out = tmp_path / "t.parquet"
    start = time.monotonic()
    done = _cli_fleet_replay(str(fleet / REAL[0]), "-o", str(out), "--address", address)
    assert done.returncode != 0
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert errors == [
        f"error: cannot reach the Ray cluster at {address}: Connection refused; expected a "
        f"running Ray head there (`ray start --head --port {address.split(':')[1]}` on that host)"
    ]
    assert time.monotonic() - start < 60  # not Ray's own minutes of waiting for it
    assert not out.exists()


def test_truck_named_by_vin_when_no_address_claim(tmp_path: Path) -> None:
    vin = "WDB9634031L738215"
    frames = bam_frames(PGN_VI, (vin + "*").encode(), 0x00, 6, 1000.0)
    frames += [(1000.5 + 0.1 * k, 0x18FEF100, bytes(8)) for k in range(5)]  # CCVS1
    log = tmp_path / "unnamed.log"
    write_log(log, frames)
    out = tmp_path / "t.parquet"
    assert fleet_replay(str(log), "-o", str(out)) == 0
    (row,) = table(out)
    assert (row["truck"], row["truck_source"]) == (vin, "vin")
    assert row["mass_kg"] is None and row["reason"].startswith("no estimate")


def test_without_ray_the_batch_cannot_run(
    fleet: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    out = tmp_path / "t.parquet"
    assert fleet_replay(str(fleet / REAL[0]), "-o", str(out), "--workers", "2") != 0
    assert "pip install 'vlsd[fleet]'" in capsys.readouterr().err
    assert not out.exists()


def test_the_batch_itself_failing_is_an_error(tmp_path: Path) -> None:
    assert fleet_replay(str(tmp_path / "*.log"), "-o", str(tmp_path / "t.parquet")) != 0
    log = tmp_path / "a.log"
    log.write_text("(1.0) can0 18FEF100#0000000000000000\n")
    assert fleet_replay(str(log), "-o", str(tmp_path / "no" / "t.parquet")) != 0


def test_vlsd_run_imports_neither_ray_nor_pyarrow(tmp_path: Path) -> None:
    modules = imported_by_run(tmp_path)
    assert offenders(modules, ("ray", "pyarrow", "vlsd.fleet", "vlsd.cli.fleet")) == []


def test_the_truck_profile_is_checked_against_the_model(fleet: Path, tmp_path: Path) -> None:
    """`--truck` as on replay: a class-2 model is refused for the tractor in one line; the
    tractor's own model runs the batch (its trip fit on the tractor's driveline), the one vlsd
    ships for it when no --model is given."""
    from vlsd import models

    out = tmp_path / "t.parquet"
    log = str(fleet / REAL[0])
    args = ["-o", str(out), "--truck", "class5-tractor"]
    assert fleet_replay(log, *args, "--model", str(models.shipped())) != 0
    assert not out.exists()
    assert fleet_replay(log, *args) == 0
    assert [r["status"] for r in table(out)] == ["ok"]
