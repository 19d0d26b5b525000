"""Helpers for running `vlsd run` and `vlsd simulate` as separate processes on a real vcan0.

Used by tests/vcan/test_daemon_vcan.py and bench/daemon.py. Everything that starts a process
here bounds it in time and kills it on the way out, so a failing test leaves nothing behind.

- `DaemonProcess`: `vlsd run --config FILE` with `$NOTIFY_SOCKET` pointing at a datagram socket
  of ours, so READY=1 (and every STATUS=) is seen; SIGTERM to stop; VmRSS from /proc.
- `TimedCandump`: `vcan_support.Candump` with the candump timestamps kept.
- J1939 helpers: ids, NAMEs, CVW decoding (SPN 1585/1760, 10 kg/bit, J1939-71).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import yaml
from vcan_support import PROBE_ID, VCAN_CHANNEL, Candump, CanFrame, raise_rcvbuf

from vlsd.config import TruckConfig, packaged_model_path
from vlsd.j1939.ids import parse_id
from vlsd.model import read_metadata
from vlsd.pipeline import PipelineConfig

# tests/support.py is shared with tests/; tests/ is on sys.path only once pytest has imported a
# test module from there, and bench/daemon.py puts only tests/vcan on it.
_TESTS = str(Path(__file__).resolve().parent.parent)
if _TESTS not in sys.path:
    sys.path.append(_TESTS)
import support  # noqa: E402

#: The venv's console scripts (the tests run under .venv/bin/pytest, so this is .venv/bin).
BIN = Path(sys.executable).parent
VLSD = str(BIN / "vlsd")

PGN_CVW = 0xFE70  # 65136 Combination Vehicle Weight
PGN_VLSD_STATUS = 0xFF50
PGN_ADDRESS_CLAIMED = 0xEE00
PGN_ACK = 0xE800
PGN_REQUEST = 0xEA00
PGN_DM1 = 0xFECA  # sent every second (J1939-73)
PGN_TP_CM = 0xEC00
NULL_ADDRESS = 0xFE
DAEMON_SA = 128  # daemon_config's source address
CVW_KG_PER_BIT = 10.0  # SPN 1585 / 1760: 10 kg/bit, offset 0 (J1939-71)
CVW_NOT_AVAILABLE = 0xFFFF
STATE_HELD = 3  # VlsdState in dbc/vlsd.dbc: 0 none, 1 converging, 2 converged, 3 held

#: Frames with candump's receive times.
Timed = list[tuple[float, CanFrame]]

#: Environment variable naming a stand-in model while vlsd/models/N4.npz is not shipped yet.
MODEL_ENV = "VLSD_VCAN_MODEL"


# -- J1939 ------------------------------------------------------------------------------------


def pgn_of(frame: CanFrame) -> int:
    return parse_id(frame.can_id).pgn


def sa_of(frame: CanFrame) -> int:
    return parse_id(frame.can_id).sa


def name_bytes(name: int) -> bytes:
    """A 64-bit NAME as an Address Claimed payload (little-endian, J1939-81)."""
    return name.to_bytes(8, "little")


def claim_frame(sa: int, name: int) -> CanFrame:
    """Address Claimed (PGN 60928, priority 6) from `sa` carrying `name`."""
    return CanFrame(
        (6 << 26) | (PGN_ADDRESS_CLAIMED << 8) | (0xFF << 8) | sa, name_bytes(name), True
    )


def request_text(da: int, sa: int, pgn: int) -> str:
    """`cansend` argument of a Request (PGN 59904, priority 6) from `sa` to `da` for `pgn`."""
    return f"18EA{da:02X}{sa:02X}#{pgn.to_bytes(3, 'little').hex().upper()}"


def cvw_kg(frame: CanFrame) -> float | None:
    """SPN 1585 (powered vehicle weight) of a CVW frame; None for "not available"."""
    raw = int.from_bytes(frame.data[0:2], "little")
    return None if raw == CVW_NOT_AVAILABLE else raw * CVW_KG_PER_BIT


def cvw_gross_kg(frame: CanFrame) -> float | None:
    """SPN 1760 (gross combination vehicle weight) of a CVW frame; None for "not available"."""
    raw = int.from_bytes(frame.data[2:4], "little")
    return None if raw == CVW_NOT_AVAILABLE else raw * CVW_KG_PER_BIT


def status_state(frame: CanFrame) -> int:
    """VlsdState, the low 4 bits of VLSD_STATUS byte 0 (dbc/vlsd.dbc)."""
    return frame.data[0] & 0x0F


# -- models -----------------------------------------------------------------------------------


#: The daemon's default `truck.accel_source` (a configuration that leaves it out gets this).
DAEMON_ACCEL_SOURCE = TruckConfig().accel_source


def write_tiny_model(path: Path, accel_source: str = DAEMON_ACCEL_SOURCE) -> Path:
    """A random-weight model the daemon's default configuration accepts (for tests where
    accuracy does not matter: address claim, requests, contention)."""
    return support.write_tiny_model(path, PipelineConfig(accel_source=accel_source))


@dataclass(frozen=True)
class ModelChoice:
    """The model a convergence run uses: the shipped default (config `model: null`) when it
    exists, else the stand-in named by $VLSD_VCAN_MODEL."""

    path: Path
    shipped: bool
    accel_source: str

    @property
    def config_value(self) -> str | None:
        return None if self.shipped else str(self.path)

    @property
    def config_accel_source(self) -> str | None:
        """`truck.accel_source` for the configuration: None (left out) when the model's is the
        daemon's default, so that the default configuration is what runs."""
        return None if self.accel_source == DAEMON_ACCEL_SOURCE else self.accel_source

    @property
    def describe(self) -> str:
        return f"{'shipped' if self.shipped else 'stand-in'} {self.path}"


def choose_model() -> ModelChoice | None:
    shipped = packaged_model_path()
    if shipped.is_file():
        path, is_shipped = shipped, True
    elif os.environ.get(MODEL_ENV) and Path(os.environ[MODEL_ENV]).is_file():
        path, is_shipped = Path(os.environ[MODEL_ENV]), False
    else:
        return None
    gate = read_metadata(str(path)).get("gate", {})
    accel_source = gate.get("accel_source", "vdc2") if isinstance(gate, dict) else "vdc2"
    return ModelChoice(path, is_shipped, str(accel_source))


# -- configuration ----------------------------------------------------------------------------


def daemon_config(
    state_file: Path | None,
    model: str | None,
    *,
    source_address: int = DAEMON_SA,
    arbitrary: bool = True,
    name: Mapping[str, int] | None = None,
    accel_source: str | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """A `vlsd run` configuration on socketcan vcan0 (a dict, written as YAML); keys not
    given keep the daemon's defaults."""
    doc: dict[str, Any] = {
        "bus": {"interface": "socketcan", "channel": VCAN_CHANNEL},
        "j1939": {
            "source_address": source_address,
            "arbitrary_address_capable": arbitrary,
            "name": dict(name or {}),
        },
        "model": model,
        "state_file": None if state_file is None else str(state_file),
    }
    if accel_source is not None:
        doc["truck"] = {"accel_source": accel_source}
    doc.update(extra)
    return doc


# -- processes --------------------------------------------------------------------------------


class NotifyListener:
    """An abstract-namespace AF_UNIX datagram socket standing in for systemd's notify socket;
    a thread records every datagram with its arrival time (monotonic)."""

    def __init__(self) -> None:
        self.name = f"vlsd-test-{uuid.uuid4().hex[:12]}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    @property
    def env_value(self) -> str:
        return "@" + self.name

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode("utf-8", "replace")))

    def first(self, assignment: str) -> float | None:
        """Arrival time of the first datagram holding the line `assignment` (e.g. READY=1)."""
        with self._lock:
            for t, text in self.messages:
                if assignment in text.split("\n"):
                    return t
        return None

    def statuses(self) -> list[str]:
        with self._lock:
            return [
                line.removeprefix("STATUS=")
                for _, text in self.messages
                for line in text.split("\n")
                if line.startswith("STATUS=")
            ]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


class DaemonProcess:
    """`vlsd run --config <workdir>/<label>.yaml --print` as a child process.

    On entry: writes the configuration, starts the process and waits for READY=1 on our notify
    socket (`ready_s`: seconds from just before the start to READY). `stop()` sends SIGTERM and
    returns the exit status; leaving the block kills whatever is still running."""

    def __init__(
        self,
        config: Mapping[str, Any],
        workdir: Path,
        *,
        label: str = "daemon",
        ready_timeout_s: float = 90.0,
        command: Sequence[str] = (VLSD,),
    ) -> None:
        self.config = dict(config)
        self.workdir = workdir
        self.label = label
        self.ready_timeout_s = ready_timeout_s
        self.command = list(command)  # what runs `vlsd`; its arguments follow
        self.config_path = workdir / f"{label}.yaml"
        self.stderr_path = workdir / f"{label}.stderr"
        self.stdout_path = workdir / f"{label}.stdout"
        self.proc: subprocess.Popen[bytes] | None = None
        self.notify: NotifyListener | None = None
        self.started_s = 0.0
        self.ready_s: float | None = None
        self.returncode: int | None = None

    def __enter__(self) -> DaemonProcess:
        self.config_path.write_text(yaml.safe_dump(self.config, sort_keys=False))
        self.notify = NotifyListener()
        env = dict(os.environ, NOTIFY_SOCKET=self.notify.env_value, PYTHONUNBUFFERED="1")
        env.pop("WATCHDOG_USEC", None)
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.started_s = time.monotonic()
            self.proc = subprocess.Popen(
                [*self.command, "run", "--config", str(self.config_path), "--print"],
                stdout=out,
                stderr=err,
                stdin=subprocess.DEVNULL,
                env=env,
            )
        try:
            self._wait_ready()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _wait_ready(self) -> None:
        assert self.proc is not None and self.notify is not None
        deadline = self.started_s + self.ready_timeout_s
        while True:
            t = self.notify.first("READY=1")
            if t is not None:
                self.ready_s = t - self.started_s
                return
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"{self.label} exited {self.proc.returncode} before READY=1: {self.log_tail()}"
                )
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{self.label}: no READY=1 within {self.ready_timeout_s:.0f} s: "
                    f"{self.log_tail()}"
                )
            time.sleep(0.02)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM; the exit status (raises, after SIGKILL, if it does not exit in time)."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise RuntimeError(
                    f"{self.label} did not exit within {timeout_s:.0f} s of SIGTERM"
                ) from None
        self.returncode = self.proc.returncode
        return self.returncode

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.proc is not None:
            self.returncode = self.proc.returncode
        if self.notify is not None:
            self.notify.close()

    def vmrss_kib(self) -> int:
        """Resident set size from /proc/<pid>/status (kB as the kernel writes it, KiB)."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise RuntimeError(f"no VmRSS in /proc/{self.pid}/status")

    def vmhwm_kib(self) -> int:
        """Peak resident set size (VmHWM) from /proc/<pid>/status."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
        raise RuntimeError(f"no VmHWM in /proc/{self.pid}/status")

    def log_text(self) -> str:
        return self.stderr_path.read_text(errors="replace") if self.stderr_path.exists() else ""

    def printed(self) -> list[dict[str, str]]:
        """The `--print` lines so far, as key=value dicts."""
        if not self.stdout_path.exists():
            return []
        out = []
        for line in self.stdout_path.read_text(errors="replace").splitlines():
            pairs = [p.split("=", 1) for p in line.split() if "=" in p]
            out.append({k: v for k, v in pairs})
        return out

    def log_tail(self, lines: int = 12) -> str:
        return " | ".join(self.log_text().strip().splitlines()[-lines:])


def run_tool(args: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run a command to completion within `timeout_s` (killed after); raise on failure."""
    proc = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {proc.returncode}: {proc.stderr.strip()}")
    return proc


# -- candump with times -----------------------------------------------------------------------


class TimedCandump(Candump):
    """Candump whose frames keep candump's own timestamps (kernel receive times)."""

    def __enter__(self) -> TimedCandump:
        super().__enter__()
        return self

    def timed(self) -> list[tuple[float, CanFrame]]:
        self._drain(0.0)
        return [(t, f) for t, _, f in self._frames if f.is_extended or f.can_id != PROBE_ID]

    def wait_until(self, predicate: Any, timeout_s: float) -> list[tuple[float, CanFrame]]:
        """Timed frames once `predicate(timed_frames)` holds or `timeout_s` passed."""
        deadline = time.monotonic() + timeout_s
        frames = self.timed()
        while not predicate(frames) and time.monotonic() < deadline:
            self._drain(0.05)
            frames = self.timed()
        return frames


class BusRecorder:
    """Every frame on `channel` with the receive time python-can gives it, as the daemon reads
    them: SocketCAN's nanosecond timestamp as a float. `candump -L` keeps only microseconds, and a
    10 Hz grid point that falls between a frame's microsecond and its nanosecond time holds
    another frame: measured offline on the canplayer test's log with canplayer-like jitter, 3 of
    60 runs moved the final estimate (by up to 0.73 kg; CI once saw 2.5 kg). A log written with
    `repr` of these times replays with exactly the daemon's times."""

    def __init__(self, channel: str = VCAN_CHANNEL) -> None:
        self.channel = channel
        self._frames: list[tuple[float, CanFrame]] = []
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> BusRecorder:
        # bound once the bus exists: nothing sent after this returns is missed
        self._bus = can.Bus(interface="socketcan", channel=self.channel)
        raise_rcvbuf(self._bus.socket)  # type: ignore[attr-defined]
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        return self

    def _read(self) -> None:
        assert self._bus is not None
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.05)
            if msg is not None and not msg.is_error_frame:
                self._frames.append((msg.timestamp, CanFrame.from_message(msg)))

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._bus is not None:
            self._bus.shutdown()

    def timed(self) -> list[tuple[float, CanFrame]]:
        """Frames received so far (candump's probes left out), in arrival order."""
        return [(t, f) for t, f in list(self._frames) if f.is_extended or f.can_id != PROBE_ID]


def from_sa(frames: Sequence[tuple[float, CanFrame]], sa: int) -> list[tuple[float, CanFrame]]:
    return [(t, f) for t, f in frames if f.is_extended and sa_of(f) == sa]


def of_pgn(frames: Sequence[tuple[float, CanFrame]], pgn: int) -> list[tuple[float, CanFrame]]:
    return [(t, f) for t, f in frames if f.is_extended and pgn_of(f) == pgn]


def manoeuvre_args(mass_kg: float, speed_kmh: float, seed: int) -> list[str]:
    """`vlsd simulate manoeuvre` for the paper's pull: pedal 0 -> 100 % over 1 s, top gear."""
    return [
        VLSD,
        "simulate",
        "manoeuvre",
        "--mass-kg",
        f"{mass_kg:g}",
        "--seed",
        str(seed),
        "--initial-speed-kmh",
        f"{speed_kmh:g}",
        "--initial-pedal-pct",
        "0",
        "--final-pedal-pct",
        "100",
        "--ramp-s",
        "1",
    ]
