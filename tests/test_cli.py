"""The command line as a newcomer meets it: help of its own per command and scenario with the
defaults shown, a closed pipe, `--debug`, the replay's comparison with the truth and its plot,
and the demo's log held until its table is done."""

from __future__ import annotations

import argparse
import io
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from vlsd.aggregate import Published
from vlsd.cli import COMMANDS, EX_BROKEN_PIPE, build_parser, main
from vlsd.cli.demo import _HeldLog, _line
from vlsd.cli.simulate import SCENARIOS
from vlsd.errors import EX_CONFIG
from vlsd.models import shipped
from vlsd.pipeline.config import PipelineConfig
from vlsd.replay import Replay, replay_log
from vlsd.replay_plot import Trace
from vlsd.session import Session


def parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parser and every subcommand's, nested ones too."""
    out = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                out += parsers(sub)
    return out


def help_of(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    return capsys.readouterr().out


def test_every_option_with_a_default_shows_it() -> None:
    for parser in parsers(build_parser()):
        text = " ".join(parser.format_help().split())
        for action in parser._actions:
            default = action.default
            if not action.option_strings or default is None or default is False:
                continue
            if default == argparse.SUPPRESS:
                continue
            if action.help == argparse.SUPPRESS:
                continue
            shown = "default" in (action.help or "") or f"default: {default}" in text
            assert shown, f"{parser.prog} {action.option_strings[0]} hides its default {default!r}"


def test_each_scenario_has_its_own_help(capsys: pytest.CaptureFixture[str]) -> None:
    texts = {name: help_of(["simulate", name], capsys) for name in SCENARIOS}
    top = help_of(["simulate"], capsys)
    assert len(set(texts.values()) | {top}) == len(SCENARIOS) + 1
    assert (
        "--initial-speed-kmh" in texts["manoeuvre"] and "--initial-speed-kmh" not in texts["cycle"]
    )
    assert "--trucks" in texts["fleet"] and "--mass-kg" not in texts["fleet"]
    assert "--range-t" in texts["grid"]
    assert all(name in top for name in SCENARIOS)


def test_an_unknown_scenario_is_refused_by_the_parser(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["simulate", "tour", "--mass-kg", "9000"])
    assert stop.value.code == 2
    assert "invalid choice: 'tour'" in capsys.readouterr().err


def test_every_command_is_in_the_table() -> None:
    top = build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)


def candump(n: int) -> str:
    return "".join(
        f"({1765000000 + 0.01 * k:.6f}) can0 0CF00400#F07D7D000000F07D R\n" for k in range(n)
    )


def test_a_closed_stdout_ends_quietly_with_141(tmp_path: Path) -> None:
    """`vlsd replay - --json | head -0`: the reader is gone before the summary is written."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlsd", "replay", "--json", "-"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdin is not None
    proc.stdout.close()
    _, err = proc.communicate(candump(50), timeout=120)
    assert proc.returncode == EX_BROKEN_PIPE
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_debug_keeps_the_exit_code_and_shows_the_traceback(tmp_path: Path) -> None:
    config = tmp_path / "vlsd.yaml"
    config.write_text("bus: {chanel: can1}\n")
    argv = ["run", "--config", str(config), "--state-file", "none"]
    plain = subprocess.run([sys.executable, "-m", "vlsd", *argv], capture_output=True, text=True)
    debug = subprocess.run(
        [sys.executable, "-m", "vlsd", "--debug", *argv], capture_output=True, text=True
    )
    assert plain.returncode == debug.returncode == EX_CONFIG
    assert "Traceback" not in plain.stderr and "Traceback" in debug.stderr
    assert debug.stderr.strip().splitlines()[-1] == plain.stderr.strip()


@pytest.mark.parametrize("command", ["replay --plot", "fleet replay"])
def test_no_library_log_lines_on_stderr(tmp_path: Path, command: str) -> None:
    """Imported after the logging set-up, numexpr (its thread count) and a fresh matplotlib (its
    font cache built) log at INFO: none of their lines reach the user's stderr."""
    if command == "fleet replay":
        pytest.importorskip("pyarrow")
    (tmp_path / "logs").mkdir()
    log = tmp_path / "logs" / "idle.log"
    log.write_text(candump(300))
    argv = {
        "replay --plot": ["replay", str(log), "--plot", str(tmp_path / "idle.png")],
        "fleet replay": ["fleet", "replay", str(log.parent), "-o", str(tmp_path / "t.parquet")],
    }[command]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMEXPR_", "OMP_"))}
    env["MPLCONFIGDIR"] = str(tmp_path / "mpl")  # no font cache yet
    result = subprocess.run(
        [sys.executable, "-m", "vlsd", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=env,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    noise = [line for line in result.stderr.splitlines() if re.search("matplotlib|numexpr", line)]
    assert noise == []


@pytest.fixture(scope="module")
def manoeuvre(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's pull at 9,000 kg from 80 km/h in top gear, with its truth beside it."""
    path = tmp_path_factory.mktemp("cli") / "pull.log"
    assert main(["simulate", "manoeuvre", "--mass-kg", "9000", "--seed", "4", "-o", str(path)]) == 0
    return path


def test_replay_text_compares_with_the_truth_and_says_where_the_plot_went(
    manoeuvre: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "pull.png"
    assert main(["replay", str(manoeuvre), "--plot", str(png)]) == 0
    out, err = capsys.readouterr()
    assert "truth (pull.truth.csv): 9000 kg" in out
    assert f"wrote {png}" in err
    assert png.stat().st_size > 0


def test_the_trace_follows_speed_gear_and_gate(manoeuvre: Path) -> None:
    """What the no-estimate plot draws: the pull is in top gear above 60 km/h, gate open."""
    session = Session.from_path(shipped(), PipelineConfig())
    report = Replay.of(manoeuvre, session.config)
    trace = Trace()
    for _ in replay_log(report, session, lambda msgs: trace.follow(session, msgs)):
        pass
    assert trace.t_s == sorted(trace.t_s) and len(trace.t_s) > 10
    steps = [b - a for a, b in zip(trace.t_s, trace.t_s[1:], strict=False)]
    assert min(steps) >= 1.0
    moving = [v for v in trace.speed_kmh if v == v]
    assert 70.0 < max(moving) < 120.0
    assert 6.0 in trace.gear
    assert any(trace.gate_open)
    assert session.stats().samples_accepted >= sum(trace.gate_open)  # a sample per open point


def test_demo_rows_without_an_estimate_say_why() -> None:
    waiting = Published(None, None, 0, "no_estimate", None, 12.0)
    reason = "no estimate: no 10 s window passed the gate; samples refused for not_top_gear 60 %"
    assert _line(waiting, reason).endswith("no_estimate: no 10 s window passed the gate; "
                                           "samples refused for not_top_gear 60 %")  # fmt: skip
    done = Published(9000.0, 20.0, 9, "converged", 9010.0, 700.0, 4)
    assert _line(done, reason).endswith("converged (9 windows)")


def test_the_demo_holds_the_daemon_log_until_its_table_is_done() -> None:
    stream = io.StringIO()
    root = logging.getLogger()
    handler = logging.StreamHandler(stream)
    saved = root.handlers[:]
    root.handlers[:] = [handler]
    vlsd_log = logging.getLogger("vlsd")
    level = vlsd_log.level
    vlsd_log.setLevel(logging.INFO)
    try:
        with _HeldLog(enabled=True):
            logging.getLogger("vlsd.daemon").info("address 128 claimed")
            held = stream.getvalue()
        released = stream.getvalue()
    finally:
        root.handlers[:] = saved
        vlsd_log.setLevel(level)
    assert held == "" and "address 128 claimed" in released
