"""Running the per-log task over a batch: in this process, or as Ray tasks (one per log).

`inputs` turns the command line's PATHs into logs: a log, a folder (its logs, recursively), a
glob, or a list file (a file that reads as no log, each line naming a path, folder or glob; `#`
starts a comment).
`run_batch` yields each log's rows as they come: serially in this process (`workers` 1 and no
address: Ray is not even imported) or on Ray, local (`ray.init(num_cpus=workers)`, quiet, no
dashboard) or joining the cluster at `address` (`host:port` of a head started by `ray start
--head`, probed first: Ray itself waits minutes for an address where nothing answers). Each log is
one task; a task that dies is a failed row, never the end of the batch.
`map_tasks` runs any function over a list the same way (serially, or one Ray task per item), its
results in order: `vlsd train`'s simulated runs and a sweep's networks.
"""

from __future__ import annotations

import glob
import gzip
import logging
import socket
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from vlsd.errors import DataError, UsageError
from vlsd.fleet.trips import FleetJob, failed_row, log_trips
from vlsd.logs import SUFFIXES, log_format

Task = Callable[[str, FleetJob], list[dict[str, Any]]]
INSTALL_HINT = "pip install 'vlsd[fleet]'"
_GLOB_CHARS = frozenset("*?[")
MAX_LIST_BYTES = 64 << 20  # a list of a million paths
PROBE_TIMEOUT_S = 5.0  # a cluster's address answers within this, or is refused


def _is_log_name(path: Path) -> bool:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes[-1:] == [".gz"]:
        suffixes.pop()
    if not suffixes or suffixes[-1] not in SUFFIXES or path.name.startswith("."):
        return False
    return not path.name.lower().endswith((".truth.csv", ".truth.csv.gz"))


def _readable_log(path: Path) -> bool:
    try:
        fmt = log_format(path)
    except DataError:
        return False
    if fmt != ".csv":
        return True
    opener: Any = gzip.open if path.suffix.lower() == ".gz" else open
    with opener(path, "rt", encoding="utf-8", errors="replace") as f:
        return f.readline().startswith("timestamp,arbitration_id")  # python-can's CSV


def _folder_logs(folder: Path) -> list[str]:
    """The logs under a folder, by suffix (CSV files only when they read as CAN logs)."""
    found = []
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or not _is_log_name(p):
            continue
        if ".csv" in [s.lower() for s in p.suffixes] and not _readable_log(p):
            continue
        found.append(str(p))
    return found


def _list_entries(path: Path) -> list[str] | None:
    """The entries of a list file, None when `path` is not one: a file that is no log and whose
    lines name paths (existing ones, globs, or names of logs)."""
    if _readable_log(path):
        return None
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read(MAX_LIST_BYTES).splitlines()
    except OSError:
        return None
    entries = [e for e in (line.split("#", 1)[0].strip() for line in lines) if e]
    out = []
    for entry in entries:
        p = Path(entry)
        if not p.is_absolute() and not p.exists() and not _GLOB_CHARS & set(entry):
            p = path.parent / entry
        if not (p.exists() or _GLOB_CHARS & set(entry) or _is_log_name(p)):
            return None  # a line that names nothing: not a list
        out.append(str(p))
    return out or None


def inputs(paths: list[str], depth: int = 0) -> list[str]:
    """The logs the PATHs name, in order, each once."""
    found: list[str] = []
    for given in paths:
        p = Path(given)
        if p.is_dir():
            found += _folder_logs(p)
        elif p.is_file():
            entries = _list_entries(p) if depth == 0 else None
            found += [given] if entries is None else inputs(entries, depth + 1)
        elif _GLOB_CHARS & set(given):
            for match in sorted(glob.glob(given, recursive=True)):
                m = Path(match)
                if m.is_file() and _is_log_name(m):
                    found.append(match)
        else:
            found.append(given)  # no such file: its row says so
    return list(dict.fromkeys(found))


def _guarded(task: Task, path: str, job: FleetJob) -> list[dict[str, Any]]:
    """The task's rows, or one failed row whatever it raised."""
    try:
        return task(path, job)
    except Exception as exc:
        return [failed_row(path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)]


def run_batch(
    paths: list[str],
    job: FleetJob,
    workers: int = 1,
    address: str | None = None,
    task: Task = log_trips,
    where: Callable[[str], None] | None = None,
) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    """(log, its rows) for every log, in the order they finish; `where` is told in words where
    the tasks run once that is known (e.g. "on the Ray cluster at ADDR, 16 CPUs")."""
    if workers < 1:
        raise UsageError(f"--workers: expected a number of workers >= 1, but got {workers}")
    if workers == 1 and address is None:
        if where is not None:
            where("in this process")
        return ((path, _guarded(task, path, job)) for path in paths)
    return _on_ray(paths, job, workers, address, task, where)


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UsageError(f"expected Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Refuse in one line a cluster address (`host:port`, or `ray://host:port` for Ray Client)
    where nothing accepts a connection within `timeout_s`; other forms (`auto`) are Ray's to
    look up."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not (sep and host and port.isdigit()):
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        start = (
            f"ray start --head --ray-client-server-port {port}` with ray[client]"
            if address.startswith("ray://")
            else f"ray start --head --port {port}`"
        )
        raise DataError(
            f"cannot reach the Ray cluster at {address}: {why}; expected a running Ray head "
            f"there (`{start} on that host)"
        ) from None


def start_ray(workers: int, address: str | None) -> bool:
    """Start (or join) Ray unless this process has already; True when started here."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    if address is not None:
        probe(address)
    quiet: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if address is not None:
            ray.init(address=address, **quiet)
        else:
            # "local": a new instance even where `ray start` left one to connect to
            ray.init(address="local", num_cpus=workers, include_dashboard=False, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise DataError(f"cannot start {where}: {str(exc).splitlines()[0]}") from None
    return True


def map_tasks(
    fn: Callable[..., Any],
    items: Sequence[Any],
    workers: int = 1,
    address: str | None = None,
    shared: Any = None,
    cpus_per_task: int = 1,
) -> Iterator[Any]:
    """`fn(item)` (or `fn(shared, item)` when `shared` is given) for every item, in their order:
    in this process (`workers` 1 and no address: Ray is not imported), else one Ray task each
    (`cpus_per_task` CPUs), `shared` put in Ray's object store once. A task that raises raises
    here."""
    call = fn if shared is None else partial(fn, shared)
    if workers < 1:
        raise UsageError(f"--workers: expected a number of workers >= 1, but got {workers}")
    if workers == 1 and address is None:
        yield from map(call, items)
        return
    ray = import_ray()
    started = start_ray(workers, address)
    try:
        remote = ray.remote(num_cpus=cpus_per_task, max_retries=0)(fn)
        head = () if shared is None else (ray.put(shared),)
        refs = [remote.remote(*head, item) for item in items]
        for ref in refs:
            yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def _on_ray(
    paths: list[str],
    job: FleetJob,
    workers: int,
    address: str | None,
    task: Task,
    where: Callable[[str], None] | None,
) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    ray = import_ray()
    started = start_ray(workers, address)
    try:
        if where is not None:
            cpus = int(ray.cluster_resources().get("CPU", 0))
            ray_is = f"the Ray cluster at {address}" if address else "a local Ray"
            where(f"on {ray_is}, {cpus} CPUs")
        remote = ray.remote(num_cpus=1, max_retries=0)(_guarded)
        job_ref = ray.put(job)
        pending = {remote.remote(task, path, job_ref): path for path in paths}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                path = pending.pop(ref)
                try:
                    rows = ray.get(ref)
                except Exception as exc:  # the worker died: RayTaskError, WorkerCrashedError
                    rows = [failed_row(path, f"task failed: {str(exc).splitlines()[0]}")]
                yield path, rows
    finally:
        if started:
            ray.shutdown()


__all__ = [
    "INSTALL_HINT",
    "Task",
    "import_ray",
    "inputs",
    "map_tasks",
    "probe",
    "run_batch",
    "start_ray",
]
