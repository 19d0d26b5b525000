"""`vlsd simulate`: the contract, real log formats read back, periods, determinism, bad input."""

from __future__ import annotations

import csv
import statistics
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import can
import pytest

from vlsd.cli import main
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_ADDRESS_CLAIMED, PGN_TP_CM, parse_id
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

REPO = Path(__file__).resolve().parents[1]
CODEC = Codec()


@pytest.fixture(scope="module")
def cycle_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cycle") / "truck.log"
    assert main(["simulate", "cycle", "--mass-kg", "9000", "--seed", "3", "-o", str(path)]) == 0
    return path


def test_cycle_contract_log_and_truth(cycle_log: Path) -> None:
    truth = cycle_log.with_name("truck.truth.csv")
    assert cycle_log.exists() and truth.exists()
    with open(truth) as f:
        rows = list(csv.DictReader(f))
    for col in ("t_s", "mass_kg", "speed_mps", "accel_mps2", "gear", "grade_rad"):
        assert col in rows[0]
    assert {float(r["mass_kg"]) for r in rows} == {9000.0}
    assert max(float(r["speed_mps"]) for r in rows) * 3.6 <= 91.0
    assert {int(r["gear"]) for r in rows} >= {1, 6}
    assert float(rows[-1]["t_s"]) - float(rows[0]["t_s"]) > 1500
    # the truth's clock is the log's clock
    first = next(iter(can.LogReader(str(cycle_log))))
    assert abs(first.timestamp - float(rows[0]["t_s"])) < 0.01


def test_log_reads_back_with_groups_at_their_periods(cycle_log: Path) -> None:
    times: dict[tuple[int, int], list[float]] = defaultdict(list)
    claims = 0
    bam = 0
    first_other: float | None = None
    for msg in can.LogReader(str(cycle_log)):
        assert msg.is_extended_id
        jid = parse_id(msg.arbitration_id)
        if jid.pgn == PGN_ADDRESS_CLAIMED:
            claims += 1
            assert first_other is None, "address claims come before any other traffic"
            continue
        first_other = msg.timestamp if first_other is None else first_other
        if jid.pgn == PGN_TP_CM:
            bam += 1
        times[(jid.pgn, jid.sa)].append(msg.timestamp)
    assert claims == 4
    sources = {
        "EEC1": 0x00, "EEC2": 0x00, "EEC3": 0x00, "CCVS1": 0x00,
        "ETC1": 0x03, "ETC2": 0x03, "VDC2": 0x0B, "ACCS": 0x0B,
    }  # fmt: skip
    for name, sa in sources.items():
        g = CODEC.group(name)
        ts = times[(g.pgn, sa)]
        gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
        assert g.cycle_time_ms is not None
        assert statistics.median(gaps) == pytest.approx(g.cycle_time_ms / 1000, rel=0.05), name
        assert max(gaps) < 2 * g.cycle_time_ms / 1000, f"{name} has a hole"
    dm1 = times[(0xFECA, 0x00)]
    assert statistics.median(b - a for a, b in zip(dm1, dm1[1:], strict=False)) == pytest.approx(1)
    assert bam == pytest.approx(1600 / 5, abs=3)  # EC1 every 5 s


def test_cantools_decodes_the_log_with_our_dbc(cycle_log: Path) -> None:
    head = "".join(cycle_log.read_text().splitlines(keepends=True)[:3000])
    out = subprocess.run(
        # J1939 ids are matched without priority and source address
        [
            sys.executable,
            "-m",
            "cantools",
            "decode",
            "-s",
            "-m",
            "0x03FFFF00",
            str(REPO / "dbc/vlsd.dbc"),
        ],
        input=head,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "EEC1(" in out and "CCVS1(" in out and "ETC1(" in out and "VDC2(" in out
    assert "WheelBasedVehicleSpeed: 0.0 km/h" in out  # standing at the start of the cycle


def _manoeuvre_bytes(seed: int) -> list[tuple[float, int, bytes]]:
    run = ManoeuvreRun(RunSpec(mass_kg=8000, seed=seed), Manoeuvre(80, 0.0, 1.0, 1.0))
    return list(run.frames())


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    a, b, c = _manoeuvre_bytes(5), _manoeuvre_bytes(5), _manoeuvre_bytes(6)
    assert a == b
    assert a != c


def test_same_seed_same_log_bytes(tmp_path: Path) -> None:
    args = ["simulate", "manoeuvre", "--mass-kg", "8000", "--seed", "9"]
    assert main([*args, "-o", str(tmp_path / "a.log")]) == 0
    assert main([*args, "-o", str(tmp_path / "b.log")]) == 0
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()
    assert (tmp_path / "a.truth.csv").read_bytes() == (tmp_path / "b.truth.csv").read_bytes()


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc"])
def test_other_log_formats_by_suffix(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    assert main(["simulate", "manoeuvre", "--mass-kg", "8000", "-o", str(path)]) == 0
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) == len(_manoeuvre_bytes(0))
    assert {parse_id(m.arbitration_id).pgn for m in msgs} >= {0xF004, 0xFEF1}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["cycle", "--mass-kg", "-5"], "--mass-kg: Expected a mass"),
        (["cycle", "--mass-kg", "90000"], "mass"),
        (["cycle"], "--mass-kg"),
        (["cycle", "--mass-kg", "9000", "--interface", "nosuchbus"], "interface"),
    ],
)
def test_bad_arguments_one_line_error_no_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "x.log"
    code = main(["simulate", *args, "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err.startswith("error:") and message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "manoeuvre", "--mass-kg", "8000", "-o", "/nonexistent/dir/x.log"])
    assert code == 73
    assert "does not exist" in capsys.readouterr().err
    code = main(["simulate", "manoeuvre", "--mass-kg", "8000", "-o", str(tmp_path / "x.xyz")])
    assert code == 64 and list(tmp_path.iterdir()) == []


def test_failure_mid_run_leaves_no_partial_file(tmp_path: Path) -> None:
    from vlsd.sim.output import write_log

    def frames():  # type: ignore[no-untyped-def]
        yield (0.0, 0x18FEF100, bytes(8))
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_log(tmp_path / "x.log", frames(), [], ())
    assert list(tmp_path.iterdir()) == []


def test_frames_onto_a_python_can_bus() -> None:
    channel = "vlsd-test-sim"
    received: list[can.Message] = []
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as rx:
        args = ["simulate", "manoeuvre", "--mass-kg", "8000", "--interface", "virtual",
                "--channel", channel, "--rate", "50"]  # fmt: skip
        t = threading.Thread(target=main, args=(args,))
        t.start()
        while t.is_alive() or received and received[-1] is not None:
            msg = rx.recv(timeout=0.5)
            if msg is None:
                if not t.is_alive():
                    break
                continue
            received.append(msg)
        t.join()
    assert len(received) == len(_manoeuvre_bytes(0))
    assert parse_id(received[0].arbitration_id).pgn == PGN_ADDRESS_CLAIMED
