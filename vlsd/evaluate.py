"""The paper's test protocol: networks N1-N4 (and the RLS baseline) on the tailored WLTC class 2.

21 test masses (curb + 0, 200, ..., 4,000 kg) drive the whole tailored cycle in the simulator; the
CAN traffic goes through the pipeline; the six 10-s windows T1-T6 of the top-gear segment are cut
exactly at the paper's times. For each network the maximum |error| (%) in each window over the
masses of its own range is reported (the paper's Figures 8-11). T4-T6 include braking and speeds
below 60 km/h that the daemon's gate rejects; like the paper, the evaluation still judges them, and
says which windows the gate would have refused.

Roads and weather (issue 9). The same protocol runs under `Condition`s: the tailored WLTC on the
flat road in still air (the paper's setting, the top-level `table`), on rolling hills, on
constant grades and in head or tail wind. Each condition's hills (phase and wavelength) and gusts
are drawn from the evaluation seed offset by `ROAD_SEED_OFFSET`, so they are never those of a
training run. Per condition: the T1-T6 table, and the *published* estimate as the daemon makes it
(`Session`: the daemon's pipeline and gate, the model, the aggregation) over the whole cycle:
when its first value came and its worst error at every moment after that. An `Estimator` may
pair a flat-road model with a grade model (`vlsd evaluate --grade-model`), and may start from
the accelerometer's offset of a previous trip of the same truck (`--carried-offset`), as the
daemon's state file carries it.
"""

from __future__ import annotations

import json
import math
import os
import random
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vlsd.aggregate import PUBLISHED_FROM, AggregateConfig
from vlsd.dataset import road_and_wind_spec
from vlsd.model.runtime import LstmModel
from vlsd.pipeline import FEATURES, Pipeline, PipelineConfig
from vlsd.pipeline.config import wants_grade
from vlsd.progress import Progress
from vlsd.rls import RlsMassEstimator, RlsMassGradeEstimator
from vlsd.session import Session, trained_on_flat_roads
from vlsd.sim.cycle import TEST_WINDOWS
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun
from vlsd.truck import REFERENCE_TRUCK, TruckParams

if TYPE_CHECKING:
    from vlsd.truck.profile import TruckProfile

# The class-2 truck's; another truck's are its profile's `test_masses()` (`vlsd evaluate --truck`)
TEST_MASSES = tuple(REFERENCE_TRUCK.curb_mass_kg + 200.0 * k for k in range(21))
FLAGGED = ("braking", "speed_low", "speed_high")
# a window a model cannot read: its grade input not known yet, or refused (vlsd.pipeline.grade)
NOT_FINITE = "an input not known (the grade: the accelerometer's offset)"
# The conditions, in its order; `vlsd evaluate --conditions` defaults to all of them.
CONDITIONS = ("flat", "hills1.5", "hills3", "grade+2", "grade-2", "head5", "tail5")
ACCEL_KEY = "accelerometer"  # key of the pipeline whose acceleration is VDC2's accelerometer
ROAD_SEED_OFFSET = 7_000_001  # evaluation roads and winds: never a training run's seed
HILL_WAVELENGTHS_M = (500.0, 1500.0)  # each test cycle's hills: a wavelength drawn in this range
# The trip before each test cycle, for the accelerometer's offset a daemon's state file carries
# into it (`Estimator.carried_offset`): the same truck's sensor, another seed, a road of rolling
# hills of +-1.5 % drawn afresh.
PREVIOUS_TRIP_SEED_OFFSET = 9_000_011
PREVIOUS_TRIP_CONDITION = "hills1.5"
_CONDITION = re.compile(r"^(flat|hills|grade|head|tail|gusts)([-+]?\d+(?:\.\d+)?)?$")


@dataclass
class TestWindow:
    mass_kg: float
    name: str  # T1..T6
    x: np.ndarray | None  # None: the window never formed (the reason says why)
    flags: tuple[str, ...]  # gate reasons the daemon would have refused it for
    reason: str


@dataclass(frozen=True)
class Condition:
    """A road and a wind for the test cycle, by name: `flat`, `hillsA` (rolling hills of
    amplitude A %), `gradeG` (constant G %, signed), `headV` / `tailV` (constant wind, m/s) or
    `gustsV` (head wind V m/s, signed, with 1.5 m/s gusts)."""

    name: str

    def __post_init__(self) -> None:
        m = _CONDITION.match(self.name)
        if not m or (m[1] == "flat") == (m[2] is not None):
            raise ValueError(
                "Expected a condition flat, hillsA, gradeG, headV, tailV or gustsV "
                f"(e.g. {', '.join(CONDITIONS)}), but got {self.name!r}."
            )

    def specs(self, seed: int) -> tuple[str, str]:
        """(road, wind) specs (`vlsd.sim.road`, `vlsd.sim.wind`) of one test cycle."""
        m = _CONDITION.match(self.name)
        assert m is not None
        kind, value = m[1], float(m[2] or 0.0)
        if kind == "hills":
            wavelength = random.Random(f"hills:{seed}").uniform(*HILL_WAVELENGTHS_M)
            return f"hills:{value:g}:{wavelength:.0f}", "calm"
        if kind == "grade":
            return f"grade:{value:g}", "calm"
        if kind in ("head", "tail"):
            return "flat", f"{kind}:{value:g}"
        if kind == "gusts":
            return "flat", f"gusts:{value:g}:1.5"
        return "flat", "calm"


@dataclass(frozen=True)
class Estimator:
    """What a published estimate comes from: `model`; `grade_model`, a model that reads the
    grade, for the windows `model` is refused on grades (Session's `grade_model`); with
    `carried_offset`, the accelerometer's offset from a previous trip of the same truck, as the
    daemon's state file carries it (a model that does not read the grade ignores it);
    `aggregate`: the daemon's aggregation settings it publishes under (None: the defaults), each
    publishing rule of PUBLISHED_FROM in turn in place of its `published_from`."""

    model: LstmModel
    grade_model: LstmModel | None = None
    carried_offset: bool = False
    aggregate: AggregateConfig | None = None

    def aggregate_for(self, mode: str) -> AggregateConfig:
        """Its aggregation settings under the publishing rule `mode`."""
        return replace(self.aggregate or AggregateConfig(), published_from=mode)

    def carries(self) -> bool:
        """Whether it starts the cycle from a previous trip's offset."""
        return self.carried_offset and (
            self.grade_model is not None or wants_grade(self.model.metadata)
        )


@dataclass
class PublishedRun:
    """The published estimate of one test cycle (one model, one mass), as the daemon makes it."""

    mass_kg: float
    first_s: float | None  # cycle time of the first published value (None: never)
    first_gated_s: float | None  # seconds of gated driving by then
    worst_pct: float | None  # worst |error| % of every published value after the first
    final_kg: float | None


@dataclass
class CycleResult:
    """One test cycle: its T1-T6 windows per pipeline setting, its published runs per model."""

    mass_kg: float
    windows: dict[str, list[TestWindow]] = field(default_factory=dict)
    published: dict[str, PublishedRun] = field(default_factory=dict)


def _window_pipeline(config: PipelineConfig) -> Pipeline:
    """The evaluation's pipeline: a window at every sample, the paper's T4-T6 only flagged."""
    settings = {**config.to_dict(), "hop_s": 1.0 / config.sample_rate_hz, "flag_only": FLAGGED}
    return Pipeline(PipelineConfig(**settings))


def condition_cycle(
    mass_kg: float,
    configs: Mapping[str, PipelineConfig],
    seed: int = 0,
    condition: Condition = Condition("flat"),
    published: Mapping[str, Estimator] | None = None,
    truck: TruckProfile | None = None,
) -> CycleResult:
    """One simulated test cycle under `condition`: the T1-T6 windows cut by a pipeline of each
    of `configs`, and the published estimate of each of `published` through a `Session`; the
    truck of profile `truck` (default: the class-2 reference truck)."""
    road_seed = seed + ROAD_SEED_OFFSET
    road, wind = condition.specs(road_seed)
    kw = {}
    if truck is not None:
        kw = {"params": truck.params, "sensors": SensorConfig(gearbox=truck.gearbox)}
    spec = road_and_wind_spec(mass_kg, seed, road, wind, road_seed, **kw)
    run = CycleRun(spec)
    pipelines = {key: _window_pipeline(cfg) for key, cfg in configs.items()}
    rate = {key: cfg.sample_rate_hz for key, cfg in configs.items()}
    wanted = {key: {round(w.start_s * rate[key]): w.name for w in TEST_WINDOWS} for key in configs}
    found: dict[str, dict[str, TestWindow]] = {key: {} for key in configs}
    published = published or {}
    carried = None
    carrying = [e for e in published.values() if e.carries()]
    if carrying:
        config = replace(PipelineConfig.for_model(carrying[0].model.metadata), grade_input=True)
        carried = previous_trip_offset(mass_kg, seed, run.ecus.accel_bias, kw, config)
    sessions = {}
    for name, e in published.items():
        for mode in PUBLISHED_FROM:
            session = Session(
                e.model,
                PipelineConfig.for_model(e.model.metadata),
                e.aggregate_for(mode),
                truck=truck.params if truck is not None else REFERENCE_TRUCK,
                grade_model=e.grade_model,
            )
            if carried is not None and e.carries():
                session.restore_offset(carried)
            sessions[published_name(name, mode)] = session
    watch = PublishedWatch(mass_kg, sessions, spec.start_s)
    for t_s, can_id, data in run.frames():
        for key, pipeline in pipelines.items():
            for w in pipeline.feed(t_s, can_id, data):
                k = round((w.t_start_s - spec.start_s) * rate[key])
                if k in wanted[key]:
                    name = wanted[key][k]
                    flags = tuple(sorted(w.flags))
                    found[key][name] = (
                        TestWindow(mass_kg, name, w.x, flags, "")
                        if np.isfinite(w.x).all()
                        else TestWindow(mass_kg, name, None, flags, NOT_FINITE)
                    )
        if not sessions:
            continue
        watch.feed(to_message((t_s, can_id, data)))
    result = CycleResult(mass_kg, published=watch.runs)
    for key in configs:
        result.windows[key] = [
            found[key].get(tw.name)
            or TestWindow(mass_kg, tw.name, None, (), "gate closed inside the window")
            for tw in TEST_WINDOWS
        ]
    return result


def previous_trip_offset(
    mass_kg: float,
    seed: int,
    accel_bias_mps2: float,
    kw: Mapping[str, Any],
    config: PipelineConfig,
) -> dict[str, float]:
    """The accelerometer's offset estimate (vlsd.pipeline.grade.AccelOffset.carried) of a
    pipeline of `config` (with the grade input) after the tailored WLTC driven once before a
    test cycle by the same truck: its sensor's offset `accel_bias_mps2`, another seed
    (PREVIOUS_TRIP_SEED_OFFSET) and a road of PREVIOUS_TRIP_CONDITION; `kw`: the truck's
    parameters and sensors, as the test cycle's."""
    trip_seed = seed + PREVIOUS_TRIP_SEED_OFFSET
    road, wind = Condition(PREVIOUS_TRIP_CONDITION).specs(trip_seed)
    run = CycleRun(road_and_wind_spec(mass_kg, trip_seed, road, wind, trip_seed, **kw))
    run.ecus.accel_bias = accel_bias_mps2
    pipeline = Pipeline(config)
    for t_s, can_id, data in run.frames():
        pipeline.feed(t_s, can_id, data)
    offset = pipeline.accel_offset
    assert offset is not None  # grade_input
    return offset.carried()


def published_name(model: str, mode: str) -> str:
    """The name of a model's published estimate under one publishing rule (vlsd.aggregate):
    the model's own for the default rule, "N4 network" and the like for the others."""
    return model if mode == AggregateConfig().published_from else f"{model} {mode}"


class PublishedWatch:
    """Sessions fed one cycle's messages, what each publishes folded into its `PublishedRun`:
    read after each window and once a second of frame time (the trip fit moves between
    windows too, and the daemon broadcasts once a second)."""

    def __init__(self, mass_kg: float, sessions: Mapping[str, Session], start_s: float) -> None:
        self.sessions = sessions
        self.runs = {name: PublishedRun(mass_kg, None, None, None, None) for name in sessions}
        self.start_s = start_s
        self._look_s = -math.inf

    def feed(self, msg: Any) -> None:
        t_s = msg.timestamp
        look = t_s >= self._look_s
        if look:
            self._look_s = math.floor(t_s) + 1.0
        t_rel = t_s - self.start_s
        for name, session in self.sessions.items():
            run = self.runs[name]
            for _estimate, pub in session.feed(msg):
                note_published(run, session, pub.mass_kg, t_rel)
            if look:
                note_published(run, session, session.current().mass_kg, t_rel)


def note_published(run: PublishedRun, session: Session, mass_kg: float | None, t_s: float) -> None:
    """Fold one published value (None: nothing yet) into a cycle's `PublishedRun`."""
    if mass_kg is None:
        return
    if run.first_s is None:
        run.first_s = round(t_s, 1)
        run.first_gated_s = round(
            session.stats().samples_accepted / session.config.sample_rate_hz, 1
        )
    err = abs(100.0 * (mass_kg - run.mass_kg) / run.mass_kg)
    run.worst_pct = round(max(run.worst_pct or 0.0, err), 2)
    run.final_kg = round(mass_kg, 1)


def cycle_windows(mass_kg: float, config: PipelineConfig, seed: int = 0) -> list[TestWindow]:
    """The T1-T6 windows of one simulated test cycle (flat road), cut from the pipeline's
    windows."""
    return condition_cycle(mass_kg, {"": config}, seed).windows[""]


def _job(args: tuple[float, dict[str, Any], int]) -> list[TestWindow]:
    mass, cfg, seed = args
    return cycle_windows(mass, PipelineConfig(**cfg), seed)


def _condition_job(
    args: tuple[
        float, dict[str, dict[str, Any]], int, str, dict[str, Estimator], TruckProfile | None
    ],
) -> CycleResult:
    mass, cfgs, seed, condition, models, truck = args
    configs = {key: PipelineConfig(**c) for key, c in cfgs.items()}
    return condition_cycle(mass, configs, seed, Condition(condition), models, truck)


def test_set(
    config: PipelineConfig,
    masses: Sequence[float] = TEST_MASSES,
    seed: int = 0,
    workers: int | None = None,
    progress: bool | None = None,
) -> list[TestWindow]:
    jobs = [(m, config.to_dict(), seed * 1000 + k) for k, m in enumerate(masses)]
    return [w for ws in _pool(_job, jobs, workers, "test cycles", progress) for w in ws]


def condition_set(
    configs: Mapping[str, PipelineConfig],
    condition: Condition,
    masses: Sequence[float] = TEST_MASSES,
    seed: int = 0,
    published: Mapping[str, Estimator] | None = None,
    workers: int | None = None,
    progress: bool | None = None,
    truck: TruckProfile | None = None,
) -> list[CycleResult]:
    """`condition_cycle` at every mass (seed `seed * 1000 + k` for the k-th, as `test_set`);
    each estimator of `published` only at the masses of its model's range."""
    cfgs = {key: c.to_dict() for key, c in configs.items()}
    jobs = []
    for k, m in enumerate(masses):
        mine = {n: e for n, e in (published or {}).items() if _in_range(m, e.model)}
        jobs.append((m, cfgs, seed * 1000 + k, condition.name, mine, truck))
    label = f"test cycles, {condition.name}"
    return list(_pool(_condition_job, jobs, workers, label, progress))


def _in_range(mass_kg: float, model: LstmModel) -> bool:
    lo, hi = mass_range(model)
    return lo - 1 <= mass_kg <= hi + 1


def _pool(fn: Any, jobs: list[Any], workers: int | None, label: str, progress: bool | None) -> Any:
    out = []
    workers = workers or min(os.cpu_count() or 1, len(jobs))
    with Progress(len(jobs), label, enabled=progress) as bar:
        if workers > 1:
            with get_context("fork").Pool(workers) as pool:
                for r in pool.imap(fn, jobs):
                    out.append(r)
                    bar.update()
        else:
            for job in jobs:
                out.append(fn(job))
                bar.update()
    return out


def mass_range(model: LstmModel) -> tuple[float, float]:
    lo, hi = model.metadata["mass_range_kg"]
    return float(lo), float(hi)


def score(
    estimates: Mapping[str, Mapping[tuple[float, str], float]],
    windows: Sequence[TestWindow],
    ranges: Mapping[str, tuple[float, float]],
) -> dict[str, Any]:
    """Max |error| % per estimator and window over the masses of the estimator's range."""
    table: dict[str, Any] = {}
    for name, est in estimates.items():
        lo, hi = ranges[name]
        row: dict[str, Any] = {}
        for tw in TEST_WINDOWS:
            errs = []
            refused = 0
            missing = 0
            for w in windows:
                if w.name != tw.name or not lo - 1 <= w.mass_kg <= hi + 1:
                    continue
                if w.x is None:
                    missing += 1
                    continue
                refused += bool(w.flags)
                e = est[(w.mass_kg, w.name)]
                errs.append(100.0 * (e - w.mass_kg) / w.mass_kg)
            row[tw.name] = {
                "max_abs_error_pct": round(max(map(abs, errs)), 2) if errs else None,
                "mean_error_pct": round(float(np.mean(errs)), 2) if errs else None,
                "masses": len(errs),
                "missing": missing,
                "gate_would_refuse": refused,
            }
        table[name] = row
    return table


def evaluate(
    models: Mapping[str, LstmModel],
    windows: Sequence[TestWindow],
    rls: RlsMassEstimator | None = None,
    accel_windows: Sequence[TestWindow] | None = None,
) -> dict[str, Any]:
    """The T1-T6 table of `models` on `windows`; with `rls`, per model's range also the RLS
    baselines: mass only (`RLS@`), mass and grade (`RLS+grade@`) and, given `accel_windows`
    (the same cycles through a pipeline whose acceleration is the accelerometer), mass with the
    grade the accelerometer measures (`RLS+accel grade@`)."""
    present = [w for w in windows if w.x is not None]
    estimates: dict[str, dict[tuple[float, str], float]] = {}
    ranges: dict[str, tuple[float, float]] = {}
    for name, model in models.items():
        xs = [w.x for w in present if w.x is not None]
        pred: list[float] = model.predict(np.stack(xs)).tolist() if xs else []
        estimates[name] = {
            (w.mass_kg, w.name): float(p) for w, p in zip(present, pred, strict=True)
        }
        ranges[name] = mass_range(model)
    if rls is not None:
        for name, model in models.items():
            key = f"RLS@{name}"
            lo, hi = ranges[name]
            m0 = (lo + hi) / 2
            # the method's model of the driveline in each window's gear (the gated gears')
            gears = PipelineConfig.for_model(model.metadata).gated_gears
            estimates[key], estimates[f"RLS+grade@{name}"] = {}, {}
            for gear, ws in _by_gear(present, rls.params, gears).items():
                r = RlsMassEstimator(rls.params, initial_mass_kg=m0, gear=gear)
                estimates[key].update({(w.mass_kg, w.name): r.estimate_window(w.x) for w in ws})  # type: ignore[arg-type]
                grade = RlsMassGradeEstimator(rls.params, initial_mass_kg=m0, gear=gear)
                estimates[f"RLS+grade@{name}"].update(_rls_estimates(grade, ws))
            ranges[key] = ranges[f"RLS+grade@{name}"] = (lo, hi)
            if accel_windows is not None:
                accel_present = [w for w in accel_windows if w.x is not None]
                measured_key = f"RLS+accel grade@{name}"
                estimates[measured_key] = {}
                for gear, ws in _by_gear(accel_present, rls.params, gears).items():
                    measured = RlsMassGradeEstimator(
                        rls.params, initial_mass_kg=m0, grade_from="accelerometer", gear=gear
                    )
                    estimates[measured_key].update(_rls_estimates(measured, ws))
                ranges[measured_key] = (lo, hi)
    if accel_windows is not None:
        windows = _common(windows, accel_windows)
    table = score(estimates, windows, ranges)
    flags = {
        f"{w.mass_kg:.0f}/{w.name}": list(w.flags) or w.reason
        for w in windows
        if w.flags or w.reason
    }
    return {"table": table, "estimates": _per_mass(estimates), "gate": flags}


def _by_gear(
    windows: Sequence[TestWindow], params: TruckParams, gears: tuple[int, ...]
) -> dict[int, list[TestWindow]]:
    """The windows by the gear each was driven in, of `gears`: the one its mean engine speed
    over wheel speed gives (one group, in order, where one gear is gated)."""
    speed, rpm = FEATURES.index("speed_mps"), FEATURES.index("engine_speed_rpm")
    out: dict[int, list[TestWindow]] = {}
    for w in windows:
        assert w.x is not None
        gear = params.nearest_gear(float(w.x[:, speed].mean()), float(w.x[:, rpm].mean()), gears)
        out.setdefault(gear, []).append(w)
    return out


def _rls_estimates(
    rls: RlsMassGradeEstimator, windows: Sequence[TestWindow]
) -> dict[tuple[float, str], float]:
    if not windows:
        return {}
    est = rls.estimate_windows(np.stack([w.x for w in windows if w.x is not None]))
    return {(w.mass_kg, w.name): float(e) for w, e in zip(windows, est, strict=True)}


def _common(windows: Sequence[TestWindow], others: Sequence[TestWindow]) -> list[TestWindow]:
    """`windows`, missing (x None) where `others` lacks the same mass and window, so every
    estimator is scored on the windows that all of them have."""
    have = {(w.mass_kg, w.name) for w in others if w.x is not None}
    return [
        w
        if (w.mass_kg, w.name) in have or w.x is None
        else TestWindow(w.mass_kg, w.name, None, w.flags, "no accelerometer window")
        for w in windows
    ]


def published_summary(cycles: Sequence[CycleResult], models: Mapping[str, Any]) -> dict[str, Any]:
    """Per model, over the masses of its range: the worst published error after the first value,
    how many cycles never published, and the latest first estimate (cycle time and gated s)."""
    out: dict[str, Any] = {}
    names = [published_name(model, mode) for model in models for mode in PUBLISHED_FROM]
    for name in names:
        runs = [c.published[name] for c in cycles if name in c.published]
        done = [r for r in runs if r.first_s is not None]
        out[name] = {
            "masses": len(runs),
            "never": len(runs) - len(done),
            "worst_pct": max((r.worst_pct or 0.0 for r in done), default=None),
            "latest_first_s": max((r.first_s or 0.0 for r in done), default=None),
            "latest_first_gated_s": max((r.first_gated_s or 0.0 for r in done), default=None),
            "runs": {
                f"{r.mass_kg:.0f}": {
                    "first_s": r.first_s,
                    "first_gated_s": r.first_gated_s,
                    "worst_pct": r.worst_pct,
                    "final_kg": r.final_kg,
                }
                for r in runs
            },
        }
    return out


def evaluate_conditions(
    models: Mapping[str, LstmModel],
    conditions: Sequence[Condition] | None = None,
    masses: Sequence[float] = TEST_MASSES,
    seed: int = 0,
    rls: bool = True,
    workers: int | None = None,
    progress: bool | None = None,
    published: Sequence[str] | None = None,
    truck: TruckProfile | None = None,
    grade_model: tuple[str, LstmModel] | None = None,
    carried_offset: bool = False,
    aggregate: AggregateConfig | None = None,
) -> dict[str, Any]:
    """The protocol under each condition: T1-T6 tables of the models (grouped by the pipeline
    each was trained behind) and, with `rls`, of the RLS baselines, and the published estimate
    of the models named in `published` (default: all); with `grade_model` (its name and
    model), also that of each of them trained on flat roads paired with it ("N4+N4g": the
    grade model for the windows on grades); with `carried_offset`, every estimator that reads
    the grade starts from a previous trip's offset; `aggregate`: the aggregation settings they
    publish under (None: the defaults; `Estimator`). The top-level `table`,
    `estimates` and `gate` are the flat road's (or the first condition's), as before conditions
    existed; `conditions` holds them all. `truck`: the profile simulated (default: the class-2
    truck)."""
    conditions = [Condition(c) for c in CONDITIONS] if conditions is None else conditions
    if not conditions:
        raise ValueError("Expected at least one condition, but got none.")
    by_config: dict[str, list[str]] = {}
    configs: dict[str, PipelineConfig] = {}
    for name, m in models.items():
        cfg = PipelineConfig.for_model(m.metadata)
        key = repr(cfg.spec())
        by_config.setdefault(key, []).append(name)
        configs[key] = cfg
    if rls:
        first = next(iter(configs.values()))
        settings = {**first.to_dict(), "accel_source": "vdc2", "grade_input": False}
        configs[ACCEL_KEY] = PipelineConfig(**settings)
    per_condition: dict[str, Any] = {}
    publishing = {
        n: Estimator(models[n], carried_offset=carried_offset, aggregate=aggregate)
        for n in (models if published is None else published)
    }
    if grade_model is not None:
        grade_name, grade = grade_model
        for n, e in list(publishing.items()):
            if trained_on_flat_roads(e.model):
                publishing[f"{n}+{grade_name}"] = replace(e, grade_model=grade)
    for cond in conditions:
        cycles = condition_set(configs, cond, masses, seed, publishing, workers, progress, truck)
        part_all: dict[str, dict[str, Any]] = {"table": {}, "estimates": {}, "gate": {}}
        for key, names in by_config.items():
            part = evaluate(
                {n: models[n] for n in names},
                [w for c in cycles for w in c.windows[key]],
                RlsMassEstimator(truck.params if truck else REFERENCE_TRUCK) if rls else None,
                [w for c in cycles for w in c.windows[ACCEL_KEY]] if rls else None,
            )
            for k in part_all:
                part_all[k].update(part[k])
        road, wind = cond.specs(seed * 1000 + ROAD_SEED_OFFSET)
        per_condition[cond.name] = {
            "road": road if not road.startswith("hills") else _hills_text(road),
            "wind": wind,
            **part_all,
            "published": published_summary(cycles, publishing),
        }
    top = per_condition.get("flat") or next(iter(per_condition.values()))
    return {
        "table": top["table"],
        "estimates": top["estimates"],
        "gate": top["gate"],
        "conditions": per_condition,
        "aggregation_changed": aggregation_changes(aggregate),
    }


def aggregation_changes(aggregate: AggregateConfig | None) -> dict[str, Any]:
    """The aggregation settings that differ from the defaults, by their dotted key in the
    daemon's `aggregation` section (`fit.carry_sigmas`); the publishing rule is left out (every
    rule is evaluated)."""

    def leaves(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in d.items():
            if isinstance(value, Mapping):
                out.update(leaves(value, f"{prefix}{key}."))
            else:
                out[prefix + key] = list(value) if isinstance(value, tuple) else value
        return out

    given = leaves(asdict(aggregate or AggregateConfig()))
    default = leaves(asdict(AggregateConfig()))
    return {k: v for k, v in given.items() if v != default[k] and k != "published_from"}


def _hills_text(road: str) -> str:
    amplitude = road.split(":")[1]
    lo, hi = HILL_WAVELENGTHS_M
    return f"hills:{amplitude}:L, L drawn in {lo:g}-{hi:g} m per cycle"


def _per_mass(estimates: Mapping[str, Mapping[tuple[float, str], float]]) -> dict[str, Any]:
    return {
        name: {f"{m:.0f}/{t}": round(v, 1) for (m, t), v in sorted(est.items())}
        for name, est in estimates.items()
    }


def markdown(result: Mapping[str, Any]) -> str:
    lines = _table_markdown(result["table"])
    lines.append("")
    lines.append(
        "Max |error| % over the test masses of each estimator's range; * the daemon's gate refuses "
        "that window for some masses (braking or below 60 km/h)."
    )
    conditions = result.get("conditions") or {}
    if not conditions:
        return "\n".join(lines)
    names = list(conditions)
    models = list(next(iter(conditions.values()))["published"])
    intro = (
        "Published estimate (the daemon's session: gate, model, aggregation), worst |error| % at "
        "every moment after its first value over the masses of the model's range, and (in "
        "brackets) the latest first estimate in seconds of gated driving"
    )
    changed = result.get("aggregation_changed") or {}
    if changed:
        intro += "; aggregation not the defaults: " + ", ".join(
            f"{k} {v}" for k, v in changed.items()
        )
    lines += ["", intro + ":", "", *_table_head("published", names)]
    for model in models:
        cells = []
        for c in names:
            pub = conditions[c]["published"][model]
            cell = "–"
            if pub["worst_pct"] is not None:
                cell = f"{pub['worst_pct']:.2f} ({pub['latest_first_gated_s']:.0f} s)"
            if pub["never"]:
                cell += f", none at {pub['never']} of {pub['masses']}"
            cells.append(cell)
        lines.append(f"| {model} (published) | " + " | ".join(cells) + " |")
    if len(names) < 2:
        return "\n".join(lines)
    estimators = list(conditions[names[0]]["table"])
    lines += ["", "Worst |error| % of the acceleration windows T1-T3, per condition:", ""]
    lines += _table_head("T1-T3", names)
    for est in estimators:
        cells = []
        for c in names:
            worst = _t13_worst(conditions[c]["table"].get(est, {}))
            cells.append("–" if worst is None else f"{worst:.2f}")
        lines.append(f"| {est} (T1-T3) | " + " | ".join(cells) + " |")
    for c in names:
        cond = conditions[c]
        lines += ["", f"### {c}: road {cond['road']}, wind {cond['wind']}", ""]
        lines += _table_markdown(cond["table"])
    return "\n".join(lines)


def _table_markdown(table: Mapping[str, Any]) -> list[str]:
    names = [tw.name for tw in TEST_WINDOWS]
    lines = _table_head("estimator", names)
    for est, row in table.items():
        cells = []
        for n in names:
            c = row[n]
            v = c["max_abs_error_pct"]
            cell = "–" if v is None else f"{v:.2f}"
            if c["gate_would_refuse"]:
                cell += "*"
            cells.append(cell)
        lines.append(f"| {est} | " + " | ".join(cells) + " |")
    return lines


def _t13_worst(row: Mapping[str, Any]) -> float | None:
    """An estimator's worst error over the acceleration windows T1-T3 (None: one is unscored)."""
    worst = [row[t]["max_abs_error_pct"] for t in ("T1", "T2", "T3") if t in row]
    return None if not worst or None in worst else max(worst)


def _table_head(corner: str, columns: Sequence[str]) -> list[str]:
    """A markdown table's header line and its separator."""
    return [f"| {corner} | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]


def plot(result: Mapping[str, Any], path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [tw.name for tw in TEST_WINDOWS]
    table = result["table"]
    lstm = [k for k in table if not k.startswith("RLS")]
    fig, axes = plt.subplots(1, len(lstm), figsize=(4 * len(lstm), 3.6), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], lstm, strict=True):
        vals = [table[name][n]["max_abs_error_pct"] or 0.0 for n in names]
        ax.bar(names, vals, color=[f"C{i}" for i in range(len(names))])
        rls = table.get(f"RLS@{name}")
        if rls:
            ax.plot(names, [rls[n]["max_abs_error_pct"] or np.nan for n in names], "k_",
                    markersize=18, label="RLS")  # fmt: skip
            ax.legend(loc="upper left")
        ax.axhline(5.0, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{name}: max |error| on the tailored WLTC")
        ax.set_ylabel("%")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_conditions(result: Mapping[str, Any], path: str | Path) -> None:
    """Per LSTM model: the worst T1-T3 error and the worst published error on each condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = result["conditions"]
    names = list(conditions)
    first = conditions[names[0]]
    lstm = [k for k in first["table"] if not k.startswith("RLS")]
    fig, axes = plt.subplots(1, len(lstm), figsize=(4.5 * len(lstm), 3.8), squeeze=False,
                             sharey=True)  # fmt: skip
    x = np.arange(len(names))
    for ax, name in zip(axes[0], lstm, strict=True):
        t13 = []
        pub = []
        for c in names:
            worst = _t13_worst(conditions[c]["table"][name])
            t13.append(np.nan if worst is None else worst)
            p = conditions[c]["published"].get(name, {}).get("worst_pct")
            pub.append(np.nan if p is None else p)
        ax.bar(x - 0.2, t13, 0.4, label="T1-T3 worst")
        ax.bar(x + 0.2, pub, 0.4, label="published worst")
        ax.axhline(2.5, color="grey", lw=0.8, ls="--")
        ax.set_xticks(x, names, rotation=45, ha="right")
        ax.set_title(f"{name}: roads and wind")
        ax.set_ylabel("max |error| %")
        ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(result: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "evaluation.json",
        "md": out / "evaluation.md",
        "png": out / "evaluation.png",
    }
    paths["json"].write_text(json.dumps(result, indent=1) + "\n")
    paths["md"].write_text(markdown(result) + "\n")
    plot(result, paths["png"])
    if len(result.get("conditions") or {}) > 1:
        paths["conditions_png"] = out / "evaluation-conditions.png"
        plot_conditions(result, paths["conditions_png"])
    return paths
