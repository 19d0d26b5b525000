"""The daemon's CPU per frame on python-can's `virtual` bus, against a bare python-can receive
loop on the same traffic in the same run.

    .venv/bin/python bench/cpu.py [--seconds 20] [--repeat 3] [--traffic truck bus-500k ...]
        [--json out/bench-cpu.json]

Traffic (each `--seconds` of bus time, the simulated truck driving at 70 km/h with its
background groups, plus):

- truck: nothing more (≈ 550 frames/s);
- bus-250k / bus-500k: filled to a full 250 / 500 kbit/s bus with frames of the groups the
  daemon reads (EEC1, EEC2, CCVS1, ETC1, ETC2) from other source addresses: the worst case,
  where no kernel receive filter spares the daemon a frame. A full bus carries at most
  bitrate / 131 frames/s: an extended frame with 8 data bytes is 131 bits without stuff bits
  (SOF, 29-bit identifier with SRR and IDE, RTR, r1, r0, DLC 4, data 64, CRC 15, CRC delimiter,
  ACK 2, EOF 7, intermission 3; Bosch CAN Specification 2.0 part B, 1991) and up to 160 with
  worst-case stuffing (Davis et al., "Controller Area Network (CAN) schedulability analysis:
  refuted, revisited and revised", Real-Time Systems 35, 2007): 1,908 and 3,816 frames/s;
- flood-2000 / flood-4000: a rogue CCVS1 from SA 0x42 at 2,000 / 4,000 frames/s.

All frames are sent onto a virtual channel first, then received as fast as possible: the
daemon (`Daemon.run`, its clock each frame's timestamp, so its node runs on bus time) and the
bare loop (`bus.recv` with the daemon's receive filters, nothing else). CPU is the receiving
thread's time (`time.thread_time`), the median of `--repeat` runs: microseconds per frame and
percent of one core at the traffic's real rate (CPU seconds per bus second). The load average
is recorded: other work on a shared machine slows caches and so CPU time too.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from vlsd.config import BusConfig, DaemonConfig
from vlsd.daemon import Daemon, receive_filters
from vlsd.j1939.codec import Codec
from vlsd.pipeline.core import groups_read
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.scenario import ManoeuvreRun, RunSpec

Frame = tuple[float, int, bytes]

FRAME_BITS = 131  # an extended 8-byte data frame, no stuff bits (see the module docstring)
ROGUE_SA = 0x42
FILLER_SAS = (0x01, 0x02, 0x05, 0x0F, 0x21, 0x27, 0x31, 0x33)


def full_bus_rate(bitrate: int) -> float:
    return bitrate / FRAME_BITS


def truck_frames(seconds: float) -> list[Frame]:
    spec = RunSpec(mass_kg=9000.0, seed=1, background=True)
    run = ManoeuvreRun(spec, Manoeuvre(70.0, 0.5, 0.9, 1.0, seconds))
    return [(t, i, bytes(d)) for t, i, d in run.frames()]


def evenly(rate: float, t0: float, t1: float, rng: random.Random) -> list[float]:
    n = int((t1 - t0) * rate)
    return [t0 + (k + rng.random()) / rate for k in range(n)]


def filled(truck: list[Frame], bitrate: int) -> list[Frame]:
    """The truck's frames plus frames of the groups the daemon reads, from other senders, up to
    a full bus."""
    codec = Codec.default()
    rng = random.Random(bitrate)
    t0, t1 = truck[0][0], truck[-1][0]
    extra = full_bus_rate(bitrate) - len(truck) / (t1 - t0)
    pgns = [codec.group(group).pgn for group in groups_read("wheel")]
    ids = [(pgn, sa) for pgn in pgns for sa in FILLER_SAS]
    # each filler frame carries what the truck's own sender of its group sent last: the other
    # senders agree with it, so the estimate goes on (windows, the model) as without them
    latest: dict[int, bytes] = {}
    filler = iter(evenly(extra, t0, t1, rng))
    frames: list[Frame] = []
    t_next = next(filler, None)
    k = 0
    for t, can_id, data in truck:
        while t_next is not None and t_next < t:
            pgn, sa = ids[k % len(ids)]
            if pgn in latest:
                frames.append((t_next, (6 << 26) | (pgn << 8) | sa, latest[pgn]))
            k += 1
            t_next = next(filler, None)
        frames.append((t, can_id, data))
        latest[(can_id >> 8) & 0x3FFFF] = data
    return frames


def flooded(truck: list[Frame], rate: float) -> list[Frame]:
    """The truck's frames plus CCVS1 from a rogue address at `rate` frames/s."""
    codec = Codec.default()
    rng = random.Random(int(rate))
    ccvs1 = codec.group("CCVS1").pgn
    data = next(d for _, i, d in truck if (i >> 8) & 0x3FFFF == ccvs1)
    t0, t1 = truck[0][0], truck[-1][0]
    rogue = (6 << 26) | (ccvs1 << 8) | ROGUE_SA
    frames = truck + [(t, rogue, data) for t in evenly(rate, t0, t1, rng)]
    return sorted(frames, key=lambda f: f[0])


class ReplayBus(VirtualBus):
    """A virtual bus that receives what was queued on it without waiting, makes each frame's
    timestamp the daemon's clock, stops the daemon when the queue is empty, and times itself."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel, preserve_timestamps=True)
        self.now_s = 0.0
        self.daemon: Daemon | None = None
        self.frames = 0
        self.cpu0: float | None = None
        self.cpu_s = 0.0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.cpu0 is None:
            self.cpu0 = time.thread_time()
        msg = super().recv(0.0)  # None also when the frame at hand did not pass the filters
        while msg is None and not self.queue.empty():
            msg = super().recv(0.0)
        if msg is None:
            self.cpu_s = time.thread_time() - self.cpu0
            assert self.daemon is not None
            self.daemon.request_stop()
            return None
        self.frames += 1
        self.now_s = msg.timestamp
        return msg


def queue_onto(channel: str, frames: list[Frame]) -> can.BusABC:
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    for t, can_id, data in frames:
        sender.send(can.Message(timestamp=t, arbitration_id=can_id, data=data))
    return sender


def bare_loop(frames: list[Frame]) -> tuple[float, int]:
    """CPU seconds and frames of a receive loop that does nothing with what it gets."""
    channel = f"bench-cpu-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    bus.set_filters(receive_filters("wheel"))  # type: ignore[arg-type]
    sender = queue_onto(channel, frames)
    n = 0
    cpu0 = time.thread_time()
    while (msg := bus.recv(0.0)) is not None or not bus.queue.empty():
        n += msg is not None
    cpu_s = time.thread_time() - cpu0
    bus.shutdown()
    sender.shutdown()
    return cpu_s, n


def daemon_loop(frames: list[Frame]) -> tuple[float, int, Daemon]:
    """CPU seconds and frames of the daemon's loop over the same traffic."""
    channel = f"bench-cpu-{uuid.uuid4().hex[:8]}"
    bus = ReplayBus(channel)
    config = DaemonConfig(bus=BusConfig("virtual", channel), state_file=None)
    daemon = Daemon(config, bus=bus, clock=lambda: bus.now_s)
    bus.daemon = daemon
    sender = queue_onto(channel, frames)
    assert daemon.run() == 0
    bus.shutdown()
    sender.shutdown()
    return bus.cpu_s, bus.frames, daemon


def measure(name: str, frames: list[Frame], repeat: int) -> dict[str, Any]:
    bus_s = frames[-1][0] - frames[0][0]
    bare = [bare_loop(frames) for _ in range(repeat)]
    runs = [daemon_loop(frames) for _ in range(repeat)]
    bare_cpu = statistics.median(c for c, _ in bare)
    cpu = statistics.median(c for c, _, _ in runs)
    received = runs[0][1]
    daemon = runs[0][2]
    assert daemon.stats.frame_exceptions == 0
    session = daemon.session
    assert session is not None
    row = {
        "traffic": name,
        "bus_s": round(bus_s, 2),
        "frames_on_bus": len(frames),
        "frames_per_s": round(len(frames) / bus_s),
        "frames_received": received,  # after the receive filters
        "daemon_us_per_frame": round(cpu / received * 1e6, 1),
        "bare_us_per_frame": round(bare_cpu / bare[0][1] * 1e6, 1),
        "daemon_pct_of_core": round(cpu / bus_s * 100, 2),
        "bare_pct_of_core": round(bare_cpu / bus_s * 100, 2),
        "daemon_max_frames_per_s": round(received / cpu),
        "daemon_cpu_s": [round(c, 3) for c, _, _ in runs],
        "bare_cpu_s": [round(c, 3) for c, _ in bare],
        "windows": session.stats().windows,
        "cvw_sent": daemon.stats.sent,
    }
    print(
        f"{name:11} {row['frames_per_s']:>6,} frames/s: daemon {row['daemon_us_per_frame']:6.1f} "
        f"µs/frame = {row['daemon_pct_of_core']:5.1f} % of a core; bare loop "
        f"{row['bare_us_per_frame']:5.1f} µs/frame = {row['bare_pct_of_core']:4.1f} %",
        flush=True,
    )
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="bus time per traffic")
    parser.add_argument("--repeat", type=int, default=3, help="runs per traffic (median)")
    parser.add_argument("--traffic", nargs="+", help="only these (default: all)")
    parser.add_argument("--json", default="out/bench-cpu.json")
    args = parser.parse_args()
    truck = truck_frames(args.seconds)
    traffics = {
        "truck": truck,
        "bus-250k": filled(truck, 250_000),
        "bus-500k": filled(truck, 500_000),
        "flood-2000": flooded(truck, 2000.0),
        "flood-4000": flooded(truck, 4000.0),
    }
    chosen = args.traffic or list(traffics)
    rows = [measure(name, traffics[name], args.repeat) for name in chosen]
    report = {
        "full_bus_frames_per_s": {
            "250k": round(full_bus_rate(250_000)),
            "500k": round(full_bus_rate(500_000)),
        },
        "frame_bits": FRAME_BITS,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "python": sys.version.split()[0],
        "can": can.__version__,
        "rows": rows,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print(f"load average {report['load_average_1min']}; JSON: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
