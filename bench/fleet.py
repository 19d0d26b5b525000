"""`vlsd fleet replay` scaling on a simulated fleet: 1 worker (in process) against Ray workers.

Simulates the fleet once (`vlsd simulate fleet`), then replays it with each worker count into a
fresh table, and prints wall time, logs/s, frames/s and frames/s per worker; writes the figures
as JSON (default out/bench-fleet.json). Ray is started before each Ray run and its start-up timed
apart (a cluster pays it once, not per batch). The load average is recorded: on a shared machine
other work takes cores from the workers.

    .venv/bin/python bench/fleet.py [--trucks 4] [--days 2] [--workers 1 2] [--reader bulk]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from vlsd.cli import main as vlsd
from vlsd.fleet.engine import start_ray


def run(folder: Path, out: Path, workers: int, reader: str = "bulk") -> dict[str, float | None]:
    """One replay of the fleet; Ray (for workers > 1) started first and timed apart."""
    ray_start_s = 0.0
    if workers > 1:
        t0 = time.perf_counter()
        start_ray(workers, None)
        ray_start_s = time.perf_counter() - t0
    start, cpu_start = time.perf_counter(), time.process_time()
    args = ["fleet", "replay", str(folder), "-o", str(out), "--workers", str(workers)]
    code = vlsd([*args, "--reader", reader])
    wall_s = time.perf_counter() - start
    cpu_s = time.process_time() - cpu_start  # this process only: the serial run's whole work
    assert code == 0, code
    if workers > 1:
        import ray

        ray.shutdown()
    rows = pq.read_table(out).to_pylist()
    logs = len({r["log"] for r in rows})
    frames = sum(r["frames"] or 0 for r in rows)
    return {
        "workers": workers,
        "ray_start_s": round(ray_start_s, 2),
        "wall_s": round(wall_s, 2),
        "logs": logs,
        "frames": frames,
        "logs_per_s": round(logs / wall_s, 3),
        "frames_per_s": round(frames / wall_s),
        "frames_per_s_per_worker": round(frames / wall_s / workers),
        # In process (1 worker) the CPU time is the whole work: frames per core-second, whatever
        # else runs on the machine. Ray's workers are other processes: not counted here.
        "frames_per_cpu_s": round(frames / cpu_s) if workers == 1 else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trucks", type=int, default=4)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reader", choices=("bulk", "stream"), default="bulk")
    ap.add_argument("--json", default="out/bench-fleet.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "fleet"
        t0 = time.perf_counter()
        vlsd(
            ["simulate", "fleet", "--trucks", str(args.trucks), "--days", str(args.days)]
            + ["-o", str(folder)]
        )
        simulate_s = time.perf_counter() - t0
        results = [run(folder, Path(tmp) / f"w{w}.parquet", w, args.reader) for w in args.workers]
    base = results[0]["frames_per_s"]
    for r in results:
        r["speed_up"] = round(r["frames_per_s"] / base, 2)
        print(
            f"workers {r['workers']}: {r['logs']} logs, {r['frames']:,} frames in {r['wall_s']} s: "
            f"{r['logs_per_s']} logs/s, {r['frames_per_s']:,} frames/s "
            f"({r['frames_per_s_per_worker']:,} per worker), x{r['speed_up']}"
            f" (Ray start-up {r['ray_start_s']} s, not included)"
        )
    report = {
        "trucks": args.trucks,
        "days": args.days,
        "reader": args.reader,
        "simulate_s": round(simulate_s, 1),
        "cpu_count": os.cpu_count(),
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "runs": results,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    serial = [r for r in results if r["frames_per_cpu_s"]]
    if serial:
        print(f"in process: {serial[0]['frames_per_cpu_s']:,} frames per CPU second")
    print(f"simulated in {simulate_s:.1f} s; load average {report['load_average_1min_after']}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
