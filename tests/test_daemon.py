"""The daemon on python-can's `virtual` bus (in a thread), and as a process under SIGTERM."""

from __future__ import annotations

import io
import json
import logging
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import pytest
from support import write_tiny_model
from test_grade import hill_frames

from vlsd import daemon as daemon_module
from vlsd.cli import main
from vlsd.config import DaemonConfig, parse_config
from vlsd.daemon import EX_IOERR, Daemon, receive_filters
from vlsd.diagnostics import parse_dm1
from vlsd.errors import EX_CONFIG, EX_DATAERR
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import (
    GLOBAL,
    PGN_ACK,
    PGN_ADDRESS_CLAIMED,
    PGN_DM1,
    PGN_REQUEST,
    build_id,
    parse_id,
)
from vlsd.j1939.tp import BamReassembler
from vlsd.publish import PGN_CVW, PGN_VLSD_SOURCES, PGN_VLSD_STATUS
from vlsd.sim.cycle import SpeedTrace, tailored_wltc
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun, ManoeuvreRun, RunSpec
from vlsd.sim.traffic import CAB_CONTROLLER, ENGINE
from vlsd.statefile import save_state

ROOT = Path(__file__).resolve().parent.parent
TESTER_SA = 0x21


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("model") / "tiny.npz"
    return write_tiny_model(path, DaemonConfig().pipeline_config())  # the daemon's default


def settings(model: Path, state: Path, channel: str, **extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "bus": {"interface": "virtual", "channel": channel},
        "model": str(model),
        "state_file": str(state),
    }
    doc.update(extra)
    return doc


class Running:
    """A daemon running in a thread on a fresh virtual channel, and a tester bus beside it."""

    def __init__(self, doc: dict[str, Any], out: io.StringIO | None = None) -> None:
        self.config: DaemonConfig = parse_config(doc)
        # created first: a virtual bus only hears frames sent after it exists
        self.tester = can.Bus(
            interface="virtual",
            channel=self.config.bus.channel,
            preserve_timestamps=True,
            ignore_config=True,
        )
        self.daemon = Daemon(self.config, out=out)
        self.code: int | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.code = self.daemon.run()
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def __enter__(self) -> Running:
        self.thread.start()
        assert self.daemon.ready.wait(10.0), self.error
        return self

    def stop(self) -> int | None:
        self.daemon.request_stop()
        self.thread.join(5.0)
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error
        return self.code

    def __exit__(self, *exc: object) -> None:
        if self.thread.is_alive():
            self.stop()
        self.tester.shutdown()

    def send(self, can_id: int, data: bytes, timestamp: float | None = None) -> None:
        self.tester.send(
            can.Message(
                arbitration_id=can_id,
                data=data,
                is_extended_id=True,
                timestamp=time.time() if timestamp is None else timestamp,
            )
        )

    def expect(self, match: Callable[[can.Message], bool], timeout_s: float = 3.0) -> can.Message:
        """The next frame from the daemon that `match` accepts (others are skipped)."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            msg = self.tester.recv(left)
            if msg is not None and match(msg):
                return msg
        raise AssertionError("expected frame did not arrive")


def is_pgn(pgn: int) -> Callable[[can.Message], bool]:
    return lambda m: parse_id(m.arbitration_id).pgn == pgn


def request(pgn: int, da: int = GLOBAL) -> tuple[int, bytes]:
    return build_id(PGN_REQUEST, TESTER_SA, 6, da), pgn.to_bytes(3, "little")


def decode(msg: can.Message) -> dict[str, float | None]:
    ident = parse_id(msg.arbitration_id)
    decoded = Codec.default().decode(ident.pgn, ident.sa, bytes(msg.data))
    assert decoded is not None
    return decoded.values


def channel() -> str:
    return f"vlsd-test-{uuid.uuid4().hex[:8]}"


def test_claims_broadcasts_not_available_answers_requests_and_survives_garbage(
    model_path: Path, tmp_path: Path
) -> None:
    doc = settings(model_path, tmp_path / "state.json", channel())
    with Running(doc) as r:
        claim = r.expect(lambda m: True)  # the very first frame
        ident = parse_id(claim.arbitration_id)
        assert (ident.pgn, ident.sa) == (PGN_ADDRESS_CLAIMED, 128)
        assert bytes(claim.data) == r.config.j1939.full_name.to_bytes()
        cvw = r.expect(is_pgn(PGN_CVW))
        assert cvw.timestamp - claim.timestamp >= 0.25  # nothing but the claim for 250 ms
        assert bytes(cvw.data[:4]) == b"\xff\xff\xff\xff"  # not available: no estimate yet
        status = decode(r.expect(is_pgn(PGN_VLSD_STATUS)))
        assert status["state"] == 0.0
        assert status["main_rejection"] is None  # 15: no sample evaluated yet

        # garbage: a short EEC1, a standard frame, a short request, a BAM without packets
        r.send(build_id(0xF004, 0x00, 3), b"\x01")
        r.tester.send(can.Message(arbitration_id=0x123, data=b"\x00", is_extended_id=False))
        r.send(build_id(PGN_REQUEST, TESTER_SA, 6, 128), b"\x70")
        r.send(build_id(0xEC00, 0x00, 7), bytes((0x20, 40, 0, 6, 0xFF, 0xE3, 0xFE, 0)))

        r.send(*request(PGN_CVW, da=128))
        answer = r.expect(is_pgn(PGN_CVW), 1.0)
        assert parse_id(answer.arbitration_id).sa == 128
        r.send(*request(0xFEEA, da=128))  # VW: not ours
        nack = r.expect(is_pgn(PGN_ACK), 1.0)
        assert bytes(nack.data) == bytes((1, 0xFF, 0xFF, 0xFF, TESTER_SA, 0xEA, 0xFE, 0x00))
        r.send(*request(PGN_ADDRESS_CLAIMED))
        again = r.expect(is_pgn(PGN_ADDRESS_CLAIMED), 1.0)
        assert bytes(again.data) == bytes(claim.data)
        assert r.stop() == 0
        node = r.daemon.node
        assert node is not None and node.counters["short_requests"] == 1
        session = r.daemon.session
        assert session is not None and session.stats().events["short_frame"] == 1
        assert r.daemon.stats.frame_exceptions == 0
    assert not (tmp_path / "state.json").exists()  # nothing converged: nothing to keep


def drive_frames(seconds: float = 14.0) -> list[tuple[float, int, bytes]]:
    run = ManoeuvreRun(RunSpec(mass_kg=9000.0, seed=1), Manoeuvre(70.0, 0.5, 0.9, 1.0, seconds))
    return list(run.frames())


def test_converges_saves_state_and_a_restart_holds_it(
    model_path: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    state = tmp_path / "state.json"
    extra = {
        "aggregation": {"min_windows": 1, "published_from": "network"},
        "truck": {"reference_torque_nm": 1200},
    }
    out = io.StringIO()
    caplog.set_level(logging.INFO, logger="vlsd.daemon")
    with Running(settings(model_path, state, channel(), **extra), out=out) as r:
        r.expect(is_pgn(PGN_ADDRESS_CLAIMED))
        for frame in drive_frames():
            msg = to_message(frame)
            msg.is_rx = False
            r.tester.send(msg)
        cvw = r.expect(lambda m: is_pgn(PGN_CVW)(m) and m.data[0] != 0xFF, 10.0)
        mass = decode(cvw)["powered_vehicle_weight_kg"]
        assert mass is not None and decode(cvw)["gross_combination_weight_kg"] == mass
        status = decode(r.expect(is_pgn(PGN_VLSD_STATUS), 2.0))
        assert status["state"] == 2.0
        assert (status["windows_used"] or 0) >= 1
        assert r.stop() == 0
        published = r.daemon.published
        assert published is not None and published.state == "converged"
    saved = json.loads(state.read_text())
    assert abs(saved["mass_kg"] - mass) <= 10.0
    assert saved["mass_kg"] == pytest.approx(published.mass_kg)
    lines = out.getvalue().splitlines()
    assert lines and all(line.startswith("t_s=") for line in lines)
    assert "state=converged" in lines[-1]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len([w for w in warnings if "EC1 reference torque" in w]) == 1

    # a restart publishes the saved mass as "held" from its first CVW on
    with Running(settings(model_path, state, channel(), **extra)) as r2:
        held = decode(r2.expect(is_pgn(PGN_CVW)))
        assert held["powered_vehicle_weight_kg"] == pytest.approx(round(saved["mass_kg"] / 10) * 10)
        assert decode(r2.expect(is_pgn(PGN_VLSD_STATUS)))["state"] == 3.0
        assert r2.stop() == 0
    assert json.loads(state.read_text()) == saved  # held, not converged: the file is kept


class BrokenBus(can.BusABC):
    """Receiving fails (a vanished interface); sending may fail too."""

    def __init__(self, send_fails: bool = False, recv_fails: bool = True) -> None:
        super().__init__(channel="broken")
        self.send_fails = send_fails
        self.recv_fails = recv_fails

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.send_fails:
            raise can.CanOperationError("No buffer space available")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.recv_fails:
            raise can.CanOperationError("Network is down")
        time.sleep(timeout or 0.0)
        return None, False


def test_bus_failures_end_the_process_with_ioerr(
    model_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = parse_config(settings(model_path, tmp_path / "s.json", "x"))
    assert Daemon(cfg, bus=BrokenBus()).run() == EX_IOERR
    monkeypatch.setattr(daemon_module, "SEND_FAILURE_LIMIT_S", 0.2)
    cfg = parse_config(settings(model_path, tmp_path / "s.json", "x", broadcast_period_s=0.1))
    bus = SilentBusOnItsOwnClock()
    daemon = Daemon(cfg, bus=bus, clock=lambda: bus.now_s)
    assert daemon.run() == EX_IOERR
    # It gives up once sends have failed for the limit: within one receive wait after it.
    assert 0.2 < bus.now_s <= 0.2 + daemon_module.MAX_WAIT_S
    assert daemon.stats.sent == 0 and daemon.stats.send_failures >= 2


class SilentBusOnItsOwnClock(BrokenBus):
    """Sending fails, nothing arrives, and each receive wait advances the daemon's clock
    (injected) instead of sleeping; it stops the daemon after 60 s of that clock."""

    def __init__(self) -> None:
        super().__init__(send_fails=True, recv_fails=False)
        self.now_s = 0.0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.now_s > 60.0:
            raise can.CanOperationError("still sending after 60 s")
        self.now_s += max(timeout or 0.0, 0.001)
        return None


def test_model_that_does_not_fit_the_configuration_is_refused(
    model_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "vlsd.yaml"
    doc = settings(model_path, tmp_path / "s.json", "x", truck={"top_gear": 12})
    path.write_text(json.dumps(doc))  # JSON is YAML
    assert main(["run", "--config", str(path)]) == EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: config: truck.top_gear: expected 6 (the model tiny.npz was trained with it), "
        "but got 12"
    ]
    path.write_text(json.dumps(settings(tmp_path / "none.npz", tmp_path / "s.json", "x")))
    assert main(["run", "--config", str(path)]) == EX_DATAERR
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: model {tmp_path / 'none.npz'}: no such file"]


def test_receive_filters_match_pgns_at_any_priority_and_source() -> None:
    bus = can.Bus(interface="virtual", channel=channel(), ignore_config=True)
    try:
        bus.set_filters(receive_filters("accs"))  # type: ignore[arg-type]

        def passes(can_id: int) -> bool:
            return bus._matches_filters(can.Message(arbitration_id=can_id, is_extended_id=True))

        assert passes(build_id(0xF004, 0x00, 3)) and passes(build_id(0xF004, 0x17, 7))
        assert passes(build_id(0xF02D, 0x0B, 2))  # ACCS
        assert not passes(build_id(0xF009, 0x0B, 6))  # VDC2 is not the configured source
        assert passes(build_id(PGN_REQUEST, 0x21, 6, 0x80))  # PDU1 to any destination
        assert passes(build_id(0xEB00, 0x00, 7, GLOBAL))
        assert not passes(build_id(0xFECA, 0x00, 6))  # DM1: not read
    finally:
        bus.shutdown()


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    yield sock, str(path)
    sock.close()


def wait_for(sock: socket.socket, prefix: str, timeout_s: float, seen: list[str]) -> str:
    end = time.monotonic() + timeout_s
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            text = sock.recv(4096).decode()
        except TimeoutError:
            break
        seen.append(text)
        if text.startswith(prefix):
            return text
    raise AssertionError(f"no {prefix} in {seen}")


def test_process_notifies_ready_and_watchdog_and_exits_0_on_sigterm(
    model_path: Path, tmp_path: Path, manager: tuple[socket.socket, str]
) -> None:
    sock, address = manager
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"version": 1, "mass_kg": 9000.0}))
    config = tmp_path / "vlsd.yaml"
    config.write_text(json.dumps(settings(model_path, state, "proc", log_level="info")))
    env = dict(os.environ, NOTIFY_SOCKET=address, WATCHDOG_USEC="200000")
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlsd", "run", "--config", str(config)],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: list[str] = []
    try:
        ready = wait_for(sock, "READY=1", 30.0, seen)
        assert "STATUS=held 9000 kg" in ready
        wait_for(sock, "WATCHDOG=1", 2.0, seen)
        proc.send_signal(signal.SIGTERM)
        wait_for(sock, "STOPPING=1", 5.0, seen)
        _, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "SIGTERM: stopping" in err
    assert json.loads(state.read_text())["mass_kg"] == 9000.0


# -- abuse, diagnostics and bus faults, on the daemon's own (injected) clock


class ScriptedBus(can.BusABC):
    """Frames arrive at their scripted times on a clock of the bus's own: a receive wait moves
    the clock to the next frame or to the end of the wait, never sleeps. What the daemon sends
    is kept with its time; `send_fails_until_s` refuses sends before that time ("Network is
    down"). The daemon is stopped once the clock passes `end_s`."""

    def __init__(
        self,
        frames: list[tuple[float, can.Message]],
        end_s: float,
        send_fails_until_s: float = -1.0,
    ) -> None:
        super().__init__(channel="scripted")
        self.frames = sorted(frames, key=lambda f: f[0])
        self.end_s = end_s
        self.send_fails_until_s = send_fails_until_s
        self.now_s = 0.0
        self.sent: list[tuple[float, can.Message]] = []
        self.daemon: Daemon | None = None
        self._next = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.now_s < self.send_fails_until_s:
            raise can.CanOperationError("Network is down")
        self.sent.append((self.now_s, msg))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.now_s > self.end_s and self.daemon is not None:
            self.daemon.request_stop()
        wait_end = self.now_s + max(timeout or 0.0, 1e-4)
        if self._next < len(self.frames) and self.frames[self._next][0] <= wait_end:
            t, msg = self.frames[self._next]
            self._next += 1
            self.now_s = max(self.now_s, t)
            msg.timestamp = self.now_s
            return msg
        self.now_s = wait_end
        return None

    def shutdown(self) -> None:
        super().shutdown()

    def of_pgn(self, pgn: int, since_s: float = 0.0) -> list[tuple[float, can.Message]]:
        return [
            (t, m) for t, m in self.sent if parse_id(m.arbitration_id).pgn == pgn and t >= since_s
        ]


def dm1_payloads(bus: ScriptedBus, since_s: float = 0.0) -> list[bytes]:
    """The DM1 payloads the daemon sent: single frames, and BAMs reassembled."""
    bam = BamReassembler()
    out = []
    for t, m in bus.sent:
        if t < since_s:
            continue
        if parse_id(m.arbitration_id).pgn == PGN_DM1:
            out.append(bytes(m.data))
        done = bam.feed(m.arbitration_id, bytes(m.data), t)
        if done is not None and done.pgn == PGN_DM1:
            out.append(done.payload)
    return out


def run_scripted(
    model: Path, tmp_path: Path, bus: ScriptedBus, **extra: Any
) -> tuple[Daemon, ScriptedBus]:
    cfg = parse_config(settings(model, tmp_path / "s.json", "x", **extra))
    daemon = Daemon(cfg, bus=bus, clock=lambda: bus.now_s)
    bus.daemon = daemon
    try:
        assert daemon.run() == 0
    finally:
        bus.shutdown()
    return daemon, bus


def ext(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True)


@pytest.mark.parametrize("rate_hz", [50, 1000])
def test_cvw_and_status_keep_their_periods_under_a_request_flood(
    model_path: Path, tmp_path: Path, rate_hz: int
) -> None:
    """Requests to our address for random PGNs from 0.5 s to 10.5 s: CVW and VLSD_STATUS are
    counted over those 10 s of the daemon's clock."""
    rng = random.Random(rate_hz)
    frames = [
        (0.5 + k / rate_hz, ext(*request(rng.randrange(0x100, 0xEF00) & 0xFF00, da=128)))
        for k in range(10 * rate_hz)
    ]
    daemon, bus = run_scripted(model_path, tmp_path, ScriptedBus(frames, end_s=10.6))
    window = [(t, m) for t, m in bus.sent if 0.5 <= t < 10.5]
    count = Counter(parse_id(m.arbitration_id).pgn for _, m in window)
    dm1_bams = [
        m for _, m in window if parse_id(m.arbitration_id).pgn == 0xEC00 and m.data[0] == 0x20
    ]
    assert count[PGN_CVW] == 10 and count[PGN_VLSD_STATUS] == 10
    assert count[PGN_DM1] + len(dm1_bams) == 10  # one frame, or a BAM when several codes
    assert 0 < count[PGN_ACK] <= 5 + 20 * 10  # NACKs within the answers' budget
    node = daemon.node
    assert node is not None and node.counters["requests"] == 10 * rate_hz
    assert node.counters["tx_queue_full"] + node.counters["answers_late"] > 0


def test_a_claim_flood_is_defended_at_a_bounded_rate_and_broadcast_goes_on(
    model_path: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    higher = int.from_bytes(DaemonConfig().j1939.full_name.to_bytes(), "little") + 1
    spoof = (build_id(PGN_ADDRESS_CLAIMED, 128, 6), higher.to_bytes(8, "little"))
    frames = [(0.5 + k / 50, ext(*spoof)) for k in range(468)]  # 50/s for 9.36 s
    with caplog.at_level(logging.INFO, logger="vlsd.daemon"):
        daemon, bus = run_scripted(model_path, tmp_path, ScriptedBus(frames, end_s=10.6))
    claims = bus.of_pgn(PGN_ADDRESS_CLAIMED, since_s=0.5)
    assert all(parse_id(m.arbitration_id).sa == 128 for _, m in claims)
    assert len(claims) <= 1 + 9.36 / 0.2 + 1
    assert len([t for t, _ in bus.of_pgn(PGN_CVW) if 0.5 <= t < 10.5]) == 10
    assert len([t for t, _ in bus.of_pgn(PGN_VLSD_STATUS) if 0.5 <= t < 10.5]) == 10
    assert daemon.node is not None and daemon.node.counters["contests_won"] == 468
    summary = [r.getMessage() for r in caplog.records if r.getMessage().startswith("network")]
    assert 1 <= len(summary) <= 2  # one line per 10 s, not one per frame
    assert "contests won" in summary[0] and "now SA 128 claimed" in summary[0]


def test_a_claim_the_bus_refused_is_sent_again_and_nothing_else_goes_first(
    model_path: Path, tmp_path: Path
) -> None:
    bus = ScriptedBus([], end_s=3.0, send_fails_until_s=1.0)  # the link is down for 1 s
    daemon, bus = run_scripted(model_path, tmp_path, bus)
    first = bus.sent[0]
    assert parse_id(first[1].arbitration_id).pgn == PGN_ADDRESS_CLAIMED
    assert 1.0 <= first[0] <= 1.0 + 0.25 + daemon_module.MAX_WAIT_S
    others = [t for t, m in bus.sent if parse_id(m.arbitration_id).pgn != PGN_ADDRESS_CLAIMED]
    assert others and min(others) >= first[0] + 0.25  # the 250 ms count from the claim sent
    assert daemon.node is not None and daemon.node.counters["claims_not_sent"] >= 3


def test_dm1_rts_abort_other_mass_and_bus_errors(
    model_path: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cvw_other = ext(
        build_id(PGN_CVW, 0x2B, 6),
        Codec.default().encode(
            "CVW", {"powered_vehicle_weight_kg": 11000.0, "gross_combination_weight_kg": 11000.0}
        ),
    )
    rts = ext(build_id(0xEC00, TESTER_SA, 7, 128), bytes((0x10, 100, 0, 15, 0xFF, 0xE3, 0xFE, 0)))
    busoff = can.Message(arbitration_id=0x40, data=bytes(8), is_error_frame=True)
    passive = can.Message(arbitration_id=0x04, data=bytes((0, 0x10, 0, 0, 0, 0, 0, 0)))
    passive.is_error_frame = True
    restarted = can.Message(arbitration_id=0x100, data=bytes(8), is_error_frame=True)
    frames = [(1.0, rts), (1.5, ext(*request(0xFECA, da=128)))]
    frames += [(2.0 + k, cvw_other) for k in range(3)]
    frames += [(3.0 + k * 0.01, passive) for k in range(20)]  # 20 frames, one change
    frames += [(3.5, busoff), (3.6, restarted)]
    with caplog.at_level(logging.INFO, logger="vlsd.daemon"):
        daemon, bus = run_scripted(
            model_path, tmp_path, ScriptedBus(frames, end_s=5.0), state_file=None
        )
    abort = [m for _, m in bus.of_pgn(0xEC00) if parse_id(m.arbitration_id).da == TESTER_SA]
    assert [bytes(m.data) for m in abort] == [bytes((0xFF, 1, 0xFF, 0xFF, 0xFF, 0xE3, 0xFE, 0))]
    dm1 = dm1_payloads(bus)
    assert len(dm1) >= 4  # every second (a request while a BAM goes out waits for the next)
    # no truck on the bus: inputs not received (FMI 9), none of our own faults
    lamp, dtcs = parse_dm1(dm1[0])
    assert lamp == 0 and {(d.spn, d.fmi) for d in dtcs} == {
        (spn, 9) for spn in (84, 190, 513, 91, 597, 523)
    }
    lamp, dtcs = parse_dm1(dm1[-1])  # frames arrived (not the truck's): what the gate refused
    assert lamp == 0 and (84, 9) in {(d.spn, d.fmi) for d in dtcs}
    assert daemon.published is not None and daemon.published.mass_kg is None
    assert daemon.other_diff_pct is None  # no mass of ours: nothing to compare
    warnings = [r.getMessage() for r in caplog.records if "CAN controller" in r.getMessage()]
    assert [w.split(" (")[0] for w in warnings] == [
        "CAN controller error-passive",
        "CAN controller bus-off",
        "CAN controller error-active",
    ]
    assert daemon.stats.error_frames == 22


def test_another_nodes_mass_is_compared_not_taken_and_own_faults_light_the_amber_lamp(
    model_path: Path, tmp_path: Path
) -> None:
    state = tmp_path / "state.json"
    save_state(
        state,
        {"mass_kg": 9000.0, "spread_kg": 100.0, "t_s": 1.0, "windows_used": 5, "model": "x"},
    )
    other = Codec.default().encode(
        "CVW", {"powered_vehicle_weight_kg": 11000.0, "gross_combination_weight_kg": 11000.0}
    )
    frames = [(1.0 + k, ext(build_id(PGN_CVW, 0x2B, 6), other)) for k in range(4)]
    _, bus = run_scripted(
        model_path,
        tmp_path,
        ScriptedBus(frames, end_s=5.0),
        state_file=str(state),
        j1939={"compare_tolerance_pct": 15.0},
    )
    ours = [decode(m) for t, m in bus.of_pgn(PGN_CVW) if parse_id(m.arbitration_id).sa == 128]
    assert {c["gross_combination_weight_kg"] for c in ours} == {9000.0}  # never theirs
    status = decode(bus.of_pgn(PGN_VLSD_STATUS, since_s=2.5)[-1][1])
    assert status["other_mass_diff_pct"] == -18.0  # (9000 - 11000) / 11000, 1 %/bit
    lamp, dtcs = parse_dm1(dm1_payloads(bus, since_s=2.5)[-1])
    assert (520196, 2) in {(d.spn, d.fmi) for d in dtcs}
    assert lamp == 0x04  # amber: our own fault (a mass that disagrees)

    state.write_text("{not json")  # set aside at start: the state-file fault
    _, bus = run_scripted(model_path, tmp_path, ScriptedBus([], end_s=2.5), state_file=str(state))
    lamp, dtcs = parse_dm1(dm1_payloads(bus)[-1])
    assert (520193, 31) in {(d.spn, d.fmi) for d in dtcs} and lamp == 0x04


def test_sources_are_broadcast_each_period_and_no_estimate_is_logged_in_words(
    model_path: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A truck at 40 km/h whose cab controller (0x31) sends CCVS1 too, with the brake switch
    (speed not available there), the engine (0x00) the speed: VLSD_SOURCES names each sender
    once a second, and the log says why there is no estimate."""
    sensors = SensorConfig(gearbox="automated", quirks=("cab_ccvs1",))
    run = ManoeuvreRun(
        RunSpec(mass_kg=9000.0, seed=3, sensors=sensors, start_s=0.5),
        Manoeuvre(40.0, 0.0, 1.0, 1.0, 8.0),
    )
    frames = [(t, to_message((t, can_id, data))) for t, can_id, data in run.frames()]
    with caplog.at_level(logging.INFO, logger="vlsd.daemon"):
        _, bus = run_scripted(model_path, tmp_path, ScriptedBus(frames, end_s=8.6))
    sources = bus.of_pgn(PGN_VLSD_SOURCES, since_s=0.5)
    assert 7 <= len(sources) <= 9  # one a second
    assert all(0.9 <= b[0] - a[0] <= 1.1 for a, b in zip(sources, sources[1:], strict=False))
    last = decode(sources[-1][1])
    assert (last["speed_mps"], last["brake_switch"]) == (ENGINE, CAB_CONTROLLER)
    assert bytes(sources[-1][1].data)[0] == 0x00 and bytes(sources[-1][1].data)[5] == 0x31
    why = [r.getMessage() for r in caplog.records if r.getMessage().startswith("no estimate")]
    assert why and all(
        re.match(r"no estimate yet: speed never reached 60 km/h \(highest 4\d km/h\)", w)
        for w in why
    )


class BusyBus(ScriptedBus):
    """A full bus: a frame is always waiting, so recv returns the next one at once whatever
    the timeout, and a periodic group's due time is always passed by a frame arriving."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._next >= len(self.frames):
            return super().recv(timeout)
        t, msg = self.frames[self._next]
        self._next += 1
        self.now_s = max(self.now_s, t)
        msg.timestamp = self.now_s
        return msg


def test_periodic_groups_sent_on_a_frame_carry_this_periods_data(
    model_path: Path, tmp_path: Path
) -> None:
    """The node sends due groups from on_frame too: on a bus where a frame is always waiting,
    VLSD_SOURCES and DM1 must be refreshed before the frame reaches the node, else each carries
    the data of a period before (here: never refreshed at all)."""
    run = ManoeuvreRun(
        RunSpec(mass_kg=9000.0, seed=3, start_s=0.5), Manoeuvre(40.0, 0.0, 1.0, 1.0, 6.0)
    )
    frames = [(t, to_message((t, can_id, data))) for t, can_id, data in run.frames()]
    _, bus = run_scripted(model_path, tmp_path, BusyBus(frames, end_s=6.6))
    sources = bus.of_pgn(PGN_VLSD_SOURCES, since_s=1.6)
    assert len(sources) >= 4
    assert all(decode(m)["speed_mps"] == ENGINE for _, m in sources)
    received = [{(d.spn, d.fmi) for d in parse_dm1(p)[1]} for p in dm1_payloads(bus, 1.6)]
    assert len(received) >= 4
    assert all((190, 9) not in codes for codes in received)  # engine speed is arriving


def test_the_trip_fit_is_broadcast_between_windows(model_path: Path, tmp_path: Path) -> None:
    """The tailored WLTC's first 420 s: no top-gear window, but the trip fit (4th to 6th from
    30 km/h) becomes sure (to 1 % here, and without the default's 10 s of the network's gate),
    and CVW carries it from then on without waiting for a window."""
    whole = tailored_wltc()
    keep = whole.t_s <= 420.0
    trace = SpeedTrace(whole.t_s[keep], whole.speed_mps[keep])
    frames = list(CycleRun(RunSpec(mass_kg=9300.0, seed=3), trace).frames())
    t0 = frames[0][0]
    script = [(t - t0, to_message((t, can_id, data))) for t, can_id, data in frames]
    sure = {"aggregation": {"fit": {"max_se_pct": 1.0, "min_gated_seconds": 0}}}
    daemon, bus = run_scripted(model_path, tmp_path, ScriptedBus(script, 421.0), **sure)
    published = daemon.published
    assert published is not None and published.state == "converged"
    assert published.source == "fit" and published.windows_used == 0
    masses = [decode(m)["powered_vehicle_weight_kg"] for _, m in bus.of_pgn(PGN_CVW)]
    carried = [m for m in masses if m is not None]
    assert carried and abs(carried[-1] - 9300.0) < 0.015 * 9300.0
    assert masses[0] is None  # nothing known at the start


@pytest.mark.parametrize("carried", ["good", "bad"])
def test_a_grade_model_starts_from_the_offset_the_state_file_carried(
    model_path: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, carried: str
) -> None:
    """`grade_model:` takes the windows on grades once the accelerometer's offset is known: from
    the state file at once (the grade otherwise takes 5 km), which keeps it for the next trip."""
    graded = replace(DaemonConfig().pipeline_config(), grade_input=True)
    grade = write_tiny_model(tmp_path / "grade.npz", graded)
    frames, bias = hill_frames()
    t0 = frames[0][0]
    script = [(t - t0, to_message((t, can_id, data))) for t, can_id, data in frames]
    offset = {"offset_mps2": bias, "distance_m": 50_000.0}
    state = tmp_path / "s.json"
    save_state(state, {"mass_kg": 9000.0, "accel_offset": offset if carried == "good" else [1]})
    caplog.set_level(logging.INFO, logger="vlsd.daemon")
    extra = {
        "grade_model": str(grade),
        "aggregation": {"min_windows": 1, "published_from": "network"},
    }
    bus = ScriptedBus(script, script[-1][0] + 0.5)
    daemon, _ = run_scripted(model_path, tmp_path, bus, **extra)
    assert daemon.session is not None
    used = daemon.session.stats().grade_windows
    saved = json.loads(state.read_text())
    warned = [r.getMessage() for r in caplog.records if "accel_offset ignored" in r.getMessage()]
    if carried == "good":
        assert used > 0 and not warned
        distance = saved["accel_offset"]["distance_m"]
        assert distance > 50_000.0  # and on from there: the climb's grade weighs in by distance
        climb = 9.81 * math.sin(math.atan(0.02)) * (distance - 50_000.0)
        want = (bias * 50_000.0 + climb) / distance
        assert saved["accel_offset"]["offset_mps2"] == pytest.approx(want, abs=0.001)
    else:  # one line, the held mass kept, the grade model idle until the offset is known
        assert used == 0 and len(warned) == 1 and "expected an object" in warned[0]
        assert daemon.session.stats().published.mass_kg is not None
