"""Where a simulated run's frames go: a log file (python-can's writers) or a live bus."""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import can

from vlsd.bus import paced
from vlsd.errors import UsageError
from vlsd.sim.traffic import Frame


def to_message(frame: Frame, channel: str | None = None) -> can.Message:
    t_s, can_id, data = frame
    return can.Message(
        timestamp=t_s,
        arbitration_id=can_id,
        is_extended_id=True,
        data=data,
        channel=channel,
        is_rx=True,
    )


def truth_path(log_path: str | Path) -> Path:
    """FILE.log -> FILE.truth.csv (also for FILE.log.gz, FILE.blf, ...)."""
    p = Path(log_path)
    name = p.name
    for suffix in (".gz",):
        name = name.removesuffix(suffix)
    stem = name.rsplit(".", 1)[0] if "." in name else name
    return p.with_name(stem + ".truth.csv")


def supported_suffix(path: str | Path) -> None:
    suffixes = Path(path).suffixes
    known = {".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".txt", ".db"}
    real = [s for s in suffixes if s != ".gz"]
    if not real or real[-1].lower() not in known:
        raise UsageError(
            f"cannot write {path}: expected a log suffix "
            f"({', '.join(sorted(known))}, optionally .gz), but got {''.join(suffixes) or 'none'}"
        )


def _temp_beside(path: Path) -> Path:
    # Same folder and same suffixes, so the writer picks the same format and os.replace is atomic.
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix="".join(path.suffixes), dir=path.parent
    )
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # what a plain open() would have given
    return Path(tmp)


def write_log(
    path: str | Path,
    frames: Iterable[Frame],
    truth_rows: Sequence[tuple[object, ...]] | None = None,
    truth_columns: Sequence[str] = (),
    channel: str = "can0",
) -> int:
    """Write frames through python-can's writer for the suffix (candump -L for .log), and the
    truth beside it. Both appear only once complete; a failure leaves no partial file."""
    path = Path(path)
    supported_suffix(path)
    tmp_log = _temp_beside(path)
    tmp_truth: Path | None = None
    count = 0
    try:
        with can.Logger(str(tmp_log)) as writer:
            for frame in frames:
                writer.on_message_received(to_message(frame, channel))
                count += 1
        if truth_rows is not None:
            final_truth = truth_path(path)
            tmp_truth = _temp_beside(final_truth)
            with open(tmp_truth, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(truth_columns)
                w.writerows(truth_rows)
            os.replace(tmp_truth, final_truth)
            tmp_truth = None
        os.replace(tmp_log, path)
    except BaseException:
        for tmp in (tmp_log, tmp_truth):
            if tmp is not None and tmp.exists():
                tmp.unlink()
        raise
    return count


def play(
    bus: can.BusABC, frames: Iterable[Frame], rate: float = 1.0, keep_timestamps: bool = False
) -> int:
    """Send simulated frames at their recorded pace (`vlsd.bus.paced`); returns the count sent."""
    return sum(1 for _ in paced(bus, (to_message(f) for f in frames), rate, keep_timestamps))


__all__ = ["play", "supported_suffix", "to_message", "truth_path", "write_log"]
