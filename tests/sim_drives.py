"""Short simulated drives for the source, gearbox and reasons tests: frames through a Session."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import can
import numpy as np

from vlsd import models
from vlsd.aggregate import AggregateConfig
from vlsd.pipeline import PipelineConfig
from vlsd.session import Session
from vlsd.sim.cycle import SpeedTrace
from vlsd.sim.drivers import Manoeuvre
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.scenario import DEFAULT_START_S, CycleRun, ManoeuvreRun, RunSpec

Frame = tuple[float, int, bytes]
PULLS = ((65.0, 1), (70.0, 2), (75.0, 3), (80.0, 4))  # the paper's pull from four speeds


def pulls(mass_kg: float, sensors: SensorConfig) -> Iterator[Frame]:
    """Four pulls in top gear (pedal 0 -> 100 % over 1 s), 2 s of silence between them."""
    t0 = DEFAULT_START_S
    for speed_kmh, seed in PULLS:
        spec = RunSpec(mass_kg=mass_kg, seed=seed, start_s=t0, sensors=sensors)
        run = ManoeuvreRun(spec, Manoeuvre(speed_kmh, 0.0, 1.0, 1.0))
        yield from run.frames()
        t0 += run.duration_s() + 2.0


def slow_drive(sensors: SensorConfig, top_kmh: float = 55.0, seed: int = 5) -> Iterator[Frame]:
    """Away from a standstill up to `top_kmh`, held, and back: a truck that never reaches 60
    km/h (nor, at 55 km/h, its top gear)."""
    points = [(0, 0), (10, 0), (40, top_kmh), (100, top_kmh), (120, 0), (125, 0)]
    t = np.arange(0.0, 126.0)
    v = np.interp(t, [p[0] for p in points], [p[1] / 3.6 for p in points])
    run = CycleRun(RunSpec(mass_kg=9000.0, seed=seed, sensors=sensors), SpeedTrace(t, v))
    return run.frames()


def session_after(frames: Iterable[Frame], config: PipelineConfig | None = None) -> Session:
    """The shipped model's session after these frames, published from the network's windows:
    these tests are about the gate and the sources, and four pulls are too little for the trip
    fit to confirm the network (the default rule, fused)."""
    path = models.shipped()
    network = AggregateConfig(published_from="network")
    session = Session.from_path(path, config or PipelineConfig(), network)
    for t, can_id, data in frames:
        session.feed(can.Message(timestamp=t, arbitration_id=can_id, data=data))
    return session
