"""Frames per second per core: python-can's LogReader, vlsd's streaming replay and the bulk path
(vlsd.bulk), in the same run on the same logs, as candump -L and as Vector BLF and ASC.

    .venv/bin/python bench/bulk.py [--seconds 600] [--real PATH ...] [--repeat 3]
        [--formats candump-l blf asc] [--json out/bench-bulk.json]

Logs: a simulated drive (the reference truck at 70 km/h with its background groups, `--seconds`
of bus time, written as candump -L) and the real captures given (default: the 401 s CSS
Electronics capture when it is there), each also written by python-can's BLF and ASC writers
(`--formats`). Per log and path, the CPU time of this process (`time.process_time`, the median of
`--repeat` runs):

- python-can: `can.LogReader` over the file, nothing done with the messages;
- vlsd reader: `vlsd.logs.read_log`, the streaming path's reader alone;
- stream: `vlsd.replay.run_replay` with the shipped model (read, pipeline, model, aggregator);
- bulk: `vlsd.bulk.replay.replay_bulk`, the same end to end, and its stages: reading into arrays
  (`read_frames`), decoding and working out the signals (`BulkPipeline.prepare`, timed apart on
  a fresh pipeline), the rest (the session at the events: gate, windows, model, aggregator);
- model: the network's share of each (stream: its windows times one `predict_one`; bulk: the
  windows in `vlsd.bulk.replay.masses`' batches), and both paths without it;
- the trip fit alone on the log's samples, one at a time (the streaming session's) and on arrays
  (`TripFit.add_samples`, the bulk session's), the same estimates (checked).

Each bulk run's windows and summary are checked equal to the streaming run's (masses within the
batched model's rounding, `vlsd.bulk.replay.difference`). OpenBLAS runs on one thread unless
OPENBLAS_NUM_THREADS says otherwise, as `vlsd replay` and `vlsd fleet` run it. The load average
is recorded: other work on a shared machine slows caches, and so CPU time too.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `vlsd replay` and `vlsd fleet` run

import statistics
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from vlsd import models
from vlsd.bulk.frames import read_frames
from vlsd.bulk.pipeline import BulkPipeline
from vlsd.bulk.replay import BulkSession, difference, masses, replay_bulk
from vlsd.logs import read_log
from vlsd.model import load_model
from vlsd.model.file import read_metadata
from vlsd.pipeline.config import PipelineConfig
from vlsd.pipeline.core import FitSample, Pipeline
from vlsd.replay import Replay, run_replay
from vlsd.session import Session
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.output import write_log
from vlsd.sim.scenario import ManoeuvreRun, RunSpec
from vlsd.tripfit import TripFit

REAL_DEFAULT = (
    Path(__file__).resolve().parents[2] / "shared/real-logs/css-j1939-stationary-401s.log"
)


def cpu(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Median CPU seconds of `fn` and its last result."""
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return statistics.median(times), out


FORMATS = {"candump-l": ".log", "blf": ".blf", "asc": ".asc"}


def written(source: Path, path: Path) -> Path:
    """The candump -L log `source` as `path`'s format (python-can's writer; candump: itself)."""
    if path.suffix == ".log":
        return source
    with can.Logger(str(path)) as out:
        for msg in read_log(source):
            out.on_message_received(msg)
    return path


def table(rows: list[dict[str, Any]]) -> str:
    """The figures as a Markdown table: frames per CPU second, per log, format and path."""
    head = "| log | format | frames | python-can | vlsd reader | stream | bulk | bulk read | "
    head += "bulk prepare | bulk rest | model (bulk) |\n" + "|---" * 11 + "|\n"
    lines = []
    for row in rows:
        rate, cpu_s = row["frames_per_cpu_s"], row["cpu_s"]
        cells = [Path(row["log"]).name, row["format"], f"{row['frames']:,}"]
        cells += [f"{rate[k]:,}" for k in ("python_can", "vlsd_reader", "stream", "bulk")]
        cells += [f"{rate[k]:,}" for k in ("bulk_read", "bulk_prepare", "bulk_rest")]
        cells.append(f"{cpu_s['model_bulk']:.3f} s")
        lines.append("| " + " | ".join(cells) + " |")
    return head + "\n".join(lines)


def python_can(path: Path) -> int:
    with can.LogReader(str(path)) as reader:
        return sum(1 for _ in reader)


def vlsd_reader(path: Path) -> int:
    return sum(1 for _ in read_log(path))


FIT_STEPS_PER_BATCH = 640  # about what the bulk session hands the fit at once (64 windows)


def fit_steps(path: Path, config: PipelineConfig) -> list[list[FitSample]]:
    """The trip fit's samples of the log, as the streaming pipeline hands them over frame by
    frame (one step per frame that gave any)."""
    pipeline = Pipeline(config)
    rows = pipeline.keep_fit_samples()
    steps = []
    for msg in read_log(path):
        if msg.is_extended_id and not msg.is_error_frame:
            pipeline.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
        if rows:
            steps.append(rows[:])
            rows.clear()
    return steps


def fit_paths(path: Path, config: PipelineConfig, repeat: int) -> dict[str, float]:
    """CPU seconds of the trip fit alone on the log's samples: one sample at a time with an
    estimate after each step that took a second (the streaming session), and on arrays in
    batches of FIT_STEPS_PER_BATCH steps (`TripFit.add_samples`, the bulk session's); the same
    estimates (checked)."""
    steps = fit_steps(path, config)

    def fresh() -> TripFit:
        dt = 1.0 / config.sample_rate_hz
        mean = config.accel_from_wheel
        return TripFit(gears=config.gated_gears, dt_s=dt, sensed_period_mean=mean)

    def one_at_a_time() -> list[Any]:
        fit, out = fresh(), []
        for step in steps:
            seconds = fit.seconds
            for sample in step:
                fit.add_sample(*sample)
            if fit.seconds != seconds:
                out.append(fit.estimate())
        return out

    def on_arrays() -> list[Any]:
        fit, out = fresh(), []
        for k in range(0, len(steps), FIT_STEPS_PER_BATCH):
            batch = steps[k : k + FIT_STEPS_PER_BATCH]
            ends = np.cumsum([len(step) for step in batch]).tolist()
            done = fit.add_samples([s for step in batch for s in step], ends)
            out += [fitted for took, fitted in done if took]
        return out

    cpu_s: dict[str, float] = {}
    cpu_s["fit_one_at_a_time"], want = cpu(one_at_a_time, repeat)
    cpu_s["fit_on_arrays"], got = cpu(on_arrays, repeat)
    differ = difference(got, want)
    assert differ is None, f"the fit on arrays != one at a time: {differ}"
    return cpu_s


def measure(path: Path, config: PipelineConfig, repeat: int) -> dict[str, Any]:
    shipped = models.shipped()

    def stream() -> Replay:
        return run_replay(path, Session.from_path(shipped, config))

    def bulk() -> Replay:
        return replay_bulk(path, cast(BulkSession, BulkSession.from_path(shipped, config)))

    def prepare() -> None:
        BulkPipeline(config).prepare(frames)

    frames, _ = read_frames(path, Counter())
    n = len(frames)
    row: dict[str, Any] = {"log": str(path), "frames": n}
    cpu_s: dict[str, float] = {}
    cpu_s["python_can"], counted = cpu(lambda: python_can(path), repeat)
    assert counted == n, (counted, n)
    cpu_s["vlsd_reader"], _ = cpu(lambda: vlsd_reader(path), repeat)
    cpu_s["stream"], want = cpu(stream, repeat)
    cpu_s["bulk"], got = cpu(bulk, repeat)
    cpu_s["bulk_read"], _ = cpu(lambda: read_frames(path, Counter()), repeat)
    cpu_s["bulk_prepare"], _ = cpu(prepare, repeat)
    cpu_s["bulk_rest"] = max(cpu_s["bulk"] - cpu_s["bulk_read"] - cpu_s["bulk_prepare"], 0.0)
    cpu_s.update(fit_paths(path, config, repeat))
    # the network's share: its windows, one call each (stream) or in batches (bulk)
    model = load_model(str(shipped))
    window = np.zeros((model.window_len, model.n_features))
    per_window, _ = cpu(lambda: [model.predict_one(window) for _ in range(20)], repeat)
    cpu_s["model_stream"] = per_window / 20 * len(want.windows)
    windows = [window] * len(want.windows)
    cpu_s["model_bulk"], _ = cpu(lambda: masses(model, windows), repeat)
    for path_name in ("stream", "bulk"):
        cpu_s[f"{path_name}_without_model"] = cpu_s[path_name] - cpu_s[f"model_{path_name}"]
    differ = difference((got.windows, got.summary), (want.windows, want.summary))
    assert differ is None, f"bulk != stream: {differ}"
    row["cpu_s"] = {k: round(v, 4) for k, v in cpu_s.items()}
    row["frames_per_cpu_s"] = {k: round(n / v) if v > 0 else None for k, v in cpu_s.items()}
    for share in ("model_stream", "model_bulk", "fit_one_at_a_time", "fit_on_arrays"):
        row["frames_per_cpu_s"][share] = None  # not a path: a share of one
    row["windows"] = len(want.windows)
    row["mass_kg"] = want.summary["mass_kg"] if want.summary else None
    row["bulk_over_python_can"] = round(cpu_s["python_can"] / cpu_s["bulk"], 2)
    row["bulk_over_stream"] = round(cpu_s["stream"] / cpu_s["bulk"], 2)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="simulated bus time")
    parser.add_argument("--real", nargs="*", type=Path, help="real candump -L captures")
    parser.add_argument("--repeat", type=int, default=3, help="runs per path (median)")
    parser.add_argument("--formats", nargs="+", default=list(FORMATS), choices=list(FORMATS))
    parser.add_argument("--json", default="out/bench-bulk.json")
    args = parser.parse_args()
    config = PipelineConfig.for_model(read_metadata(models.shipped()), reference_torque_nm=None)
    real = args.real if args.real is not None else [p for p in [REAL_DEFAULT] if p.is_file()]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        sim = Path(tmp) / "sim.log"
        spec = RunSpec(mass_kg=12000.0, seed=1, background=True)
        write_log(
            sim, list(ManoeuvreRun(spec, Manoeuvre(70.0, 0.5, 0.9, 1.0, args.seconds)).frames())
        )
        for source in [sim, *real]:
            for fmt in args.formats:
                path = written(source, Path(tmp) / f"{source.stem}{FORMATS[fmt]}")
                row = measure(path, config, args.repeat)
                row["log"] = "simulated" if source == sim else str(source)
                row["format"] = fmt
                rows.append(row)
                rate = row["frames_per_cpu_s"]
                print(
                    f"{Path(row['log']).name} as {fmt}: {row['frames']:,} frames, frames/s per "
                    f"core: python-can {rate['python_can']:,}, vlsd reader "
                    f"{rate['vlsd_reader']:,}, stream {rate['stream']:,}, bulk {rate['bulk']:,} "
                    f"(x{row['bulk_over_python_can']} python-can, x{row['bulk_over_stream']} "
                    f"stream; bulk stages: read "
                    f"{rate['bulk_read']:,}, prepare {rate['bulk_prepare']:,}, rest "
                    f"{rate['bulk_rest']:,}; without the model's {row['windows']} windows: stream "
                    f"{rate['stream_without_model']:,}, bulk {rate['bulk_without_model']:,}; "
                    f"the trip fit alone: {row['cpu_s']['fit_one_at_a_time']:.3f} s one sample "
                    f"at a time, {row['cpu_s']['fit_on_arrays']:.3f} s on arrays)",
                    flush=True,
                )
    print(table(rows))
    report = {
        "python": sys.version.split()[0],
        "can": can.__version__,
        "cpu_count": os.cpu_count(),
        "repeat": args.repeat,
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "rows": rows,
    }
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out} (load average {report['load_average_1min_after']} after the run)")


if __name__ == "__main__":
    main()
