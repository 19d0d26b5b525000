"""The daemon estimating on a real vcan0: simulator and daemon as separate processes.

Time base. The daemon's clock is the frames' receive timestamps (SocketCAN's, as python-can
gives them), so traffic must arrive at truck speed: a simulator at `--rate R` compresses the
daemon's view of time R-fold: its 10 s windows then span 10 R s of driving. The cycle's log
replayed offline gives 221 windows; the same log with its timestamps compressed 10-fold gives
none (every sample rejected for gear, clutch or speed before a window fills). So these tests
play at real time, and use the paper's 10 s pedal manoeuvres (11 s each, with the lead-in) to
reach a converged estimate in about a minute instead of the cycle's 1,606 s. The full cycle in
real time is `test_cycle_converges_in_real_time`, run only with VLSD_VCAN_CYCLE=1 (and
VLSD_VCAN_TIMEOUT=2100: the harness's default 1,200 s is shorter than the cycle).

Model. With the shipped vlsd/models/N4.npz present the configuration leaves `model` unset (the
daemon's default); until then $VLSD_VCAN_MODEL names a stand-in (e.g. one from
`vlsd train --range-t 4 --stride 8 --epochs 30`); with neither these tests skip. The truck's
`accel_source` is left at the daemon's default when the model's is that one (the shipped
models': wheel), else set to the model's.

Proved here:
- the estimate on the bus (CVW, SPN 1585 and 1760) is "not available" until it converges, then
  within tolerance() of the simulated mass, and the daemon's estimate equals `vlsd replay` of what
  was on the bus (every frame processed), recorded at the daemon's own receive times (BusRecorder:
  candump's microseconds are not enough for exact equality);
- SIGTERM: exit 0 and the state file holds the estimate; a restart broadcasts it (held) from
  its first CVW frame instead of "not available";
- `canplayer` replaying a simulated log: the daemon gives exactly what `vlsd replay` gives for
  the frames as they were on the bus, and the log's own offline estimate within the spread that
  canplayer's timing jitter causes (REPLAY_JITTER_KG, measured offline).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from daemon_support import (
    CVW_KG_PER_BIT,
    PGN_CVW,
    PGN_VLSD_STATUS,
    STATE_HELD,
    VLSD,
    BusRecorder,
    DaemonProcess,
    ModelChoice,
    TimedCandump,
    choose_model,
    cvw_gross_kg,
    cvw_kg,
    daemon_config,
    of_pgn,
    run_tool,
    status_state,
)
from daemon_support import manoeuvre_args as shared_manoeuvre_args
from vcan_support import VCAN_CHANNEL, CanFrame, CanUtils

pytestmark = [pytest.mark.vcan, pytest.mark.slow]

MASS_KG = 9000.0
#: Allowed |estimate - truth| / truth: the daemon issue's 2.5 % for the shipped N4 (it gave
#: 9,030 kg here, 0.33 %, and `vlsd replay` of the same manoeuvres 9,016.6 kg); 5 % for a
#: stand-in (`vlsd train --range-t 4 --stride 8 --epochs 30`, validation RMSE 1,281 kg, gave
#: 8,870 kg, 1.4 %).
SHIPPED_TOLERANCE = 0.025
STAND_IN_TOLERANCE = 0.05
#: The paper's manoeuvre: pedal 0 -> 100 % over 1 s, in top gear, from these speeds (km/h).
MANOEUVRES = ((65.0, 1), (70.0, 2), (75.0, 3), (80.0, 4))  # (initial speed, seed)
MANOEUVRE_S = 11.0  # 1 s lead-in + 10 s
GAP_S = 2.0  # between manoeuvres in a concatenated log (signals go stale: no window spans it)
SIM_TIMEOUT_S = 90.0  # one simulator process (start-up in the guest is most of it)
CYCLE_S = 1606.0
#: canplayer re-times every frame, so which frame a 10 Hz grid point holds can change. Offline,
#: the concatenated log gives 9,016.6 kg; the same log with each stamp delayed by |N(0, s)|,
#: s = 0.2, 1 or 3 ms (4 seeds each), gave 9,009.1-9,030.0 kg: up to 13.4 kg away. A CI run in
#: the guest saw 12.4 kg. Allowed: 0.5 % of the mass.
REPLAY_JITTER_KG = 0.005 * MASS_KG
CYCLE_ENV = "VLSD_VCAN_CYCLE"


Timed = list[tuple[float, CanFrame]]


@pytest.fixture(scope="module")
def model() -> ModelChoice:
    choice = choose_model()
    if choice is None:
        pytest.skip(
            "no model: vlsd/models/N4.npz is not shipped yet and $VLSD_VCAN_MODEL names none"
        )
    return choice


def tolerance(model: ModelChoice) -> float:
    return SHIPPED_TOLERANCE if model.shipped else STAND_IN_TOLERANCE


# The manoeuvres here (a minute of pulls) are too little for the trip fit to confirm the network
# (vlsd.tripfit; the default rule then publishes nothing): these tests are about the daemon on a
# real bus, so they publish the paper's way, the daemon and replay alike: from the network, with
# no window refused for a grade (a window near the 0.5 % grade limit flips with canplayer's
# re-timing, and the live estimate once landed 46 kg from the offline one, past REPLAY_JITTER_KG).
PUBLISHED_FROM = "network"
AGGREGATION = {
    "aggregation": {"published_from": PUBLISHED_FROM, "activation": {"max_grade_pct": math.inf}}
}


def manoeuvre_args(speed_kmh: float, seed: int) -> list[str]:
    return shared_manoeuvre_args(MASS_KG, speed_kmh, seed)


def replay(log: Path, model: ModelChoice) -> list[dict[str, object]]:
    """`vlsd replay LOG --json` (the offline contract): window records, then the summary."""
    args = [VLSD, "replay", str(log), "--json", "--accel-source", model.accel_source]
    args += ["--published-from", PUBLISHED_FROM, "--max-grade-pct", "inf"]
    if not model.shipped:
        args += ["--model", str(model.path)]
    out = run_tool(args, timeout_s=120.0).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def write_log(path: Path, frames: Timed, channel: str = "can0") -> None:
    """A candump -L log of recorded frames (what `vlsd replay` and canplayer read), each time
    written with `repr`, so that it reads back as the very float it was."""
    path.write_text("".join(f"({t!r}) {channel} {f.text}\n" for t, f in frames))


def cvw_values(frames: Timed) -> list[float | None]:
    return [cvw_kg(f) for _, f in of_pgn(frames, PGN_CVW)]


@dataclass
class Converged:
    """One daemon run over the manoeuvres, stopped with SIGTERM."""

    workdir: Path
    model: ModelChoice
    frames: Timed  # everything candump saw
    recorded: Timed  # everything python-can saw, at the daemon's own receive times
    exit_code: int
    state_file: Path
    printed: list[dict[str, str]]
    ready_s: float
    vmrss_kib: int
    vmhwm_kib: int
    sim_frames: int = 0
    notes: list[str] = field(default_factory=list)


@pytest.fixture(scope="module")
def converged(tmp_path_factory: pytest.TempPathFactory, model: ModelChoice) -> Iterator[Converged]:
    workdir = tmp_path_factory.mktemp("converge")
    state = workdir / "state.json"
    config = daemon_config(
        state, model.config_value, accel_source=model.config_accel_source, **AGGREGATION
    )
    sim_frames = 0
    with TimedCandump() as dump, BusRecorder() as rec, DaemonProcess(config, workdir) as daemon:
        for speed_kmh, seed in MANOEUVRES:
            args = manoeuvre_args(speed_kmh, seed)
            args += ["--interface", "socketcan", "--channel", VCAN_CHANNEL, "--rate", "1"]
            done = run_tool(args, timeout_s=SIM_TIMEOUT_S)
            sent = re.search(r"sent (\d+) frames", done.stderr)
            assert sent, done.stderr
            sim_frames += int(sent.group(1))
        time.sleep(1.5)  # the last window's estimate reaches the next CVW frame
        rss, hwm = daemon.vmrss_kib(), daemon.vmhwm_kib()
        code = daemon.stop()
        frames = dump.timed()
        result = Converged(
            workdir,
            model,
            frames,
            rec.timed(),
            code,
            state,
            daemon.printed(),
            daemon.ready_s or 0.0,
            rss,
            hwm,
            sim_frames,
        )
        result.notes.append(daemon.log_tail(4))
    yield result


def test_cvw_is_not_available_until_converged_then_the_simulated_mass(
    converged: Converged,
) -> None:
    values = cvw_values(converged.frames)
    assert values, "no CVW frame"
    assert values[0] is None  # nothing known at start
    known = [i for i, v in enumerate(values) if v is not None]
    assert known, f"never converged: {converged.printed[-3:]} {converged.notes}"
    assert all(v is None for v in values[: known[0]])
    assert all(v is not None for v in values[known[0] :])  # once published, it stays
    cvw = of_pgn(converged.frames, PGN_CVW)
    assert all(cvw_gross_kg(f) == cvw_kg(f) for _, f in cvw)
    final = values[-1]
    assert final is not None
    error = abs(final - MASS_KG) / MASS_KG
    print(
        f"\nconverged estimate {final:.0f} kg for {MASS_KG:.0f} kg ({100 * error:.2f} %), "
        f"{converged.model.describe}; start->READY {converged.ready_s:.2f} s; "
        f"VmRSS {converged.vmrss_kib} KiB, VmHWM {converged.vmhwm_kib} KiB"
    )
    assert error <= tolerance(converged.model)


def assert_daemon_equals_replay_of_recording(
    frames: Timed, printed: list[dict[str, str]], sim_frames: int, workdir: Path, model: ModelChoice
) -> float:
    """What was on the bus, replayed offline, gives the daemon's every window and its final
    estimate: same frames, same receive times (BusRecorder's, not candump's microseconds), same
    result. Returns the offline mass."""
    sim = [(t, f) for t, f in frames if f.can_id & 0xFF != 128]
    assert len(sim) == sim_frames  # the recorder saw every simulated frame
    log = workdir / "recorded.log"
    write_log(log, sim)
    records = replay(log, model)
    summary = records[-1]
    windows = records[:-1]
    assert summary["summary"] is True
    # one --print line per window the daemon completed, as replay has one record per window
    assert len(printed) == len(windows), (len(printed), len(windows))
    assert [p["windows_used"] for p in printed] == [str(w["windows_used"]) for w in windows]
    offline = summary["mass_kg"]
    assert isinstance(offline, float)
    assert abs(float(printed[-1]["mass_kg"]) - offline) <= 1.0  # --print rounds to 1 kg
    final_cvw = cvw_values(frames)[-1]
    assert final_cvw is not None
    assert abs(final_cvw - offline) <= CVW_KG_PER_BIT
    return offline


def test_daemon_estimate_equals_the_offline_replay_of_what_was_on_the_bus(
    converged: Converged,
) -> None:
    c = converged
    assert_daemon_equals_replay_of_recording(
        c.recorded, c.printed, c.sim_frames, c.workdir, c.model
    )


def test_sigterm_saves_the_estimate_and_a_restart_holds_it(
    converged: Converged, can_utils: CanUtils
) -> None:
    assert converged.exit_code == 0
    state = json.loads(converged.state_file.read_text())
    final_cvw = cvw_values(converged.frames)[-1]
    assert final_cvw is not None
    assert abs(state["mass_kg"] - final_cvw) <= CVW_KG_PER_BIT / 2

    m = converged.model
    config = daemon_config(
        converged.state_file, m.config_value, accel_source=m.config_accel_source, **AGGREGATION
    )
    with TimedCandump() as dump, DaemonProcess(config, converged.workdir, label="restart") as d:
        frames = dump.wait_until(lambda fs: len(of_pgn(fs, PGN_CVW)) >= 2, timeout_s=10.0)
        assert d.stop() == 0
    values = cvw_values(frames)
    assert len(values) >= 2
    held = round(state["mass_kg"] / CVW_KG_PER_BIT) * CVW_KG_PER_BIT
    assert values[:2] == [held, held]  # from the very first frame: no "not available"
    status = of_pgn(frames, PGN_VLSD_STATUS)
    assert status and all(status_state(f) == STATE_HELD for _, f in status)


def concatenated_log(workdir: Path) -> Path:
    """`vlsd simulate manoeuvre -o` for each manoeuvre, joined into one candump -L log with
    GAP_S between runs (each run's log starts at the same clock; later ones are shifted)."""
    lines: list[str] = []
    for k, (speed_kmh, seed) in enumerate(MANOEUVRES):
        part = workdir / f"m{k}.log"
        run_tool([*manoeuvre_args(speed_kmh, seed), "-o", str(part)], timeout_s=SIM_TIMEOUT_S)
        shift_s = k * (MANOEUVRE_S + GAP_S)
        for line in part.read_text().splitlines():
            stamp, rest = line.split(" ", 1)
            lines.append(f"({float(stamp[1:-1]) + shift_s:.6f}) {rest}\n")
    log = workdir / "sim.log"
    log.write_text("".join(lines))
    return log


def test_canplayer_replay_matches_the_offline_replay(
    tmp_path: Path, model: ModelChoice, can_utils: CanUtils
) -> None:
    log = concatenated_log(tmp_path)
    lines = log.read_text().splitlines()
    assert {line.split()[1] for line in lines[:50]} == {"can0"}  # hence vcan0=can0 below
    records = replay(log, model)
    offline = records[-1]["mass_kg"]
    assert isinstance(offline, float), records[-1]

    config = daemon_config(
        None, model.config_value, accel_source=model.config_accel_source, **AGGREGATION
    )
    duration_s = len(MANOEUVRES) * (MANOEUVRE_S + GAP_S)
    with BusRecorder() as rec, DaemonProcess(config, tmp_path) as daemon:
        can_utils.run("canplayer", "-I", str(log), "vcan0=can0", timeout_s=duration_s + 30)
        time.sleep(1.5)
        assert daemon.stop() == 0
        frames = rec.timed()
    printed = daemon.printed()
    assert len(printed) == len(records) - 1  # every window of the log, as offline
    # exact: the daemon did what `vlsd replay` does with the frames as they arrived ...
    recorded = assert_daemon_equals_replay_of_recording(
        frames, printed, len(lines), tmp_path, model
    )
    # ... and canplayer's timing jitter moves the estimate only by what jitter does offline
    live = float(printed[-1]["mass_kg"])
    print(f"\ncanplayer: daemon {live:.0f} kg, as recorded {recorded:.1f}, log {offline:.1f} kg")
    assert abs(live - offline) <= REPLAY_JITTER_KG


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get(CYCLE_ENV) != "1", reason=f"{CYCLE_ENV}=1 runs it (27 min)")
def test_cycle_converges_in_real_time(tmp_path: Path, model: ModelChoice) -> None:
    config = daemon_config(
        None, model.config_value, accel_source=model.config_accel_source, **AGGREGATION
    )
    args = [VLSD, "simulate", "cycle", "--mass-kg", f"{MASS_KG:g}", "--seed", "1"]
    args += ["--interface", "socketcan", "--channel", VCAN_CHANNEL, "--rate", "1"]
    with TimedCandump() as dump, DaemonProcess(config, tmp_path) as daemon:
        run_tool(args, timeout_s=CYCLE_S + 120)
        time.sleep(1.5)
        rss = daemon.vmrss_kib()
        assert daemon.stop() == 0
        values = cvw_values(dump.timed())
    final = values[-1]
    assert final is not None
    error = abs(final - MASS_KG) / MASS_KG
    print(f"\ncycle in real time: {final:.0f} kg ({100 * error:.2f} %), VmRSS {rss} KiB")
    assert error <= tolerance(model)
