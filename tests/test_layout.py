"""The run path stays lean: what `vlsd run` and `import vlsd.daemon` load, in a fresh process.

The rule (docs/architecture.md): the daemon never imports the simulator, training, plotting or
MF4 code. python-can itself imports asammdf when it is installed, so only the `vlsd run` entry
point (which blocks it) is held to "no asammdf"; a bare `import vlsd.daemon` is held to the rest.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from vlsd.cli import COMMANDS, build_parser

FORBIDDEN = ("vlsd.sim", "vlsd.train", "vlsd.cli.train", "vlsd.cli.simulate", "torch", "matplotlib")


def offenders(modules: set[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if any(m == f or m.startswith(f + ".") for f in forbidden))


# Runs `vlsd run` as `python -m vlsd run` does; once the daemon logs that it is ready, prints the
# modules loaded (a None entry is an import blocked on purpose) and stops it with SIGTERM.
RUN_AND_REPORT = """
import json, logging, os, signal, sys

class Ready(logging.Handler):
    def emit(self, record):
        if record.getMessage().startswith("ready in"):
            print(json.dumps(sorted(k for k, v in sys.modules.items() if v is not None)))
            sys.stdout.flush()
            os.kill(os.getpid(), signal.SIGTERM)

logging.getLogger("vlsd.daemon").addHandler(Ready())
from vlsd.cli import main
sys.exit(main(sys.argv[1:]))
"""


def imported_by_run(tmp_path: Path) -> set[str]:
    """The modules `vlsd run` has loaded once it is ready, on a virtual bus."""
    cmd = [sys.executable, "-c", RUN_AND_REPORT, "run", "-i", "virtual"]
    cmd += ["-c", f"layout-{tmp_path.name}", "--state-file", "none"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    return set(json.loads(result.stdout.splitlines()[0]))


def test_vlsd_run_loads_no_simulator_training_plotting_or_mf4(tmp_path: Path) -> None:
    modules = imported_by_run(tmp_path)
    assert "vlsd.daemon" in modules and "vlsd.session" in modules  # the path was taken
    assert offenders(modules, (*FORBIDDEN, "asammdf")) == []


def test_daemon_import_loads_no_simulator_training_or_plotting() -> None:
    code = "import json, sys, vlsd.daemon; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout
    modules = set(json.loads(out))
    assert "vlsd.daemon" in modules
    assert offenders(modules, FORBIDDEN) == []


def test_subcommands_are_listed_without_importing_them() -> None:
    code = (
        "import json, sys; from vlsd.cli import build_parser; "
        "h = build_parser('').format_help(); "
        "print(json.dumps([h, sorted(m for m in sys.modules if m.startswith('vlsd.cli.'))]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout
    help_text, loaded = json.loads(out)
    for name, (_module, line) in COMMANDS.items():
        assert name in help_text and line.split()[0] in help_text
    assert loaded == []


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_subcommand_has_its_own_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        build_parser(command).parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert f"usage: vlsd {command}" in capsys.readouterr().out
