"""`vlsd run` on a real vcan0 against misbehaving parties and an independent J1939 stack.

The misbehaving parties are can-utils (`cangen` floods) and a second python-can node (a spoofer
that answers every claim of ours with a lower NAME). The independent peer is the Linux kernel's
own J1939 stack (can-j1939, loaded by the guest) driven by can-utils' `j1939acd` (an address
claiming daemon) and `testj1939` (sends over the kernel's transport protocol), and a J1939
socket of our own that receives our CVW through the kernel.

Counts, not timings, are asserted where a one-CPU guest may be slow: CVW frames per flood,
claims per contest, which frames went out; times only as bounds of seconds.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from daemon_support import (
    DAEMON_SA,
    PGN_ADDRESS_CLAIMED,
    PGN_CVW,
    PGN_DM1,
    PGN_TP_CM,
    PGN_VLSD_STATUS,
    DaemonProcess,
    Timed,
    TimedCandump,
    claim_frame,
    daemon_config,
    from_sa,
    of_pgn,
    pgn_of,
    write_tiny_model,
)
from vcan_support import VCAN_CHANNEL, CanUtils, unavailable

from vlsd.diagnostics import parse_dm1

pytestmark = pytest.mark.vcan

KERNEL_SA = 0x90
# A NAME for the daemon and ones below / above it (J1939-81: the lower NAME wins).
DAEMON_NAME_FIELDS = {"identity_number": 0x1000, "manufacturer_code": 0x100, "function": 0x80}
DAEMON_NAME = 0x1000 | 0x100 << 21 | 0x80 << 40 | 1 << 60 | 1 << 63  # industry group 1, AAC
LOWER_NAME = DAEMON_NAME & ~(1 << 63)
HIGHER_NAME = DAEMON_NAME + 1


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_model(tmp_path_factory.mktemp("model") / "tiny.npz")


@pytest.fixture
def start_daemon(tmp_path: Path, tiny_model: Path) -> Iterator[Callable[..., DaemonProcess]]:
    running: list[DaemonProcess] = []

    def _start(**overrides: Any) -> DaemonProcess:
        overrides.setdefault("name", {**DAEMON_NAME_FIELDS, "industry_group": 1})
        d = DaemonProcess(daemon_config(None, str(tiny_model), **overrides), tmp_path)
        running.append(d)
        return d.__enter__()

    yield _start
    for d in running:
        d.__exit__(None, None, None)


def os_kill(pid: int, sig: str) -> None:
    os.kill(pid, getattr(signal, f"SIG{sig}"))


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        unavailable(f"{name} (can-utils) is missing; run tests/vcan/setup.sh")
    return str(path)


def between(frames: Timed, t0: float, t1: float) -> Timed:
    return [(t, f) for t, f in frames if t0 <= t < t1]


def daemon_frames(frames: Timed) -> Timed:
    return from_sa(frames, DAEMON_SA)


def wait_cvw(dump: TimedCandump, n: int = 1, timeout_s: float = 10.0) -> Timed:
    return dump.wait_until(lambda fs: len(of_pgn(daemon_frames(fs), PGN_CVW)) >= n, timeout_s)


def flood_then_stop(
    daemon: DaemonProcess, dump: TimedCandump, cangen_args: list[str], settle_s: float
) -> Timed:
    """After the daemon's first CVW, `cangen vcan0 -e cangen_args` to its end; `settle_s` later
    the daemon is stopped (cleanly). Returns what candump saw."""
    wait_cvw(dump)
    flood = subprocess.run(
        [tool("cangen"), VCAN_CHANNEL, "-e", *cangen_args], timeout=60, capture_output=True
    )
    assert flood.returncode == 0, flood.stderr
    time.sleep(settle_s)
    frames = dump.timed()
    assert daemon.stop() == 0, daemon.log_tail()
    return frames


# -- floods (section 5)


@pytest.mark.parametrize("gap_ms", [20, 1])  # 50 and 1,000 Requests a second
def test_cvw_keeps_its_period_under_a_request_flood(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils, gap_ms: int
) -> None:
    seconds = 5.0
    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5, status_period_s=0.5)
        # Requests from 0xF9 to us, random 3-byte payloads: random PGNs, nearly all NACKed
        n = int(seconds * 1000 / gap_ms)
        flood = ["-g", str(gap_ms), "-I", "18EA80F9", "-L", "3", "-D", "r", "-n", str(n)]
        frames = flood_then_stop(daemon, dump, flood, settle_s=0.3)
    requests = [t for t, f in frames if f.is_extended and f.can_id == 0x18EA80F9]
    t0, t1 = requests[0], requests[-1]
    window = between(daemon_frames(frames), t0, t1)
    cvw = len(of_pgn(window, PGN_CVW))
    status = len(of_pgn(window, PGN_VLSD_STATUS))
    expected = (t1 - t0) / 0.5
    print(
        f"{len(requests)} Requests in {t1 - t0:.1f} s: {cvw} CVW, {status} VLSD_STATUS "
        f"({expected:.1f} periods), {len(of_pgn(window, 0xE800))} NACKs"
    )
    assert cvw >= int(expected) - 1 and status >= int(expected) - 1
    assert "network, last 10 s:" in daemon.log_text() or t1 - t0 < 10.0


def test_a_claim_flood_is_defended_at_a_bounded_rate_and_cvw_goes_on(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5)
        name = HIGHER_NAME.to_bytes(8, "little").hex()
        flood = ["-g", "20", "-I", f"18EEFF{DAEMON_SA:02X}", "-L", "8", "-D", name, "-n", "468"]
        frames = flood_then_stop(daemon, dump, flood, settle_s=0.5)
    spoofs = [t for t, f in frames if f == claim_frame(DAEMON_SA, HIGHER_NAME)]
    t0, t1 = spoofs[0], spoofs[-1]
    spoof = claim_frame(DAEMON_SA, HIGHER_NAME)  # from "our" address too
    window = [(t, f) for t, f in between(daemon_frames(frames), t0, t1 + 0.2) if f != spoof]
    claims = of_pgn(window, PGN_ADDRESS_CLAIMED)
    cvw = of_pgn(window, PGN_CVW)
    print(f"{len(spoofs)} spoofed claims in {t1 - t0:.1f} s: {len(claims)} claims, {len(cvw)} CVW")
    assert len(spoofs) == 468
    assert len(claims) <= (t1 - t0 + 0.2) / 0.2 + 2  # at most one per 200 ms
    assert all(f == claim_frame(DAEMON_SA, DAEMON_NAME) for _, f in claims)
    assert len(cvw) >= int((t1 - t0) / 0.5) - 1
    log = daemon.log_text()
    assert "contests won" in log and log.count("contests won") <= 3  # a summary, not per frame


def test_spoofed_claims_on_every_address_then_the_sensor_publishes_again(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    """A second python-can node answers each claim of ours with a lower NAME for that address
    (one NAME per address) for 10 s: the daemon walks 128..247, sends Cannot Claim, tries again
    later; once the spoofer stops it claims and publishes within 60 s."""
    stop = threading.Event()
    spoofed: list[int] = []

    def spoofer() -> None:
        bus = can.Bus(interface="socketcan", channel=VCAN_CHANNEL, ignore_config=True)
        try:
            while not stop.is_set():
                msg = bus.recv(0.1)
                if msg is None or not msg.is_extended_id:
                    continue
                sa = msg.arbitration_id & 0xFF
                is_claim = (msg.arbitration_id >> 8) & 0x3FF00 == PGN_ADDRESS_CLAIMED
                ours = int.from_bytes(bytes(msg.data), "little") == DAEMON_NAME
                if is_claim and ours and 128 <= sa <= 247:
                    rival = claim_frame(sa, 0x10 + sa)
                    bus.send(can.Message(arbitration_id=rival.can_id, data=rival.data))
                    spoofed.append(sa)
        finally:
            bus.shutdown()

    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5)
        wait_cvw(dump)
        thread = threading.Thread(target=spoofer, daemon=True)
        thread.start()
        time.sleep(0.5)
        # kick it off: take 128 with a lower NAME
        rival = claim_frame(DAEMON_SA, 0x10 + DAEMON_SA)
        can_utils.run("cansend", VCAN_CHANNEL, rival.text)
        time.sleep(10.0)
        stop.set()
        thread.join(5.0)
        t_stop = time.monotonic()
        mark = len(dump.timed())
        frames = dump.wait_until(
            lambda fs: (
                len([f for _, f in fs[mark:] if f.is_extended and pgn_of(f) == PGN_CVW]) >= 2
            ),
            timeout_s=60.0,
        )
        back_after_s = time.monotonic() - t_stop
        assert daemon.alive()
        assert daemon.stop() == 0, daemon.log_tail()
    cannot = [f for _, f in frames if f == claim_frame(0xFE, DAEMON_NAME)]
    cvw_after = [f for _, f in frames[mark:] if f.is_extended and pgn_of(f) == PGN_CVW]
    print(
        f"spoofed {len(spoofed)} claims over {len(set(spoofed))} addresses; "
        f"{len(cannot)} Cannot Claim; CVW again {back_after_s:.1f} s after the spoofing stopped"
    )
    assert len(set(spoofed)) >= 120 and cannot
    assert len(cvw_after) >= 2 and back_after_s <= 60.0
    log = daemon.log_text()
    assert "no address could be claimed" in log
    assert log.count("address contest lost") < 20  # not one line per contest


# -- the kernel's J1939 stack as the other party


def test_j1939acd_with_a_lower_name_takes_our_address_and_one_with_a_higher_name_moves(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    acd = tool("j1939acd")
    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5)
        wait_cvw(dump)
        mark = len(dump.timed())
        higher = subprocess.Popen(
            [acd, "-r", f"{DAEMON_SA},{DAEMON_SA + 1}", f"{HIGHER_NAME:016x}", VCAN_CHANNEL],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            seen = dump.wait_until(
                lambda fs: claim_frame(DAEMON_SA + 1, HIGHER_NAME) in [f for _, f in fs[mark:]],
                10.0,
            )
        finally:
            higher.terminate()
            higher.wait(5)
        assert claim_frame(DAEMON_SA + 1, HIGHER_NAME) in [f for _, f in seen[mark:]]
        mark2 = len(dump.timed())
        wait_cvw(dump, n=len(of_pgn(daemon_frames(dump.timed()), PGN_CVW)) + 2)
        lower = subprocess.Popen(
            [acd, "-r", str(DAEMON_SA), f"{LOWER_NAME:016x}", VCAN_CHANNEL],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            moved = dump.wait_until(
                lambda fs: any(
                    pgn_of(f) == PGN_CVW and f.can_id & 0xFF not in (DAEMON_SA,)
                    for _, f in fs[mark2:]
                    if f.is_extended
                ),
                10.0,
            )
        finally:
            lower.terminate()
            lower.wait(5)
        assert daemon.stop() == 0, daemon.log_tail()
    after = [f for _, f in moved[mark2:] if f.is_extended]
    assert claim_frame(DAEMON_SA, LOWER_NAME) in after  # the kernel's claim
    ours = [
        f
        for f in after
        if pgn_of(f) == PGN_ADDRESS_CLAIMED and f.data == DAEMON_NAME.to_bytes(8, "little")
    ]
    assert ours and 129 <= ours[-1].can_id & 0xFF <= 247
    assert any(pgn_of(f) == PGN_CVW and f.can_id & 0xFF == ours[-1].can_id & 0xFF for f in after)


def test_kernel_transport_rts_gets_an_abort_bam_is_reassembled_and_cvw_reaches_a_j1939_socket(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    testj1939 = tool("testj1939")
    j1939 = socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_J1939)
    j1939.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    j1939.bind((VCAN_CHANNEL, socket.J1939_NO_NAME, socket.J1939_NO_PGN, socket.J1939_NO_ADDR))
    j1939.settimeout(5.0)
    try:
        with TimedCandump() as dump:
            daemon = start_daemon(broadcast_period_s=0.5)
            wait_cvw(dump)
            # the kernel receives our CVW on its J1939 socket
            got: list[tuple[bytes, Any]] = []
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not any(a[2] == PGN_CVW for _, a in got):
                got.append(j1939.recvfrom(64))
            cvw = [(d, a) for d, a in got if a[2] == PGN_CVW]
            assert cvw and cvw[0][1][3] == DAEMON_SA and len(cvw[0][0]) == 8
            # and our DM1: with no truck on the bus every input is missing, several codes, so
            # a BAM, which the kernel reassembles
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not any(a[2] == PGN_DM1 for _, a in got):
                got.append(j1939.recvfrom(1785))
            dm1 = [(d, a) for d, a in got if a[2] == PGN_DM1]
            assert dm1 and dm1[0][1][3] == DAEMON_SA
            lamp, dtcs = parse_dm1(dm1[0][0])
            assert len(dm1[0][0]) > 8 and lamp == 0
            assert {(d.spn, d.fmi) for d in dtcs} >= {(84, 9), (190, 9), (513, 9)}
            # 100 bytes to us: RTS/CTS from the kernel
            mark = len(dump.timed())
            subprocess.run(
                [testj1939, "-s100", f"{VCAN_CHANNEL}:0x{KERNEL_SA:02x}", ":0x80,0x0ef00"],
                timeout=20,
                capture_output=True,
            )
            time.sleep(1.6)  # past the kernel's own T2 (1.25 s): its abort would show here
            rts_window = dump.timed()[mark:]
            # 40 bytes broadcast as EC1: BAM from the kernel
            subprocess.run(
                [testj1939, "-B", "-s40", f"{VCAN_CHANNEL}:0x{KERNEL_SA:02x}", ":0xff,0x0fee3"],
                timeout=20,
                capture_output=True,
            )
            time.sleep(1.0)
            assert daemon.stop() == 0, daemon.log_tail()
    finally:
        j1939.close()
    cm = [(t, f) for t, f in rts_window if f.is_extended and pgn_of(f) == PGN_TP_CM]
    rts = [(t, f) for t, f in cm if f.can_id & 0xFF == KERNEL_SA and f.data[0] == 0x10]
    aborts = [(t, f) for t, f in cm if f.can_id & 0xFF == DAEMON_SA and f.data[0] == 0xFF]
    assert rts, [f.text for _, f in rts_window]
    assert aborts, [f.text for _, f in cm]
    t_abort, abort = aborts[0]
    assert (abort.can_id >> 8) & 0xFF == KERNEL_SA  # to the sender
    assert abort.data == bytes((0xFF, 1, 0xFF, 0xFF, 0xFF, 0x00, 0xEF, 0x00))
    assert t_abort - rts[0][0] < 0.2
    kernel_aborts = [
        f"{f.text} at +{(t - rts[0][0]) * 1e3:.0f} ms"
        for t, f in cm
        if f.can_id & 0xFF == KERNEL_SA and f.data[0] == 0xFF
    ]
    print(
        f"RTS -> Connection Abort in {(t_abort - rts[0][0]) * 1e3:.1f} ms (candump times); "
        f"the kernel's own aborts after it: {kernel_aborts}"
    )
    assert "tp.completed=1" in daemon.log_text()  # the kernel's BAM, reassembled


# -- faults of the bus itself (section 9)


def test_a_stall_at_a_full_bus_loses_frames_and_the_daemon_counts_them(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    daemon = start_daemon()
    granted = next(
        int(line.split("receive buffer ")[1].split()[0])
        for line in daemon.log_text().splitlines()
        if "receive buffer" in line
    )
    held = granted // 768
    sent = 2 * held + 5000
    os_kill(daemon.pid, "STOP")  # the process stalls; the kernel queues what it can
    try:
        flood = subprocess.run(
            [tool("cangen"), VCAN_CHANNEL, "-e", "-I", "18FEF100", "-L", "8", "-D", "r"]
            + ["-g", "0", "-n", str(sent)],
            timeout=120,
            capture_output=True,
        )
    finally:
        os_kill(daemon.pid, "CONT")
    assert flood.returncode == 0, flood.stderr
    time.sleep(3.0)  # it reads on; the drop count is read every DM1 period and at the stop
    assert daemon.stop() == 0, daemon.log_tail()
    log = daemon.log_text()
    stopped = next(line for line in log.splitlines() if "stopped;" in line)
    dropped = int(stopped.split("rx_dropped=")[1].split()[0])
    frames = int(stopped.split("frames=")[1].split()[0])
    print(
        f"receive buffer {granted} bytes ({held} frames at 768 B); {sent} CCVS1 sent while "
        f"stopped: {frames} frames read, {dropped} counted as dropped by the kernel"
    )
    assert dropped > 0 and frames + dropped <= sent + 1000  # its own few frames aside


def test_a_claim_sent_while_the_link_is_down_is_sent_again_once_it_is_up(
    start_daemon: Callable[..., DaemonProcess], can_utils: CanUtils
) -> None:
    ip = tool("ip")
    listener = can.Bus(interface="socketcan", channel=VCAN_CHANNEL, ignore_config=True)
    try:
        subprocess.run([ip, "link", "set", VCAN_CHANNEL, "down"], check=True, timeout=10)
        try:
            daemon = start_daemon(broadcast_period_s=0.5)
            time.sleep(1.0)  # its claims go into the void ("Network is down")
        finally:
            subprocess.run([ip, "link", "set", VCAN_CHANNEL, "up"], check=True, timeout=10)
        mine: list[tuple[float, int]] = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and sum(p == PGN_CVW for _, p in mine) < 2:
            try:
                msg = listener.recv(0.2)
            except can.CanOperationError:  # this socket saw the link go down: once
                continue
            if msg is not None and msg.is_extended_id and msg.arbitration_id & 0xFF == DAEMON_SA:
                pgn = (msg.arbitration_id >> 8) & 0x3FFFF
                mine.append((msg.timestamp, pgn & 0x3FF00 if pgn < 0xF000 else pgn))
        assert daemon.stop() == 0, daemon.log_tail()
    finally:
        listener.shutdown()
    assert mine and mine[0][1] == PGN_ADDRESS_CLAIMED, mine  # nothing before a claim went out
    t_cvw = next(t for t, p in mine if p == PGN_CVW)
    assert t_cvw - mine[0][0] >= 0.25 - 0.005
    assert "bus send failed" in daemon.log_text()
