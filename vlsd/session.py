"""One estimation session: frames in, published mass estimates out.

The daemon and `vlsd replay` both feed this object, so a log replays exactly as the truck would
have published it: pipeline (decode, resample, gate, windows) -> model -> aggregator.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from vlsd.aggregate import ON_GRADE, AggregateConfig, Aggregator, Published, mass_bounds
from vlsd.calibration import Calibration
from vlsd.errors import DataError
from vlsd.model import LstmModel, load_model
from vlsd.pipeline import Pipeline, PipelineConfig
from vlsd.pipeline.core import BACKWARD_TOLERANCE_S, FitSample, usable_time
from vlsd.pipeline.reasons import explain_conditions
from vlsd.pipeline.signals import SignalReport
from vlsd.pipeline.windows import Window
from vlsd.tripfit import TripFit
from vlsd.truck import REFERENCE_TRUCK, TruckParams

POWER_CYCLE_GAP_S = 60.0  # no frame this long: the truck was switched off (a power cycle)


class PowerCycles:
    """Frame times in arrival order; `new(t_s)` says whether that frame begins a new power
    cycle: the bus was quiet for POWER_CYCLE_GAP_S or more, or time ran back (the logger
    restarted)."""

    def __init__(self) -> None:
        self.count = 0
        self._last_t_s: float | None = None

    def new(self, t_s: float) -> bool:
        last = self._last_t_s
        cycle = last is not None and (
            t_s - last >= POWER_CYCLE_GAP_S or t_s < last - BACKWARD_TOLERANCE_S
        )
        self._last_t_s = t_s if last is None or cycle else max(last, t_s)
        self.count += cycle
        return cycle


@dataclass(frozen=True)
class WindowEstimate:
    """One pipeline window: the model's estimate and whether the aggregator used it."""

    t_start_s: float
    t_end_s: float
    mass_kg: float
    reason: str | None  # None: used; else the activation rule's reason


def metadata_mismatch(
    metadata: Mapping[str, Any], spec: Mapping[str, Any]
) -> tuple[str, Any, Any] | None:
    """The first key of `spec` whose value the model's metadata does not have, as (key, wanted,
    have), comparing after a JSON round trip (tuples match lists, 10 matches 10.0); None when
    all agree. The one comparison of a model against what runs it."""
    for key, wanted in spec.items():
        wanted_json = json.loads(json.dumps(wanted))
        have = metadata.get(key)
        if have != wanted_json:
            return key, wanted_json, have
    return None


def check_model(model: LstmModel, spec: Mapping[str, Any], name: str = "model") -> None:
    """Refuse (DataError, one line) a model whose metadata disagrees with the pipeline's spec."""
    mismatch = metadata_mismatch(model.metadata, spec)
    if mismatch is not None:
        key, wanted, have = mismatch
        raise DataError(
            f"{name}: expected {key} {json.dumps(wanted)[:160]}, "
            f"but the model has {json.dumps(have)[:160]}"
        )


@dataclass(frozen=True)
class SessionStats:
    """A snapshot of what a session has counted: the daemon's status frames and log lines,
    replay's summary and the tests all read this."""

    messages: int  # every message fed, J1939 or not
    frames: int  # J1939 data frames the pipeline took
    samples_accepted: int  # grid samples the gate passed
    windows: int  # windows the pipeline completed
    windows_used: int  # windows the activation rule let into an estimate (all estimates)
    hop_len: int  # samples between windows: what a refused window would have added
    rejections: Counter[str]  # samples refused, by gate reason (most frequent first)
    activation_rejections: Counter[str]  # windows refused, by activation reason
    events: Counter[str]  # per-frame trouble and events
    transport: Counter[str]  # BAM reassembly counters
    loading_stops: int
    reference_torque_nm: float | None
    reference_torque_source: str  # "EC1", "config" or "none"
    last_t_s: float | None  # the latest frame time
    published: Published
    # every failing condition of the refused samples
    conditions: Counter[str] = field(default_factory=Counter)
    # which source supplies each signal, and who sent what
    signals: dict[str, SignalReport] = field(default_factory=dict)
    reference_torque_sa: int | None = None  # the EC1 sender in use
    gearbox: str | None = None  # the gate's driveline rule in use at the latest frame
    warnings: tuple[str, ...] = ()  # refused inputs, one sentence per kind, in order
    # masses not published: an estimate or a held value outside the publishable bounds
    mass_refused: Counter[str] = field(default_factory=Counter)
    mass_bounds_kg: tuple[float, float] | None = None  # what may be published
    grade_windows: int = 0  # windows used with the grade model's estimate (on grades)

    def to_dict(self) -> dict[str, Any]:
        """The summary as JSON-ready values (replay's summary line is built from it)."""
        out = asdict(self)
        counts = ("rejections", "activation_rejections", "events", "transport", "conditions")
        for key in (*counts, "mass_refused"):
            out[key] = dict(out[key])
        return out


def physical_reasons(stats: SessionStats, config: PipelineConfig) -> list[str]:
    """Why samples were refused, as sentences (empty when an estimate is published): replay's
    summary and the daemon's log say it."""
    if stats.published.mass_kg is not None:
        return []
    refused = sum(stats.rejections.values())
    conditions = Counter(stats.conditions)
    if stats.reference_torque_nm is not None:  # missing only before the first EC1
        del conditions["no_reference_torque"]
    return explain_conditions(conditions, refused, stats.signals, config, stats.gearbox)


def model_mass_bounds(model: LstmModel) -> tuple[float, float] | None:
    """The publishable masses for a model: its trained range within its truck's curb mass,
    +- 10 % (vlsd.aggregate.mass_bounds); None for a model file that does not say."""
    trained = model.metadata.get("mass_range_kg")
    if not (isinstance(trained, (list, tuple)) and len(trained) == 2):
        return None
    curb = (model.metadata.get("truck") or {}).get("curb_mass_kg")
    try:
        return mass_bounds((float(trained[0]), float(trained[1])), curb)
    except (TypeError, ValueError):
        return None


def trained_on_flat_roads(model: LstmModel) -> bool:
    """Whether the model's training runs were all on the flat (vlsd.dataset.CONDITIONS)."""
    dataset = model.metadata.get("dataset")
    conditions = dataset.get("conditions", "flat") if isinstance(dataset, Mapping) else "flat"
    return conditions == "flat"


def paired_config(
    model: LstmModel, grade_model: LstmModel, config: PipelineConfig
) -> PipelineConfig:
    """The pipeline for `model` (trained on flat roads) with `grade_model` (one that reads the
    grade) for its windows on grades: `config` with the grade input, both models checked
    against it (DataError, one line)."""
    if not trained_on_flat_roads(model):
        raise DataError(
            "grade model: expected it paired with a model trained on flat roads, but the model "
            "was trained on roads (it takes grades itself)"
        )
    config = replace(config, grade_input=True)
    check_model(grade_model, config.spec(), "grade model")
    return config


class Session:
    """Feed it messages (`feed`), read it back (`current`, `stats`)."""

    def __init__(
        self,
        model: LstmModel,
        pipeline_config: PipelineConfig | None = None,
        aggregate_config: AggregateConfig | None = None,
        held_mass_kg: float | None = None,
        calibration: Calibration | None = None,
        truck: TruckParams = REFERENCE_TRUCK,
        grade_model: LstmModel | None = None,
    ) -> None:
        config = pipeline_config or PipelineConfig()
        if grade_model is not None:
            config = paired_config(model, grade_model, config)
        # again after from_path: cheap, and Session(model) too
        check_model(model, (replace(config, grade_input=False) if grade_model else config).spec())
        self.model = model
        # a model that reads the grade, for the windows `model` (trained on flat roads) is
        # refused for being on a grade (vlsd.aggregate.ON_GRADE)
        self.grade_model = grade_model
        self._main_width = len(model.metadata["features"])
        self.calibration = calibration  # the truck's correction (vlsd.calibration), if any
        self.config = config
        self._pipeline = Pipeline(config)
        self._fit_rows = self._pipeline.keep_fit_samples()
        self._fit_moved = False  # a second into the trip fit since `fit_moved` last asked
        aggregate = aggregate_config or AggregateConfig()
        if not trained_on_flat_roads(model):  # it knows grades: no window refused for one
            activation = replace(aggregate.activation, max_grade_pct=math.inf)
            aggregate = replace(aggregate, activation=activation)
        if aggregate.mass_bounds_kg is None:
            aggregate = replace(aggregate, mass_bounds_kg=model_mass_bounds(model))
        self._aggregator = Aggregator(aggregate, held_mass_kg)
        self._observe_dt = 1.0 / config.sample_rate_hz
        # the trip fit reads every sample of its own gate, in windows or not
        self._fit = TripFit(
            truck,
            aggregate.fit,
            calibration,
            config.gated_gears,
            self._observe_dt,
            sensed_period_mean=config.accel_from_wheel,  # Signals.accelerations
        )
        self._messages = 0
        self._not_fed: Counter[str] = Counter()  # error frames, 11-bit or remote frames
        self._last_observe_t: float | None = None
        self._power_cycles = PowerCycles()

    @classmethod
    def from_path(
        cls,
        path: str | Path,
        pipeline_config: PipelineConfig | None = None,
        aggregate_config: AggregateConfig | None = None,
        held_mass_kg: float | None = None,
        calibration: Calibration | None = None,
        truck: TruckParams = REFERENCE_TRUCK,
        grade_model: LstmModel | None = None,
    ) -> Session:
        """Load the model file, refusing it if it does not fit the pipeline."""
        config = pipeline_config or PipelineConfig()
        model = load_model(str(path))
        if grade_model is None:  # a pair's models are checked against its own pipeline
            check_model(model, config.spec(), f"model {path}")
        return cls(model, config, aggregate_config, held_mass_kg, calibration, truck, grade_model)

    def feed(self, msg: can.Message) -> list[tuple[WindowEstimate, Published]]:
        """One message; per window the pipeline completed with it (usually none), that window's
        own estimate and the published estimate after it. A power cycle inside a log starts the
        next estimate as a restarted daemon would: the published mass held until it converges."""
        self._messages += 1
        if usable_time(msg.timestamp) and self._power_cycles.new(msg.timestamp):
            self._aggregator.new_estimate()
            self._new_load()
        if msg.is_error_frame:
            self._not_fed["error_frames"] += 1
            return []
        if not msg.is_extended_id or msg.is_remote_frame:
            self._not_fed["not_j1939"] += 1
            return []
        windows = self._pipeline.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
        out = self._estimates(self._fitted(windows))
        if usable_time(msg.timestamp):  # a frame dropped for its time tells nothing of now
            self._observe(msg.timestamp)
        return out

    def _fitted(self, windows: list[Window]) -> list[Window]:
        """The samples for the trip fit since the last frame into it, before the windows the
        same frame completed (their samples are among them); `windows` handed on."""
        rows = self._fit_rows
        if rows:
            self._fit_step(rows[:])
            rows.clear()
        return windows

    def _fit_step(self, rows: list[FitSample]) -> None:
        """Samples into the trip fit; the aggregator told the fit where a second was completed."""
        fit = self._fit
        seconds = fit.seconds
        for t_s, row, gated in rows:
            fit.add_sample(t_s, row, gated)
        if fit.seconds != seconds:
            fitted = fit.estimate()
            self._aggregator.add_fit(fitted, fit.publishable(fitted))
            self._fit_moved = True

    def fit_moved(self) -> Published | None:
        """What is published now if the trip fit took a second since the last call (it does
        between windows too: the daemon broadcasts it then), else None."""
        if not self._fit_moved:
            return None
        self._fit_moved = False
        return self.current()

    def _estimates(self, windows: list[Window]) -> list[tuple[WindowEstimate, Published]]:
        """The windows one message completed, each with the model's mass (the bulk path,
        vlsd.bulk.replay, batches the model's calls here)."""
        grade = self.grade_model
        return [
            self._estimate(
                window,
                self._window_mass(self.model, self.main_inputs(window.x)),
                self._window_mass(grade, window.x)
                if grade is not None and self.on_grade(window)
                else math.nan,
            )
            for window in windows
        ]

    def on_grade(self, window: Window) -> bool:
        """Whether the activation rule refuses this window for its grade alone: the windows a
        grade model's mass is worked out for (the rule reads the window only, so no other
        window can take that mass)."""
        rule = self._aggregator.config.activation
        accepts = rule.accepts(window.x, window.aux, self._observe_dt, window.offset_mps2)
        return accepts == ON_GRADE

    def main_inputs(self, x: np.ndarray) -> np.ndarray:
        """A window's columns that `model` reads (all but the grade, where a grade model is
        paired with it)."""
        return x if x.shape[1] == self._main_width else x[:, : self._main_width]

    def _window_mass(self, model: LstmModel, x: np.ndarray) -> float:
        """A model's mass for one window (calibrated where there is a calibration)."""
        try:
            if self.calibration is None:
                return model.predict_one(x)
            return self.calibration.estimate(model, x)
        except ValueError:  # non-finite features: the aggregator refuses it as invalid
            return float("nan")

    def _estimate(
        self, window: Window, mass_kg: float, grade_mass_kg: float = math.nan
    ) -> tuple[WindowEstimate, Published]:
        """One window and its mass (and the grade model's, where there is one) through the
        aggregator (the trip fit has its samples)."""
        agg = self._aggregator
        used = agg.add_window(
            window.t_end_s,
            mass_kg,
            window.x,
            window.aux,
            self._observe_dt,
            grade_mass_kg,
            window.offset_mps2,
        )
        if used and agg.last_on_grade:
            mass_kg = grade_mass_kg
        reason = None if used else agg.last_reason
        return WindowEstimate(window.t_start_s, window.t_end_s, mass_kg, reason), agg.current()

    def _observe(self, t_s: float) -> None:
        """Loading-stop watch, once per sample period of frame time (cheap per frame)."""
        last = self._last_observe_t
        if last is not None and last <= t_s < last + self._observe_dt:
            return
        self._last_observe_t = t_s
        p = self._pipeline
        agg = self._aggregator
        stops = agg.loading_stops
        agg.observe(t_s, p.latest("speed_mps", t_s), p.latest("parking_brake", t_s))
        if agg.loading_stops != stops:
            self._new_load()

    def _new_load(self) -> None:
        """A loading stop or a power cycle: the load may have changed."""
        self._pipeline.new_load()
        self._fit.new_load()

    def current(self) -> Published:
        return self._aggregator.current()

    def carried_offset(self) -> dict[str, float] | None:
        """The accelerometer's offset estimate to carry into the next trip (the daemon's state
        file), where the grade is an input (vlsd.pipeline.grade.AccelOffset.carried)."""
        offset = self._pipeline.accel_offset
        return None if offset is None else offset.carried()

    def restore_offset(self, carried: dict[str, float]) -> None:
        """Start from an earlier trip's offset estimate (ValueError, one line, if it cannot be
        one); nothing where the grade is not an input."""
        offset = self._pipeline.accel_offset
        if offset is not None:
            offset.restore(carried)

    def latest(self, name: str, t_s: float) -> float | None:
        """A tracked signal's held value if fresh at `t_s` (e.g. `speed_mps`, `current_gear`)."""
        return self._pipeline.latest(name, t_s)

    def stats(self) -> SessionStats:
        p = self._pipeline.stats()
        agg = self._aggregator
        counts: dict[str, Any] = {f.name: getattr(p, f.name) for f in fields(p)}
        cycles = Counter(power_cycles=self._power_cycles.count)
        counts["events"] = Counter(dict(sorted((p.events + self._not_fed + cycles).items())))
        by_count = sorted(agg.rejections.items(), key=lambda kv: (-kv[1], kv[0]))
        return SessionStats(
            messages=self._messages,
            windows_used=agg.windows_used_total,
            hop_len=self.config.hop_len,
            activation_rejections=Counter(dict(by_count)),
            loading_stops=agg.loading_stops,
            published=agg.current(),
            mass_refused=Counter(agg.refused),
            grade_windows=agg.grade_windows,
            mass_bounds_kg=agg.config.mass_bounds_kg,
            **counts,
        )


__all__ = [
    "Session",
    "SessionStats",
    "WindowEstimate",
    "check_model",
    "metadata_mismatch",
    "model_mass_bounds",
    "physical_reasons",
]
