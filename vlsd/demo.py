"""The product at work without hardware: a simulated truck drives the tailored WLTC onto a
python-can `virtual` bus (faster than real time, the truck's clock travelling with each frame),
while the daemon listens on the same bus and publishes its estimate.

`Demo` owns the two threads (daemon and truck); `vlsd demo` (vlsd.cli.demo) prints what
`Demo.watch` reports beside the truth.
"""

from __future__ import annotations

import random
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can

from vlsd.aggregate import Published
from vlsd.bus import paced
from vlsd.config import BusConfig, DaemonConfig, TruckConfig, packaged_model_path
from vlsd.daemon import Daemon
from vlsd.errors import UsageError
from vlsd.model.file import read_metadata
from vlsd.pipeline.config import DEFAULT_ACCEL_SOURCE
from vlsd.replay import explain, physical_reasons
from vlsd.sim.ecu import SensorConfig
from vlsd.sim.output import to_message
from vlsd.sim.scenario import CycleRun, RunSpec
from vlsd.truck.profile import DEFAULT_PROFILE, check_model_profile, load_profile

READY_TIMEOUT_S = 30.0
BEAT_S = 100.0  # a line every this much driving, besides one per change


class Demo:
    """One drive: `start` the daemon, `watch` the estimate while the truck drives, `stop`."""

    def __init__(
        self,
        mass_kg: float | None = None,
        seed: int | None = None,
        rate: float = 25.0,
        model: str | None = None,
        truck: str = DEFAULT_PROFILE,
    ) -> None:
        if rate <= 0:
            raise UsageError(f"--rate: expected a positive speed factor, but got {rate}")
        profile = load_profile(truck)
        model_path = model or str(packaged_model_path(truck))
        metadata = read_metadata(model_path)
        check_model_profile(metadata, profile, f"model {model_path}")
        self.seed = seed if seed is not None else random.SystemRandom().randrange(10_000)
        # A random load within what the model was trained on (N4: 6,800-10,800 kg).
        p = profile.params
        lo, hi = metadata.get("mass_range_kg", (p.curb_mass_kg, p.max_laden_mass_kg))
        self.mass_kg = mass_kg if mass_kg is not None else random.Random(self.seed).uniform(lo, hi)
        self.rate = rate
        self.channel = f"vlsd-demo-{self.seed}"
        gate = metadata.get("gate", {})
        spec = RunSpec(
            mass_kg=self.mass_kg,
            seed=self.seed,
            params=p,
            sensors=SensorConfig(gearbox=profile.gearbox),
        )
        try:
            self.run = CycleRun(spec)  # checks the mass: before anything is created
        except ValueError as exc:
            raise UsageError(f"--mass-kg: {exc}") from None
        # the daemon's state file lives as long as the drive (removed by `stop`)
        self._state_dir = tempfile.TemporaryDirectory(prefix="vlsd-demo-")
        self.config = DaemonConfig(
            bus=BusConfig(interface="virtual", channel=self.channel),
            truck=TruckConfig(
                profile=truck,
                top_gear=p.top_gear,
                gated_gears=tuple(gate.get("gears", ())),  # the model's (the profile's)
                curb_mass_kg=p.curb_mass_kg,
                accel_source=gate.get("accel_source", DEFAULT_ACCEL_SOURCE),
            ),
            model=model_path,
            state_file=str(Path(self._state_dir.name) / "state.json"),
        )
        self.truck_t_s = 0.0  # driving time of the latest frame sent
        self._bus_rx: can.BusABC | None = None
        self._daemon: Daemon | None = None
        self._failure: list[BaseException] = []
        self._worker: threading.Thread | None = None

    @property
    def published(self) -> Published | None:
        return None if self._daemon is None else self._daemon.published

    def reason(self) -> str:
        """Why there is no estimate so far, in words (the first two of `vlsd replay`'s "why"
        sentences: what the drive has not done yet), else the summary's sentence."""
        session = None if self._daemon is None else self._daemon.session
        if session is None:
            return ""
        try:
            stats = session.stats()
        except RuntimeError:  # a counter grew while the daemon's thread fed a frame: next time
            return ""
        words = physical_reasons(stats, session.config)
        return "; ".join(words[:2]) if words else explain(stats, session.config)

    def start(self) -> None:
        """Start the daemon on the virtual bus; return once it is ready (or raise its error)."""
        bus_rx = self._bus_rx = can.Bus(interface="virtual", channel=self.channel)  # first
        daemon = self._daemon = Daemon(self.config, bus=bus_rx)

        def serve() -> None:
            try:
                daemon.run()
            except BaseException as exc:  # reported in the caller's thread
                self._failure.append(exc)

        worker = self._worker = threading.Thread(target=serve, daemon=True)
        worker.start()
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not daemon.ready.wait(0.1):
            if self._failure:
                bus_rx.shutdown()
                raise self._failure[0]
            if not worker.is_alive() or time.monotonic() > deadline:
                bus_rx.shutdown()
                raise UsageError("the daemon did not become ready (see its log above)")

    def _drive(self) -> None:
        start_s = self.run.spec.start_s
        with can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True) as bus:

            def messages() -> Iterator[can.Message]:
                for frame in self.run.frames():
                    self.truck_t_s = frame[0] - start_s
                    yield to_message(frame)

            for _ in paced(bus, messages(), self.rate, keep_timestamps=True):
                pass

    def watch(self, poll_s: float = 0.25) -> Iterator[tuple[float, Published]]:
        """Drive the cycle; yield (driving time, published) on each change of state or of the
        rounded estimate, and every BEAT_S of driving."""
        driver = threading.Thread(target=self._drive, daemon=True)
        driver.start()
        last: tuple[object, ...] = ()
        next_beat = 0.0
        while driver.is_alive():
            time.sleep(poll_s)
            p = self.published
            if p is None:
                continue
            key = (p.state, None if p.mass_kg is None else round(p.mass_kg, -1))
            if key != last or self.truck_t_s >= next_beat:
                last = key
                next_beat = self.truck_t_s + BEAT_S
                yield self.truck_t_s, p

    def stop(self) -> Published | None:
        """Stop the daemon; the last published estimate."""
        time.sleep(0.5)  # the last frames reach the daemon
        if self._daemon is not None:
            self._daemon.request_stop()
        if self._worker is not None:
            self._worker.join(10)
        if self._bus_rx is not None:
            self._bus_rx.shutdown()
        self.close()
        return self.published

    def close(self) -> None:
        """Remove the drive's state file and its folder."""
        self._state_dir.cleanup()


__all__ = ["Demo"]
