"""Training data from simulated CAN traffic: the paper's manoeuvre grid, run through the pipeline.

Windows come from the frames the simulated ECUs put on the bus, decoded and gated by the same
Pipeline the daemon runs: never from the simulator's internal arrays. Built datasets are cached
under a content hash of everything that decides them (spec, pipeline settings, sensor model and
the source of the code that produces them) and rebuilt only when that changes.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import random
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from vlsd.pipeline import FEATURES, Pipeline, PipelineConfig, Window
from vlsd.pipeline.grade import grade_column
from vlsd.progress import Progress
from vlsd.sim.drivers import GRID_INITIAL_SPEEDS_KMH, Manoeuvre, training_grid
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.scenario import RunSpec
from vlsd.sim.traffic import Frame
from vlsd.truck import REFERENCE_TRUCK, TruckParams

CURB_KG = REFERENCE_TRUCK.curb_mass_kg
VALIDATION_EVERY = 8  # 1 run in 8 -> 495 of 3,960, as in the paper
CONDITIONS = ("flat", "random", "roads")
# map_runs(fn, jobs): fn(job) for every job, in order (how a build's runs are simulated)
RunMap = Callable[[Callable[..., Any], list[Any]], Iterable[Any]]


def range_masses(range_t: float, count: int = 9, curb_kg: float = CURB_KG) -> list[float]:
    """`count` masses evenly spaced over R = [curb, curb + range_t tonnes] (curb: the class-2
    reference truck's 6.8 t unless given)."""
    return [curb_kg + j * range_t * 1000.0 / (count - 1) for j in range(count)]


@dataclass(frozen=True)
class DatasetSpec:
    range_t: float  # R_i = [curb, curb + range_t] t (the paper: [6.8, 6.8 + i] t)
    masses: int = 9
    seed: int = 0
    manoeuvre_stride: int = 1  # 1: the whole 440-run grid; n: every n-th manoeuvre (tests)
    initial_speeds_kmh: tuple[float, ...] = GRID_INITIAL_SPEEDS_KMH  # the paper's 60..90
    # Our departure from the paper's grid (measured, see README): each run's initial speed is
    # drawn within +-speed_jitter_kmh of its grid speed, its initial pedal from the lower half
    # (grid 0 %) or the upper half (grid 100 %) of the travel, and its lead-in at the initial
    # pedal from lead_in_s. With the paper's exact grid every 10-s window starts at 0 or 100 %
    # pedal, so a window of steady part-pedal driving (the WLTC's T2, T3) has no counterpart in
    # training, and the network misjudged the WLTC by 10-30 %.
    speed_jitter_kmh: float = 4.0
    pedal_jitter: bool = True
    lead_in_s: tuple[float, float] = (1.0, 4.0)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    # "flat": the paper's flat road in still air. "random": each run on its own road and wind
    # (`run_conditions`), so the network cannot take "flat and calm" as a prior (issue 9).
    # "roads": random roads as "random", in still air (a window cannot tell a steady wind from
    # mass; the published estimate's trip fit does, vlsd.tripfit).
    conditions: str = "flat"
    # The truck simulated (a profile's `params`; default the class-2 reference truck)
    params: TruckParams = REFERENCE_TRUCK
    # The gears the manoeuvres are driven in (a profile's `gated_gears`): each run in one of
    # them, drawn from the seed (training and validation runs alike); empty: the top gear
    gears: tuple[int, ...] = ()
    # With a grade input (PipelineConfig.grade_input): the windows' grade is taken less the
    # simulated accelerometer's own offset and an error of this sigma per run, drawn from its
    # seed (a manoeuvre is too short for the trip-long estimate, vlsd.pipeline.grade). The sigma
    # was set when that estimate ended 9 simulated WLTC cycles within -0.0064 .. +0.0029 m/s^2
    # of the truth; its least-squares slope since 2026-12-21 is within 0.0013 at T1-T3 (the
    # shipped N4g was trained with this sigma)
    grade_offset_error_mps2: float = 0.003

    def __post_init__(self) -> None:
        if self.conditions not in CONDITIONS:
            raise ValueError(
                f"Expected conditions one of {', '.join(CONDITIONS)}, but got {self.conditions!r}."
            )

    def run_conditions(self, k: int) -> tuple[str, str]:
        """(road, wind) specs (`vlsd.sim.road`, `vlsd.sim.wind`) of run `k`, drawn from the seed.

        "random": a constant grade within +-5 % (the motorway design limit), rolling hills of
        1-4 % amplitude and 300-2,000 m wavelength, or flat, each a third of the runs; then calm
        air, a constant head or tail wind up to 8 m/s, or gusts (mean up to +-6 m/s, sigma
        0.5-2 m/s), each a third. "roads": the same roads, in calm air."""
        if self.conditions == "flat":
            return "flat", "calm"
        rng = random.Random(f"conditions:{self.seed}:{k}")
        kind = rng.randrange(3)
        if kind == 0:
            road = f"grade:{rng.uniform(-5.0, 5.0):.3f}"
        elif kind == 1:
            road = f"hills:{rng.uniform(1.0, 4.0):.3f}:{rng.uniform(300.0, 2000.0):.0f}"
        else:
            road = "flat"
        kind = rng.randrange(3)
        if kind == 0 or self.conditions == "roads":
            wind = "calm"
        elif kind == 1:
            v = rng.uniform(-8.0, 8.0)
            wind = f"head:{v:.2f}" if v >= 0 else f"tail:{-v:.2f}"
        else:
            wind = f"gusts:{rng.uniform(-6.0, 6.0):.2f}:{rng.uniform(0.5, 2.0):.2f}"
        return road, wind

    def gear(self, k: int) -> int:
        """The gear run `k` is driven in."""
        if not self.gears:
            return self.params.top_gear
        return random.Random(f"gear:{self.seed}:{k}").choice(self.gears)

    def runs(self) -> list[tuple[float, int, Manoeuvre, float, bool]]:
        """(mass_kg, seed, manoeuvre, lead_in_s, is_validation) for every run, in a fixed order."""
        grid = training_grid(self.initial_speeds_kmh)[:: self.manoeuvre_stride]
        out = []
        masses = range_masses(self.range_t, self.masses, self.params.curb_mass_kg)
        for i, mass in enumerate(masses):
            for j, m in enumerate(grid):
                k = i * len(grid) + j
                seed = self.seed * 1_000_003 + k
                rng = random.Random(seed ^ 0x5EED)
                v0 = m.initial_speed_kmh + rng.uniform(-1, 1) * self.speed_jitter_kmh
                lead_in = rng.uniform(*self.lead_in_s)
                p0 = m.initial_pedal
                if self.pedal_jitter:
                    p0 = rng.uniform(0.0, 0.5) if p0 < 0.5 else rng.uniform(0.5, 1.0)
                m = replace(m, initial_speed_kmh=round(v0, 2), initial_pedal=round(p0, 3))
                out.append((mass, seed, m, round(lead_in, 2), (j + i) % VALIDATION_EVERY == 0))
        return out


@dataclass
class Dataset:
    x: np.ndarray  # (N, T, F)
    y: np.ndarray  # (N,) mass_kg
    run: np.ndarray  # (N,) index of the run each window came from
    validation: np.ndarray  # (N,) bool
    digest: str
    rejections: dict[str, int]

    def split(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        v = self.validation
        return self.x[~v], self.y[~v], self.x[v], self.y[v]


def windows_of(frames: Iterable[Frame], config: PipelineConfig) -> tuple[list[Window], Pipeline]:
    pipeline = Pipeline(config)
    out: list[Window] = []
    for t_s, can_id, data in frames:
        out.extend(pipeline.feed(t_s, can_id, data))
    return out, pipeline


def _source_digest() -> str:
    """Hash of the code and data that turn a spec into windows. Python sources are hashed as
    their syntax tree, so comments and formatting do not invalidate a cache."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    parts = [root / "dataset.py", root / "data" / "vlsd.dbc"]
    parts += [root / "truck.py"] if (root / "truck.py").exists() else []  # module or package
    parts += sorted((root / "truck").glob("*.py"))
    parts.append(root / "data" / "wltc_class2.csv")
    parts += [root / "j1939" / f for f in ("codec.py", "ids.py", "signals.py", "tp.py", "name.py")]
    for sub in ("sim", "pipeline"):
        parts.extend(sorted((root / sub).glob("*.py")))
    for p in parts:
        h.update(p.name.encode())
        if p.suffix == ".py":
            h.update(ast.dump(ast.parse(p.read_text())).encode())
        else:
            h.update(p.read_bytes())
    return h.hexdigest()


def digest(spec: DatasetSpec, config: PipelineConfig) -> str:
    payload = json.dumps(
        {"spec": asdict(spec), "pipeline": config.to_dict(), "code": _source_digest()},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def road_and_wind_spec(
    mass_kg: float, seed: int, road: str, wind: str, road_seed: int | None = None, **kw: object
) -> RunSpec:
    """A `RunSpec` on the road and in the wind of two specs (`vlsd.sim.road`, `vlsd.sim.wind`),
    the hills and gusts placed by `road_seed` (default: the run's `seed`)."""
    from vlsd.sim.road import parse_road
    from vlsd.sim.wind import parse_wind

    road_seed = seed if road_seed is None else road_seed
    w = parse_wind(wind, road_seed)
    return RunSpec(
        mass_kg=mass_kg,
        seed=seed,
        grade=parse_road(road, road_seed),
        wind_mps=w if isinstance(w, float) else 0.0,
        wind=None if isinstance(w, float) else w,
        **kw,  # type: ignore[arg-type]
    )


def _one_run(
    args: tuple[
        float,
        int,
        Manoeuvre,
        float,
        SensorConfig,
        PipelineConfig,
        str,
        str,
        TruckParams,
        int,
        float,
    ],
) -> tuple[list[np.ndarray], dict[str, int]]:
    mass, seed, manoeuvre, lead_in_s, sensors, config, road, wind, params, gear, offset_error = args
    from vlsd.sim.scenario import ManoeuvreRun

    spec = road_and_wind_spec(mass, seed, road, wind, sensors=sensors, params=params)
    run = ManoeuvreRun(spec, manoeuvre, lead_in_s=lead_in_s, gear=gear)
    windows, pipeline = windows_of(run.frames(), config)
    xs = [w.x for w in windows]
    if config.grade_input:
        error = random.Random(f"offset:{seed}").gauss(0.0, offset_error)
        offset = run.ecus.accel_bias + error
        n = len(FEATURES)
        xs = [grade_column(w.x[:, :n], w.aux, offset) for w in windows]
        xs = [x for x in xs if np.isfinite(x).all()]
    return xs, dict(pipeline.stats().rejections)


def cache_dir() -> Path:
    base = os.environ.get("VLSD_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "vlsd"
    )
    return Path(base) / "datasets"


def build(
    spec: DatasetSpec,
    config: PipelineConfig | None = None,
    workers: int | None = None,
    cache: bool = True,
    progress: bool | None = None,
    map_runs: RunMap | None = None,
) -> Dataset:
    """The dataset of `spec` (from the cache when built before). Its runs are simulated by
    `map_runs` (e.g. as Ray tasks: `vlsd.fleet.engine.map_tasks`) when given, else by `workers`
    processes; the result is the same whichever."""
    config = config or PipelineConfig()
    key = digest(spec, config)
    path = cache_dir() / f"R{spec.range_t:g}-{key}.npz"
    if cache and path.exists():
        return load(path, key)
    runs = spec.runs()
    jobs = []
    for k, (mass, seed, m, lead, _v) in enumerate(runs):
        road, wind = spec.run_conditions(k)
        error = spec.grade_offset_error_mps2
        run = (mass, seed, m, lead, spec.sensors, config, road, wind, spec.params, spec.gear(k))
        jobs.append((*run, error))
    xs: list[np.ndarray] = []
    ys: list[float] = []
    run_ids: list[int] = []
    val: list[bool] = []
    rejections: dict[str, int] = {}
    workers = workers or min(os.cpu_count() or 1, 8)
    with Progress(len(jobs), f"dataset R{spec.range_t:g}", enabled=progress) as bar:
        if map_runs is not None:
            _collect(map_runs(_one_run, jobs), runs, xs, ys, run_ids, val, rejections, bar)
        elif workers > 1:
            ctx = get_context("fork" if os.name == "posix" else "spawn")
            with ctx.Pool(workers) as pool:
                results = pool.imap(_one_run, jobs, chunksize=8)
                _collect(results, runs, xs, ys, run_ids, val, rejections, bar)
        else:
            _collect(map(_one_run, jobs), runs, xs, ys, run_ids, val, rejections, bar)
    n_feat = len(config.features)
    ds = Dataset(
        # float32 as stored in the cache, so a fresh build and a cached one are the same
        x=np.stack(xs).astype(np.float32).astype(np.float64)
        if xs
        else np.zeros((0, config.window_len, n_feat)),
        y=np.asarray(ys, dtype=np.float64),
        run=np.asarray(run_ids, dtype=np.int64),
        validation=np.asarray(val, dtype=bool),
        digest=key,
        rejections=rejections,
    )
    if cache:
        save(ds, path)
    return ds


def _collect(results, runs, xs, ys, run_ids, val, rejections, bar):  # noqa: ANN001
    for k, (windows, rej) in enumerate(results):
        mass, _seed, _m, _lead, is_val = runs[k]
        for x in windows:
            xs.append(x)
            ys.append(mass)
            run_ids.append(k)
            val.append(is_val)
        for reason, n in rej.items():
            rejections[reason] = rejections.get(reason, 0) + n
        bar.update()


def save(ds: Dataset, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        x=ds.x.astype(np.float32),
        y=ds.y,
        run=ds.run,
        validation=ds.validation,
        meta=np.frombuffer(
            json.dumps({"digest": ds.digest, "rejections": ds.rejections}).encode(), dtype=np.uint8
        ),
    )
    os.replace(tmp, path)


def load(path: Path, expect_digest: str | None = None) -> Dataset:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes().decode())
        if expect_digest is not None and meta["digest"] != expect_digest:
            raise ValueError(
                f"Expected dataset {expect_digest}, but {path} holds {meta['digest']}."
            )
        return Dataset(
            x=z["x"].astype(np.float64),
            y=z["y"],
            run=z["run"],
            validation=z["validation"],
            digest=meta["digest"],
            rejections=meta["rejections"],
        )
