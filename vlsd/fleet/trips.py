"""One log -> its trips: the per-log task of `vlsd fleet` (a log's path in, its rows out).

The log goes through `vlsd.replay.replay_log` and the daemon's own `Session`, exactly as
`vlsd replay` takes it, so the last trip's published mass is replay's final `mass_kg`. Beside the
session, `_Watch` reads what the table needs frame by frame: where a trip ends, which truck this
is and how far it drove. A trip ends

- at a power cycle (`vlsd.session.PowerCycles`): the log goes quiet for `POWER_CYCLE_GAP_S` or
  more, or its time runs back (the logger restarted), where the session starts its next
  estimate too, or
- at a loading stop: the aggregator's own (a standstill with the parking brake set for
  `AggregateConfig.loading_stop_s`), found in `Session.stats().loading_stops`, looked at once a
  second of frame time; the trip ends where the stop is recognised.

A trip's published mass is what the truck published at its end: its own estimate when one
converged in it (`first_estimate_s` says when), else the value held from before (state "held"),
else none. The truck is named by its engine's NAME (the Address Claimed of source address 0x00,
J1939-81), else by the VIN (PGN 65260, SPN 237: ASCII ended by "*", J1939-71) broadcast with
BAM, else by the file name.

The task never raises: a log that cannot be read is one row with status "failed" and the error's
one line. The bulk path's task, `vlsd.bulk.trips.bulk_log_trips`, has the same signature and
gives the same rows (it builds them with `watch_rows` too).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, cast

import can

from vlsd.aggregate import AggregateConfig, Published
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_ADDRESS_CLAIMED, PGN_TP_CM, PGN_TP_DT
from vlsd.j1939.tp import BamReassembler
from vlsd.model import load_model
from vlsd.pipeline.config import PipelineConfig
from vlsd.replay import Replay, explain, finite_round, replay_log
from vlsd.session import PowerCycles, Session, SessionStats
from vlsd.truck import REFERENCE_TRUCK, TruckParams

S = TypeVar("S", bound=Session)

STOP_CHECK_S = 1.0  # frame time between looks at the session's loading-stop count
MIN_TRIP_M = 10.0  # a trip shorter than this, without a window, is a standstill: no trip
MAX_STEP_S = 1.0  # speed held at most this long when integrating distance (the pipeline's gap)
ENGINE_SA = 0x00
PGN_VI = 0xFEEC  # 65260 Vehicle Identification (VIN, SPN 237)
_CLAIM_KEY = PGN_ADDRESS_CLAIMED >> 8  # DP|PF of a 29-bit id, (can_id >> 16) & 0x3FF
_TP_KEYS = (PGN_TP_CM >> 8, PGN_TP_DT >> 8)
_LOG_SUFFIXES = (".gz", ".log", ".txt", ".asc", ".blf", ".trc", ".mf4", ".csv", ".db")


@dataclass(frozen=True)
class FleetJob:
    """What every task needs besides its log (sent once to the workers)."""

    model_path: str
    config: PipelineConfig
    aggregate: AggregateConfig | None = None  # None: the daemon's default
    truck: TruckParams = REFERENCE_TRUCK  # the profile's truck (the trip fit's driveline)
    grade_model_path: str | None = None  # a model that reads the grade, paired (Session)

    def session(self, kind: type[S]) -> S:
        """A new session of `kind` (Session or the bulk path's) for one log."""
        grade = None if self.grade_model_path is None else load_model(self.grade_model_path)
        return cast(
            S,
            kind.from_path(
                self.model_path, self.config, self.aggregate, truck=self.truck, grade_model=grade
            ),
        )


def name_label(name: int) -> str:
    """A truck named by its engine's 64-bit J1939 NAME."""
    return f"NAME:{name:016X}"


def file_label(path: str) -> str:
    """A truck named by its log's file name, log suffixes removed."""
    name = Path(path).name
    while Path(name).suffix.lower() in _LOG_SUFFIXES:
        name = name[: -len(Path(name).suffix)]
    return name


@dataclass
class _Trip:
    """One trip while it is read."""

    stats_at_start: SessionStats  # the session's counts when it began
    start_s: float | None = None
    end_s: float | None = None
    messages: int = 0
    distance_m: float = 0.0
    windows: int = 0
    windows_used: int = 0
    first_estimate_t: float | None = None
    last_published: Published | None = None
    ended_by: str = "end of log"


@dataclass
class _Watch:
    """Reads the messages on their way into the session: trip ends, the truck, distance."""

    session: Session
    trips: list[_Trip] = field(default_factory=list)
    name: int | None = None
    vin: str | None = None

    def __post_init__(self) -> None:
        ccvs1 = Codec.default().group("CCVS1")
        self._speed_pgn = ccvs1.pgn
        self._speed = ccvs1.field("speed_mps").packed()[1:]
        self._tp = BamReassembler()
        self._stops = 0
        self._next_check = -math.inf
        self._power_cycles = PowerCycles()
        self._speed_t: float | None = None
        self._speed_mps = 0.0
        self.trip = _Trip(self.session.stats())

    def through(self, messages: Iterator[can.Message]) -> Iterable[can.Message]:
        for msg in messages:
            t_s = msg.timestamp
            if self._power_cycles.new(t_s):
                self.close("power cycle")
                self._speed_t = None
                self._next_check = t_s + STOP_CHECK_S
            elif t_s >= self._next_check:
                self._check_stop(t_s)
            trip = self.trip
            if trip.start_s is None:
                trip.start_s = t_s
            if trip.end_s is None or t_s > trip.end_s:
                trip.end_s = t_s
            trip.messages += 1
            if msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame:
                self._read(t_s, msg.arbitration_id, msg.data)
            yield msg

    def _check_stop(self, t_s: float) -> None:
        self._next_check = t_s + STOP_CHECK_S
        stops = self.session.stats().loading_stops
        if stops > self._stops:
            self._stops = stops
            self.close("loading stop")

    def _read(self, t_s: float, can_id: int, data: bytes | bytearray) -> None:
        pgn = (can_id >> 8) & 0x3FFFF
        if pgn == self._speed_pgn:
            start, mask, scale, offset, max_valid = self._speed
            raw = (int.from_bytes(data, "little") >> start) & mask
            if self._speed_t is not None:
                self.trip.distance_m += self._speed_mps * min(t_s - self._speed_t, MAX_STEP_S)
            self._speed_t = t_s
            self._speed_mps = raw * scale + offset if raw <= max_valid else 0.0
            return
        key = pgn >> 8
        if key == _CLAIM_KEY:
            if self.name is None and can_id & 0xFF == ENGINE_SA and len(data) == 8:
                self.name = int.from_bytes(data, "little")
        elif key in _TP_KEYS and self.vin is None:
            done = self._tp.feed(can_id, bytes(data), t_s)
            if done is not None and done.pgn == PGN_VI:
                self.vin = vin_of(done.payload)
        elif pgn == PGN_VI and self.vin is None:
            self.vin = vin_of(bytes(data))

    def close(self, why: str) -> None:
        """End the current trip (if anything happened in it) and start the next."""
        trip = self.trip
        if trip.messages == 0:
            return
        trip.ended_by = why
        self.trips.append(trip)
        self.trip = _Trip(self.session.stats())

    def add_window(self, t_end_s: float, used: bool, published: Published) -> None:
        trip = self.trip
        trip.windows += 1
        trip.windows_used += used
        trip.last_published = published
        if published.state == "converged" and trip.first_estimate_t is None:
            trip.first_estimate_t = t_end_s

    def truck(self, path: str) -> tuple[str, str]:
        """(truck, where its name came from)."""
        if self.name is not None:
            return name_label(self.name), "name"
        if self.vin:
            return self.vin, "vin"
        return file_label(path), "file"


def vin_of(payload: bytes) -> str | None:
    """The VIN of a Vehicle Identification payload (ASCII up to "*"), None if it holds none."""
    text = payload.split(b"*", 1)[0].decode("ascii", errors="replace").strip()
    return text if text and text.isprintable() else None


def _within(end: SessionStats, start: SessionStats, published: Published) -> SessionStats:
    """The counts of one trip: `end` less `start`, with the trip's published estimate."""
    return dataclasses.replace(
        end,
        frames=end.frames - start.frames,
        samples_accepted=end.samples_accepted - start.samples_accepted,
        windows=end.windows - start.windows,
        windows_used=end.windows_used - start.windows_used,
        rejections=end.rejections - start.rejections,
        activation_rejections=end.activation_rejections - start.activation_rejections,
        published=published,
    )


def _reason(trip: _Trip, stats: SessionStats, config: PipelineConfig) -> str:
    published = stats.published
    if trip.first_estimate_t is not None or published.mass_kg is None:
        return explain(stats, config, trip.messages)
    none = dataclasses.replace(published, mass_kg=None, spread_kg=None)
    why = explain(dataclasses.replace(stats, published=none), config, trip.messages)
    return f"held {published.mass_kg:.0f} kg from before; {why}"


def _row(
    trip: _Trip, number: int, published: Published, end: SessionStats, job: FleetJob
) -> dict[str, Any]:
    stats = _within(end, trip.stats_at_start, published)
    first = trip.first_estimate_t
    return {
        "trip": number,
        "start_s": trip.start_s,
        "end_s": trip.end_s,
        "ended_by": trip.ended_by,
        "frames": trip.messages,
        "distance_km": round(trip.distance_m / 1000.0, 3),
        "mass_kg": finite_round(published.mass_kg, 1),
        "spread_kg": finite_round(published.spread_kg, 1),
        "state": published.state,
        "windows": trip.windows,
        "windows_used": trip.windows_used,
        "first_estimate_s": None
        if first is None or trip.start_s is None
        else round(first - trip.start_s, 1),
        "status": "ok",
        "reason": _reason(trip, stats, job.config),
    }


def log_trips(path: str, job: FleetJob) -> list[dict[str, Any]]:
    """The trip rows of one log (the columns of `vlsd.fleet.table` that a log decides); one
    failed row when it cannot be read."""
    try:
        session = job.session(Session)
        report = Replay.of(path, job.config)
        watch = _Watch(session)
        for estimate, published in replay_log(report, session, watch.through):
            watch.add_window(estimate.t_end_s, estimate.reason is None, published)
        watch.close("end of log")
        return watch_rows(path, watch, session.stats(), job)
    except Exception as exc:  # a bad log is a row, never the end of the batch
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [failed_row(path, text)]


def watch_rows(path: str, watch: _Watch, end: SessionStats, job: FleetJob) -> list[dict[str, Any]]:
    """The rows of a log read to its end (`end`: the session's counts then)."""
    trips = _merge_standstills(watch.trips or [watch.trip])
    truck, source = watch.truck(path)
    rows = []
    for k, trip in enumerate(trips, start=1):
        # The counts when the trip ended: those the next one began with (the last: the end).
        after = trips[k].stats_at_start if k < len(trips) else end
        published = after.published
        if k < len(trips) and trip.last_published is not None:
            published = trip.last_published  # before a loading stop cleared it
        row = _row(trip, k, published, after, job)
        rows.append({"truck": truck, "truck_source": source, **row})
    return rows


def _merge_standstills(trips: list[_Trip]) -> list[_Trip]:
    """Trips in which the truck neither moved nor gave a window joined to the trip before (the
    standstill after a loading stop, before the engine goes off)."""
    out = trips[:1]
    for trip in trips[1:]:
        if trip.windows or trip.distance_m >= MIN_TRIP_M:
            out.append(trip)
            continue
        before = out[-1]
        before.end_s, before.ended_by = trip.end_s, trip.ended_by
        before.messages += trip.messages
        before.distance_m += trip.distance_m
    return out


def failed_row(path: str, reason: str) -> dict[str, Any]:
    return {"truck": file_label(path), "truck_source": "file", "status": "failed", "reason": reason}


__all__ = [
    "FleetJob",
    "failed_row",
    "file_label",
    "log_trips",
    "name_label",
    "vin_of",
    "watch_rows",
]
