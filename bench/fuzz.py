"""The fuzz at scale: 10 million random and targeted frames (tests/fuzz_support.py: random ids and
DLC 0-8, our groups with random data, EC1 BAMs out of order, TP abuse, Requests, Address Claimed,
error and remote frames, NaN/inf/negative/absurd/backward timestamps) through the daemon's whole
loop on a scripted bus with an injected clock, one run per seed.

Prints, per seed and in total, frames, frames raised (the daemon's `frame_exceptions`, which
must be 0), frames per CPU second and per wall second, the node's end state and the largest
container the daemon holds; writes the figures as JSON (default out/bench-fuzz.json). A run with
any frame raised exits 1 and names its seed.

    .venv/bin/python bench/fuzz.py [--frames 10000000] [--seeds 101 102 ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fuzz_support import run_fuzz  # noqa: E402


def one(seed: int, frames: int) -> dict[str, Any]:
    wall0, cpu0 = time.perf_counter(), time.process_time()
    r = run_fuzz(seed, frames)
    wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    return {
        "seed": seed,
        "frames": r.frames,
        "frame_exceptions": r.frame_exceptions,
        "odd_timestamps": r.odd_times,
        "windows": r.windows,
        "cpu_s": round(cpu_s, 1),
        "wall_s": round(wall_s, 1),
        "frames_per_cpu_s": round(r.frames / cpu_s),
        "frames_per_wall_s": round(r.frames / wall_s),
        "node_state": r.node_state,
        "node_address": r.node_address,
        "cvw_sent_during": r.sent_during["cvw"],
        "cvw_sent_after": r.sent_after["cvw"],
        "largest_container": list(r.largest_containers[0]),
        "kinds": dict(r.kinds),
        "events": r.events,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000_000, help="in all (default 10 M)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(101, 111)))
    parser.add_argument("--json", default="out/bench-fuzz.json")
    args = parser.parse_args()
    per_seed = -(-args.frames // len(args.seeds))
    runs = []
    for seed in args.seeds:
        run = one(seed, per_seed)
        runs.append(run)
        brief = {k: v for k, v in run.items() if k not in ("kinds", "events")}
        print(json.dumps(brief), flush=True)
    frames = sum(r["frames"] for r in runs)
    cpu_s = sum(r["cpu_s"] for r in runs)
    wall_s = sum(r["wall_s"] for r in runs)
    failed = [r["seed"] for r in runs if r["frame_exceptions"] or r["node_state"] != "claimed"]
    report = {
        "frames": frames,
        "frame_exceptions": sum(r["frame_exceptions"] for r in runs),
        "failed_seeds": failed,
        "cpu_s": round(cpu_s, 1),
        "wall_s": round(wall_s, 1),
        "frames_per_cpu_s": round(frames / cpu_s),
        "frames_per_wall_s": round(frames / wall_s),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "runs": runs,
    }
    print(
        f"{frames:,} frames, {report['frame_exceptions']} raised, "
        f"{report['frames_per_cpu_s']:,} frames per CPU s, {report['frames_per_wall_s']:,} per "
        f"wall s (load {report['load_average_1min']}); failed seeds: {failed or 'none'}"
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
