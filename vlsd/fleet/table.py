"""The fleet table: one row per trip, Parquet (pyarrow) with a CSV of the same stem beside it.

Columns (`COLUMNS`): the log as given and the sha256 of its content (resuming skips logs whose
digest is already in the table), the truck and where its name came from, the trip's number,
frame times and how it ended, frames, distance, the published mass with its spread and state,
windows completed and used, the time to the trip's first converged estimate, the known mass and
maximum laden mass (from `--masses`), the error, whether the trip is overloaded, and the log's
status (ok/failed) with the reason in words. pyarrow is imported only here, by `vlsd fleet`.
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from vlsd.errors import DataError, VlsdError

# (name, pyarrow type name): the table's schema, in order.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("log", "string"),
    ("log_sha256", "string"),
    ("truck", "string"),
    ("truck_source", "string"),
    ("trip", "int64"),
    ("start_time", "timestamp"),
    ("end_time", "timestamp"),
    ("start_s", "float64"),
    ("end_s", "float64"),
    ("ended_by", "string"),
    ("frames", "int64"),
    ("distance_km", "float64"),
    ("mass_kg", "float64"),
    ("spread_kg", "float64"),
    ("state", "string"),
    ("windows", "int64"),
    ("windows_used", "int64"),
    ("first_estimate_s", "float64"),
    ("known_mass_kg", "float64"),
    ("error_kg", "float64"),
    ("error_pct", "float64"),
    ("max_laden_mass_kg", "float64"),
    ("overloaded", "bool"),
    ("status", "string"),
    ("reason", "string"),
)
MASSES_COLUMNS = ("log", "trip", "truck", "mass_kg", "max_laden_mass_kg")


def sha256_of(path: str, chunk: int = 1 << 20) -> str | None:
    """The hex sha256 of a file's bytes; None when it cannot be read."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(chunk):
                digest.update(block)
    except OSError:
        return None
    return digest.hexdigest()


def csv_path(parquet_path: str | Path) -> Path:
    """OUT.parquet -> OUT.csv."""
    return Path(parquet_path).with_suffix(".csv")


def _schema() -> Any:
    import pyarrow as pa

    types = {
        "string": pa.string(),
        "int64": pa.int64(),
        "float64": pa.float64(),
        "bool": pa.bool_(),
        "timestamp": pa.timestamp("ms", tz="UTC"),
    }
    return pa.schema([(name, types[kind]) for name, kind in COLUMNS])


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """The rows of an existing table (none when there is no file)."""
    if not Path(path).exists():
        return []
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several kinds on a file that is not Parquet
        raise DataError(
            f"{path}: expected a vlsd fleet table (Parquet) to resume, but got an unreadable "
            f"file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        ) from None
    missing = [name for name, _ in COLUMNS if name not in table.column_names]
    if missing:
        raise DataError(
            f"{path}: expected a vlsd fleet table to resume, but it has no {', '.join(missing)}"
        )
    rows: list[dict[str, Any]] = table.select([n for n, _ in COLUMNS]).to_pylist()
    return rows


def write_table(path: str | Path, rows: Iterable[dict[str, Any]]) -> None:
    """Write the Parquet table and its CSV, each replacing the old file only once complete."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(path)
    complete = [{name: row.get(name) for name, _ in COLUMNS} for row in rows]
    table = pa.Table.from_pylist(complete, schema=_schema())
    for final, write in (
        (out, lambda p: pq.write_table(table, p)),
        (csv_path(out), lambda p: _write_csv(p, complete)),
    ):
        tmp = final.with_name(f".{final.name}.tmp")
        try:
            write(str(tmp))
            os.replace(tmp, final)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise VlsdError(f"cannot write {final}: {exc.strerror or exc}", 73) from None


def _time(seconds: float | None) -> datetime.datetime | None:
    return None if seconds is None else datetime.datetime.fromtimestamp(seconds, datetime.UTC)


def _write_csv(path: str, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(name for name, _ in COLUMNS)
        for row in rows:
            w.writerow(_csv_value(row[name]) for name, _ in COLUMNS)


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if hasattr(value, "isoformat"):
        return value.isoformat(timespec="milliseconds")
    return value


class Masses:
    """The `--masses` table: log (a path relative to the CSV or a file name), trip (empty: every
    trip of the log), truck, known mass_kg, max_laden_mass_kg (each may be empty)."""

    def __init__(self, path: str | None = None) -> None:
        self.rows: dict[tuple[str, int | None], dict[str, Any]] = {}
        if path is None:
            return
        try:
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames is None or "log" not in reader.fieldnames:
                    raise DataError(
                        f"--masses {path}: expected a CSV with the columns "
                        f"{','.join(MASSES_COLUMNS)}, but got {reader.fieldnames}"
                    )
                base = Path(path).parent
                for n, row in enumerate(reader, start=2):
                    self._add(base, row, f"--masses {path}, line {n}")
        except OSError as exc:
            raise DataError(f"--masses {path}: cannot read ({exc.strerror or exc})") from None

    def _add(self, base: Path, row: dict[str, str], where: str) -> None:
        try:
            trip = int(row["trip"]) if row.get("trip") else None
            entry = {
                "truck": row.get("truck") or None,
                "known_mass_kg": float(row["mass_kg"]) if row.get("mass_kg") else None,
                "max_laden_mass_kg": (
                    float(row["max_laden_mass_kg"]) if row.get("max_laden_mass_kg") else None
                ),
            }
        except ValueError as exc:
            raise DataError(
                f"{where}: expected numbers for trip and masses, but got {exc}"
            ) from None
        log = row["log"]
        for key in (str((base / log).resolve()), Path(log).name):
            self.rows.setdefault((key, trip), entry)

    def lookup(self, log: str, trip: int | None) -> dict[str, Any]:
        """What the table says of this log's trip (empty when nothing)."""
        resolved, name = str(Path(log).resolve()), Path(log).name
        for key in ((resolved, trip), (resolved, None), (name, trip), (name, None)):
            if key in self.rows:
                return self.rows[key]
        return {}


def complete_row(
    row: dict[str, Any], log: str, digest: str | None, masses: Masses, max_laden_kg: float
) -> dict[str, Any]:
    """A task's row with the batch's columns: the log, its digest, what `--masses` knows, the
    error and the overload flag (a trip's own estimate above the maximum laden mass)."""
    out = {"log": log, "log_sha256": digest, **row}
    out["start_time"], out["end_time"] = _time(row.get("start_s")), _time(row.get("end_s"))
    known = masses.lookup(log, row.get("trip"))
    if known.get("truck") and known["truck"] != out.get("truck"):
        out["truck"], out["truck_source"] = known["truck"], "masses"
    limit = known.get("max_laden_mass_kg") or max_laden_kg
    out["max_laden_mass_kg"] = limit
    mass, truth = out.get("mass_kg"), known.get("known_mass_kg")
    out["known_mass_kg"] = truth
    if mass is not None and truth is not None:
        out["error_kg"] = round(mass - truth, 1)
        out["error_pct"] = round(100.0 * (mass - truth) / truth, 2)
    own = out.get("first_estimate_s") is not None
    out["overloaded"] = None if mass is None or not own else bool(mass > limit)
    return out
