"""`vlsd run`: the daemon. One loop around `bus.recv(timeout)`: frames go to the J1939 node and
to the estimation session; the published estimate goes back onto the bus as CVW and VLSD_STATUS.

Start: load the model (refused, exit 65, if it does not fit the pipeline), load the state file
(its mass is published as "held" until a new estimate converges), open the bus with kernel
receive filters for the groups the estimator and the node read, claim an address, tell systemd
READY=1. Run: WATCHDOG=1 from the loop itself, STATUS= with the current estimate, the state file
saved when a new estimate converges (and again, at most once a minute, while a converged value
moves: trucks lose power without a SIGTERM). Stop (SIGTERM, SIGINT or `request_stop`):
STOPPING=1, save the state, close the bus, exit 0.

Per-frame trouble is counted (pipeline, transport, node counters) and never fatal. A failure to
receive ends the process with EX_IOERR (74) so that systemd restarts it; so does a bus that has
refused every transmission for SEND_FAILURE_LIMIT_S. A frame the bus refused is reported to the
node (a refused address claim is not a claim: vlsd.j1939.node).

Diagnostics (vlsd.diagnostics): DM1 every second with the active trouble codes (missing inputs,
our own faults), answered on request too; another node's CVW or VW is compared with our mass
(VLSD_STATUS VlsdOtherMassDiff, a DTC past `j1939.compare_tolerance_pct`) and never used.

The bus itself: the socket's receive buffer is raised to RECEIVE_BUFFER_BYTES (a few seconds of
a full bus, vlsd.bus), the kernel's drop count is read every DM1 period (stats `rx_dropped`,
a DTC), and the controller's error state is followed from error frames: each change is logged
once. Address contests, Request floods and drops are logged as one summary line per
NETWORK_SUMMARY_S in which anything happened, not per frame; losing an address, Cannot Claim
and a claimed address are logged when they happen.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

import can

from vlsd import models
from vlsd.aggregate import Published
from vlsd.bus import FRAME_COST_BYTES, BusHealth, kernel_drops, open_bus, set_receive_buffer
from vlsd.calibration import EmptyTripWatch, calibration_for, file_digest
from vlsd.config import DaemonConfig, check_state_file
from vlsd.diagnostics import DM1_PERIOD_S, Diagnostics, OtherMass, difference_pct, dm1_payload
from vlsd.errors import ConfigError, VlsdError
from vlsd.j1939.codec import Codec
from vlsd.j1939.ids import PGN_ADDRESS_CLAIMED, PGN_DM1, PGN_REQUEST, PGN_TP_CM, PGN_TP_DT
from vlsd.j1939.node import Node, NodeConfig, Tx
from vlsd.model import load_model
from vlsd.pipeline.config import wants_grade
from vlsd.pipeline.core import groups_read
from vlsd.publish import (
    PGN_CVW,
    PGN_VLSD_SOURCES,
    PGN_VLSD_STATUS,
    REJECTION_NOT_AVAILABLE,
    cvw_payload,
    published_status,
    rejection_between,
    sources_payload,
)
from vlsd.session import Session, SessionStats, metadata_mismatch, physical_reasons
from vlsd.statefile import held_mass_kg, load_state, save_state, state_from_published
from vlsd.systemd import Notifier
from vlsd.truck.profile import check_model_profile, load_profile

log = logging.getLogger(__name__)

EX_IOERR = 74  # sysexits.h: an input/output error (the bus); systemd restarts on it
MAX_WAIT_S = 0.2  # longest recv() wait: bounds the reaction to a stop request
SEND_TIMEOUT_S = 0.05
SEND_FAILURE_LIMIT_S = 10.0
RESAVE_INTERVAL_S = 60.0
RESAVE_MIN_CHANGE_KG = 10.0  # CVW's resolution
REFERENCE_TORQUE_TOLERANCE = 0.02
STATS_PERIOD_S = 600.0
PRIORITY_CVW = 6
PRIORITY_STATUS = 6
PRIORITY_DM1 = 6
NETWORK_SUMMARY_S = 10.0
# 8 MiB asked (the kernel doubles it): ~21,800 queued frames at FRAME_COST_BYTES each, 5.5 s of a
# full 500 kbit/s bus (~4,000 frames/s). Without CAP_NET_ADMIN the kernel caps it at
# net.core.rmem_max (systemd/60-vlsd-rmem.conf raises that).
RECEIVE_BUFFER_BYTES = 8 * 1024 * 1024
FULL_BUS_FRAMES_PER_S = 4000  # 500 kbit/s / ~128 bits per 8-byte extended frame
OTHER_MASS_GROUPS = ("CVW", "VW")  # another node's mass: compared, never taken for ours
# The node counters the network summary reports, with their words.
SUMMARY_COUNTERS = (
    ("contests_won", "contests won"),
    ("contests_lost", "contests lost"),
    ("claims_sent", "claims sent"),
    ("claims_deferred", "contests answered by a claim already due"),
    ("claims_not_sent", "claims refused by the bus"),
    ("claim_retries", "new claims after Cannot Claim"),
    ("requests", "requests"),
    ("nacks_sent", "NACKs"),
    ("tx_queue_full", "answers dropped (queue full)"),
    ("answers_late", "answers dropped (late)"),
    ("tp_rts_aborted", "RTS aborted"),
)
PDU1_READ = (PGN_TP_CM, PGN_TP_DT, PGN_REQUEST, PGN_ADDRESS_CLAIMED)
PDU2_MASK = 0x03FFFF00  # EDP, DP, PF, PS: the PGN of a PDU2 group, any priority and SA
PDU1_MASK = 0x03FF0000  # EDP, DP, PF: a PDU1 group to any destination, any priority and SA


def receive_filters(accel_source: str, codec: Codec | None = None) -> list[dict[str, Any]]:
    """python-can `can_filters` (applied by the kernel on SocketCAN) for the frames we read:
    matched on the PGN bits only, any priority and source address."""
    codec = codec or Codec.default()
    filters = [
        {"can_id": codec.group(n).pgn << 8, "can_mask": PDU2_MASK, "extended": True}
        for n in (*groups_read(accel_source), *OTHER_MASS_GROUPS)
    ]
    filters += [{"can_id": pgn << 8, "can_mask": PDU1_MASK, "extended": True} for pgn in PDU1_READ]
    return filters


def _check_truck_settings(cfg: DaemonConfig, gate: object, model_name: str) -> None:
    """The truck settings the model was trained with must be the configured ones: say which
    key disagrees (the full check of the model against the pipeline follows in Session)."""
    if not isinstance(gate, dict):
        return
    settings = {k: getattr(cfg.truck, k) for k in ("top_gear", "accel_source") if k in gate}
    mismatch = metadata_mismatch(gate, settings)
    if mismatch is not None:
        key, have, trained = mismatch
        raise ConfigError(
            f"config: truck.{key}: expected {trained!r} (the model {model_name} was "
            f"trained with it), but got {have!r}"
        )


def format_published(p: Published) -> str:
    """One `--print` line: key=value pairs, "-" for not available."""

    def kg(value: float | None) -> str:
        return "-" if value is None else f"{value:.0f}"

    t = "-" if p.t_s is None else f"{p.t_s:.2f}"
    return (
        f"t_s={t} state={p.state} mass_kg={kg(p.mass_kg)} spread_kg={kg(p.spread_kg)} "
        f"windows_used={p.windows_used} last_window_mass_kg={kg(p.last_window_mass_kg)}"
    )


@dataclass
class _Stats:
    frames: int = 0
    sent: int = 0
    send_failures: int = 0
    frame_exceptions: int = 0
    states_saved: int = 0
    rx_dropped: int = 0  # frames the kernel dropped: receive queue full
    error_frames: int = 0
    events: Counter[str] = field(default_factory=Counter)


def _restore_offset(session: Session, state: dict[str, Any] | None, path: str | None) -> None:
    """The accelerometer's offset the state file carried (vlsd.statefile) into a session whose
    model reads the grade; one that cannot be an offset estimate is ignored with a warning."""
    carried = None if state is None else state.get("accel_offset")
    if carried is None or session.carried_offset() is None:
        return
    try:
        if not isinstance(carried, dict):
            raise ValueError(f"expected an object, but got {carried!r:.80}")
        session.restore_offset(carried)
    except ValueError as exc:
        log.warning("state file %s: accel_offset ignored: %s", path, exc)
        return
    restored = session.carried_offset() or {}
    log.info(
        "accelerometer offset %+.4f m/s2 over %.0f km from %s",
        restored.get("offset_mps2", math.nan),
        restored.get("distance_m", math.nan) / 1000.0,
        path,
    )


class Daemon:
    """The daemon's loop. `bus` may be given (tests: a python-can `virtual` bus); otherwise it is
    opened from the configuration. `run` returns the exit status."""

    def __init__(
        self,
        config: DaemonConfig,
        *,
        bus: can.BusABC | None = None,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        out: TextIO | None = None,
    ) -> None:
        self.config = config
        self.truck = load_profile(config.truck.profile)
        self._semitrailer = self.truck.combination == "tractor-semitrailer"  # CVW's SPN 1585
        self.bus = bus
        self._own_bus = bus is None
        self.notifier = notifier or Notifier()
        self.clock = clock
        self.out = out
        self.stats = _Stats()
        self.session: Session | None = None
        self.node: Node | None = None
        self.published: Published | None = None
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._saved_mass_kg: float | None = None
        self._saved_at: float = -math.inf
        self._saved_this_run = False
        self._send_failing_since: float | None = None
        self._torque_checked = False
        self._warned = 0  # the pipeline's warnings logged so far
        self._why = ""  # the reasons in words last logged
        self._status_stats: SessionStats | None = None  # at the last status frame
        self._empty_watch: EmptyTripWatch | None = None  # truck.calibrate_when_empty
        self._rejection = REJECTION_NOT_AVAILABLE
        j = config.j1939
        self.diagnostics = Diagnostics(config.truck.accel_source, j.compare_tolerance_pct)
        self.other_mass = OtherMass()
        self.other_diff_pct: float | None = None
        self.bus_health = BusHealth()
        self._codec = Codec.default()
        self._other_pgns = {self._codec.group(n).pgn: n for n in OTHER_MASS_GROUPS}
        self._dm1_stats: SessionStats | None = None  # at the last DM1
        self._dm1_exceptions = 0
        self._summary_counts: dict[str, int] = {}
        self.start_s = clock()
        self.ready_s: float | None = None

    def request_stop(self) -> None:
        """Ask the loop to stop (thread-safe; also what SIGTERM does)."""
        self._stop.set()

    # -- start
    def _load(self) -> Session:
        cfg = self.config
        check_state_file(cfg.state_file)
        held: float | None = None
        state = None
        if cfg.state_file is not None:
            existed = Path(cfg.state_file).exists()
            state = load_state(cfg.state_file)
            self.diagnostics.state_file_fault = existed and state is None  # set aside as .bad
            mass = held_mass_kg(state)
            if mass is not None:
                if mass < cfg.truck.curb_mass_kg:
                    log.warning(
                        "state file %s: mass %.0f kg is below the curb mass %.0f kg; ignored",
                        cfg.state_file,
                        mass,
                        cfg.truck.curb_mass_kg,
                    )
                else:
                    held = mass
                    self._saved_mass_kg = mass
                    log.info(
                        "holding %.0f kg from %s until a new estimate converges",
                        mass,
                        cfg.state_file,
                    )
        path = cfg.model_path()
        model = load_model(str(path))
        # a model that reads the grade gets it (vlsd.pipeline.grade)
        pipeline_config = replace(cfg.pipeline_config(), grade_input=wants_grade(model.metadata))
        check_model_profile(model.metadata, self.truck, f"model {path}")
        _check_truck_settings(cfg, model.metadata.get("gate"), path.name)
        calibration = None
        if cfg.truck.calibration is not None and Path(cfg.truck.calibration).exists():
            calibration = calibration_for(cfg.truck.calibration, path, self.truck)
            log.info("calibration %s: %s", cfg.truck.calibration, calibration.values())
        grade_model = None
        if cfg.grade_model is not None:  # for the windows on grades (Session's grade_model)
            grade_model = models.load_grade_model(cfg.grade_model, self.truck)
        session = Session(
            model,
            pipeline_config,
            cfg.aggregate_config(),
            held,
            calibration,
            self.truck.params,
            grade_model,
        )
        _restore_offset(session, state, cfg.state_file)
        if cfg.truck.calibrate_when_empty and cfg.truck.calibration is not None:
            self._empty_watch = EmptyTripWatch(
                cfg.truck.calibration,
                cfg.truck.curb_mass_kg,
                {"name": path.name, "digest": file_digest(path)},
                self.truck.metadata(),
                cfg.aggregate_config().min_separation_s,
            )
            self._empty_watch.install(session)
        log.info(
            "model %s: %d parameters, %s Hz, %d-sample windows",
            path,
            session.model.parameter_count,
            session.model.metadata.get("sample_rate_hz"),
            session.model.metadata.get("window_len"),
        )
        return session

    def _open_bus(self) -> can.BusABC:
        b = self.config.bus
        filters = receive_filters(self.config.truck.accel_source)
        if self.bus is not None:
            self.bus.set_filters(filters)  # type: ignore[arg-type]
            return self.bus
        bus = open_bus(b.interface, b.channel, b.bitrate, can_filters=filters)
        granted = set_receive_buffer(bus, RECEIVE_BUFFER_BYTES)
        if granted is not None:
            frames = granted // FRAME_COST_BYTES
            short = granted < 2 * RECEIVE_BUFFER_BYTES
            log.info(
                "receive buffer %d bytes: about %d frames, %.1f s of a full 500 kbit/s bus%s",
                granted,
                frames,
                frames / FULL_BUS_FRAMES_PER_S,
                f" (asked for {RECEIVE_BUFFER_BYTES}: raise net.core.rmem_max)" if short else "",
            )
        return bus

    def _make_node(self, published: Published) -> Node:
        j = self.config.j1939
        node = Node(
            NodeConfig(
                name=j.full_name,
                preferred_address=j.source_address,
                max_frames_per_s=j.max_frames_per_s,
                request_interval_s=j.request_interval_s,
            )
        )
        node.add_group(
            PGN_CVW,
            cvw_payload(published.mass_kg, semitrailer=self._semitrailer),
            PRIORITY_CVW,
            self.config.broadcast_period_s,
        )
        node.add_group(
            PGN_VLSD_STATUS,
            self._status_data(published),
            PRIORITY_STATUS,
            self.config.status_period_s,
        )
        no_sources = self._codec.encode("VLSD_SOURCES", {})
        node.add_group(PGN_VLSD_SOURCES, no_sources, PRIORITY_STATUS, self.config.status_period_s)
        nothing_yet = self.diagnostics.update(self.clock(), {}, 0, None, nothing_received=True)
        dm1 = dm1_payload(nothing_yet, amber=self.diagnostics.amber())
        node.add_group(PGN_DM1, dm1, PRIORITY_DM1, DM1_PERIOD_S)
        return node

    # -- the loop
    def run(self) -> int:
        """Start, loop until a stop request or a bus failure, stop. Returns the exit status;
        configuration and model problems raise ConfigError / DataError before READY=1."""
        session = self.session = self._load()
        self.published = session.current()
        node = self.node = self._make_node(self.published)
        bus = self.bus = self._open_bus()
        restore = self._install_signal_handlers()
        try:
            self.ready_s = self.clock()
            self.notifier.ready(self._status_text())
            self.ready.set()
            log.info(
                "ready in %.2f s on %s %s; claiming address %d",
                self.ready_s - self.start_s,
                self.config.bus.interface,
                self.config.bus.channel,
                self.config.j1939.source_address,
            )
            if not self._send(node.start(self.clock())):
                return EX_IOERR
            code = self._loop(bus, session, node)
        finally:
            restore()
            self._shutdown()
        return code

    def _loop(self, bus: can.BusABC, session: Session, node: Node) -> int:
        notifier = self.notifier
        clock = self.clock
        next_stats = clock() + STATS_PERIOD_S
        next_summary = clock() + NETWORK_SUMMARY_S
        self._summary_counts = dict(node.counters)
        last_node_state = node.state
        while not self._stop.is_set():
            now = clock()
            timeout = min(MAX_WAIT_S, max(0.0, node.next_due_s() - now))
            if notifier.watchdog_s is not None:
                timeout = min(timeout, notifier.watchdog_s)
            try:
                msg = bus.recv(timeout)
            except (can.CanError, OSError) as exc:
                log.error("bus receive failed: %s", exc)
                return EX_IOERR
            now = clock()
            # Refresh the periodic groups before the node may send them: on_frame polls too.
            if now >= node.group_due_s(PGN_DM1):
                self._refresh_dm1(now, session, node)
            if now >= node.group_due_s(PGN_VLSD_STATUS):
                self._refresh_status(session, node)
            tx: list[Tx] = []
            if msg is not None:
                self.stats.frames += 1
                tx += self._on_message(msg, now, session, node)
            tx += node.poll(now)
            if tx and not self._send(tx):
                return EX_IOERR
            notifier.watchdog()
            if node.state != last_node_state:
                last_node_state = node.state
                self._on_node_state(now, node)
            if now >= next_summary:
                next_summary = now + NETWORK_SUMMARY_S
                self._network_summary(node)
            if now >= next_stats:
                next_stats = now + STATS_PERIOD_S
                log.info("stats: %s", self._stats_text())
        return 0

    def _on_message(self, msg: can.Message, now: float, session: Session, node: Node) -> list[Tx]:
        tx: list[Tx] = []
        try:
            if msg.is_error_frame:
                self._on_error_frame(msg)
            elif msg.is_extended_id and not msg.is_remote_frame:
                tx = node.on_frame(now, msg.arbitration_id, bytes(msg.data))
                self._other_mass(now, msg, node)
            records = session.feed(msg)
            moved = session.fit_moved()  # the trip fit between windows (lower gears, slow)
            if records and self._empty_watch is not None:
                self._empty_watch.after_windows(session, records)
        except Exception:  # a bug on odd data must not take the sensor down: count it
            self.stats.frame_exceptions += 1
            n = self.stats.frame_exceptions
            if n == 1 or n % 1000 == 0:
                log.exception("frame %r raised (%d so far); frame ignored", msg, n)
            return tx
        for _, p in records:
            self._publish(p, node)
        if moved is not None and not records:  # on the bus; --print keeps a line per window
            self._publish(moved, node, printed=False)
        if records and not self._torque_checked:
            self._check_reference_torque(session.stats())
        return tx

    def _on_error_frame(self, msg: can.Message) -> None:
        self.stats.error_frames += 1
        change = self.bus_health.feed(msg)
        if change is not None:
            log.warning(
                "CAN controller %s (error frame %#x; %d error frames so far)",
                change,
                msg.arbitration_id,
                self.stats.error_frames,
            )

    def _other_mass(self, now: float, msg: can.Message, node: Node) -> None:
        """Another node's CVW or VW: kept for the comparison only."""
        group = self._other_pgns.get((msg.arbitration_id >> 8) & 0x3FFFF)
        sa = msg.arbitration_id & 0xFF
        if group is None or sa == node.address or len(msg.data) < 8:
            return
        values = self._codec.decode_payload(self._codec.group(group), bytes(msg.data))
        if group == "CVW":
            self.other_mass.on_cvw(now, sa, values)
        else:
            self.other_mass.on_vw(now, sa, values)

    def _refresh_dm1(self, now: float, session: Session, node: Node) -> None:
        """Before each DM1: the active codes from the last second's rejections and faults, the
        kernel's drop count, the comparison with another node's mass."""
        stats = session.stats()
        rejections = Counter(stats.rejections)
        frames_before = 0
        if self._dm1_stats is not None:
            rejections -= Counter(self._dm1_stats.rejections)
            frames_before = self._dm1_stats.frames
        self._dm1_stats = stats
        exceptions = self.stats.frame_exceptions - self._dm1_exceptions
        self._dm1_exceptions = self.stats.frame_exceptions
        self._read_drops(now)
        other = self.other_mass.mass_kg(now)
        ours = self.published.mass_kg if self.published is not None else None
        self.other_diff_pct = difference_pct(ours, None if other is None else other[1])
        dtcs = self.diagnostics.update(
            now, rejections, exceptions, self.other_diff_pct, stats.frames == frames_before
        )
        node.set_data(PGN_DM1, dm1_payload(dtcs, amber=self.diagnostics.amber()))

    def _read_drops(self, now: float) -> None:
        total = None if self.bus is None else kernel_drops(self.bus)
        if total is None:
            return  # the socket counts from its opening: that is ours
        if total > self.stats.rx_dropped:
            self.diagnostics.frames_dropped(now)
        self.stats.rx_dropped = total

    def _network_summary(self, node: Node) -> None:
        """One line for the last NETWORK_SUMMARY_S, if contests, floods or drops happened."""
        last = self._summary_counts
        counts = {**node.counters, "rx_dropped": self.stats.rx_dropped}
        self._summary_counts = counts
        words = dict(SUMMARY_COUNTERS, rx_dropped="frames dropped by the kernel")
        changed = [k for k in words if counts[k] != last.get(k, 0)]
        if changed in ([], ["requests"]):
            return  # nothing but answered requests: normal traffic
        parts = [f"{words[k]} {counts[k] - last.get(k, 0)}" for k in changed]
        where = f"SA {node.address} {node.state}" if node.address is not None else node.state
        log.warning("network, last %.0f s: %s; now %s", NETWORK_SUMMARY_S, ", ".join(parts), where)

    def _publish(self, p: Published, node: Node, printed: bool = True) -> None:
        before = self.published
        self.published = p
        node.set_data(PGN_CVW, cvw_payload(p.mass_kg, semitrailer=self._semitrailer))
        node.set_data(PGN_VLSD_STATUS, self._status_data(p))
        if self.out is not None and printed:
            print(format_published(p), file=self.out, flush=True)
        if p.state == "converged" and (before is None or before.state != "converged"):
            log.info(
                "estimate converged: %.0f kg (spread %.0f kg, %d windows)",
                p.mass_kg or 0.0,
                p.spread_kg or 0.0,
                p.windows_used,
            )
        self._maybe_save(p)
        self.notifier.status(self._status_text())

    def _maybe_save(self, p: Published) -> None:
        if p.state != "converged" or p.mass_kg is None or self.config.state_file is None:
            return
        now = self.clock()
        if self._saved_this_run:
            moved = self._saved_mass_kg is None or (
                abs(p.mass_kg - self._saved_mass_kg) >= RESAVE_MIN_CHANGE_KG
            )
            if not moved or now - self._saved_at < RESAVE_INTERVAL_S:
                return
        self._save(p)

    def _save(self, p: Published) -> bool:
        offset = self.session.carried_offset() if self.session is not None else None
        state = state_from_published(p, self.config.model_path().name, offset)
        if state is None or self.config.state_file is None:
            return False
        try:
            save_state(self.config.state_file, state)
        except (VlsdError, ValueError) as exc:  # a full disk must not stop the sensor
            log.error("%s", exc)
            self.diagnostics.state_file_fault = True
            return False
        self.diagnostics.state_file_fault = False
        self._saved_this_run = True
        self._saved_mass_kg = p.mass_kg
        self._saved_at = self.clock()
        self.stats.states_saved += 1
        log.info("state saved to %s: %.0f kg", self.config.state_file, p.mass_kg or 0.0)
        return True

    def _check_reference_torque(self, stats: SessionStats) -> None:
        ec1_seen = stats.reference_torque_source == "EC1"
        if self._torque_checked or not ec1_seen or stats.reference_torque_nm is None:
            return
        ec1 = stats.reference_torque_nm
        self._torque_checked = True
        configured = self.config.truck.reference_torque_nm
        log.info("engine reference torque from EC1: %.0f N*m", ec1)
        if (
            configured is not None
            and abs(ec1 - configured) > REFERENCE_TORQUE_TOLERANCE * configured
        ):
            log.warning(
                "EC1 reference torque %.0f N*m differs from the configured %.0f N*m by more than "
                "%.0f %%; using EC1's",
                ec1,
                configured,
                REFERENCE_TORQUE_TOLERANCE * 100,
            )

    def _refresh_status(self, session: Session, node: Node) -> None:
        """Before each periodic status frame: the main rejection since the last one."""
        stats = session.stats()
        self._rejection = rejection_between(self._status_stats, stats)
        self._status_stats = stats
        self._check_reference_torque(stats)
        if self.published is not None:
            node.set_data(PGN_VLSD_STATUS, self._status_data(self.published))
        node.set_data(PGN_VLSD_SOURCES, sources_payload(stats))
        self._log_inputs(stats, session)

    def _log_inputs(self, stats: SessionStats, session: Session) -> None:
        """Refused inputs (once per kind) and, while nothing is published, why, in words
        (when the first reason changes)."""
        for warning in stats.warnings[self._warned :]:
            log.warning("%s", warning)
        self._warned = len(stats.warnings)
        why = physical_reasons(stats, session.config)
        if why and why[0] != self._why:
            log.info("no estimate yet: %s", "; ".join(why))
        self._why = why[0] if why else ""

    def _status_data(self, p: Published) -> bytes:
        return published_status(p, self._rejection, other_mass_diff_pct=self.other_diff_pct)

    def _send(self, frames: list[Tx]) -> bool:
        """Send frames; False when the bus has refused transmissions for too long."""
        assert self.bus is not None
        for tx in frames:
            msg = can.Message(arbitration_id=tx.can_id, data=tx.data, is_extended_id=True)
            try:
                self.bus.send(msg, timeout=SEND_TIMEOUT_S)
            except (can.CanError, OSError) as exc:
                self.stats.send_failures += 1
                now = self.clock()
                if self.node is not None:
                    self.node.not_sent(now, tx)
                if self._send_failing_since is None:
                    self._send_failing_since = now
                    log.warning("bus send failed: %s", exc)
                elif now - self._send_failing_since > SEND_FAILURE_LIMIT_S:
                    log.error("bus refused every frame for %.0f s: %s", SEND_FAILURE_LIMIT_S, exc)
                    return False
                continue
            self._send_failing_since = None
            self.stats.sent += 1
        return True

    def _on_node_state(self, now: float, node: Node) -> None:
        """Claimed and Cannot Claim are logged as they happen; of the addresses tried in between
        only the first after a summary (a spoofer can make us walk through 120 of them)."""
        if node.state == "claimed":
            log.info("address %d claimed", node.address)
            self.diagnostics.address_regained(now)
        elif node.state == "cannot_claim":
            log.error(
                "no address could be claimed (%d contests lost so far): sent Cannot Claim; "
                "silent until a new attempt",
                node.counters["contests_lost"],
            )
            self.diagnostics.address_lost(now)
        elif node.counters["contests_lost"] == self._summary_counts.get("contests_lost", 0) + 1:
            log.warning("address contest lost; now claiming %s", node.address)
        self.notifier.status(self._status_text())

    # -- text
    def _status_text(self) -> str:
        p = self.published
        node = self.node
        where = ""
        if node is not None and node.state == "cannot_claim":
            where = "; cannot claim an address"
        elif node is not None and node.address is not None:
            where = f"; SA {node.address}"
        if p is None:
            return "starting"
        if p.mass_kg is None:
            return f"{p.state.replace('_', ' ')}, {p.windows_used} windows{where}"
        spread = f" ±{p.spread_kg:.0f} kg" if p.spread_kg is not None else ""
        return f"{p.state} {p.mass_kg:.0f} kg{spread}, {p.windows_used} windows{where}"

    def _stats_text(self) -> str:
        s = self.stats
        parts = [f"frames={s.frames}", f"sent={s.sent}", f"send_failures={s.send_failures}"]
        if s.frame_exceptions:
            parts.append(f"frame_exceptions={s.frame_exceptions}")
        parts += [f"rx_dropped={s.rx_dropped}", f"error_frames={s.error_frames}"]
        if self.session is not None:
            stats = self.session.stats()
            parts.append(f"windows={stats.windows}")
            parts.append(f"windows_used={stats.windows_used}")
            events = stats.events
            parts += [f"{k}={v}" for k, v in sorted(events.items(), key=lambda kv: -kv[1])[:6]]
            tp = stats.transport
            parts += [f"tp.{k}={v}" for k, v in tp.items() if v and k != "bam_started"]
        if self.node is not None:
            parts += [f"node.{k}={v}" for k, v in self.node.counters.items() if v]
        return " ".join(parts)

    # -- stop
    def _install_signal_handlers(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum: int, _frame: FrameType | None) -> None:
            log.info("%s: stopping", signal.Signals(signum).name)
            self.request_stop()

        previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}

        def restore() -> None:
            for s, h in previous.items():
                signal.signal(s, h)

        return restore

    def _shutdown(self) -> None:
        self.notifier.stopping(self._status_text())
        self._read_drops(self.clock())  # the last stats line has the final count
        if self.published is not None and self.published.state == "converged":
            self._save(self.published)
        if self.bus is not None and self._own_bus:
            try:
                self.bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.warning("bus shutdown: %s", exc)
        log.info("stopped; %s", self._stats_text())
        self.notifier.close()


__all__ = ["EX_IOERR", "Daemon", "format_published", "receive_filters"]
