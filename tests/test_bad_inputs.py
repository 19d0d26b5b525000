"""Every bad input, one row each: what is given, the exit code, the message's key words, and the
files that must come out untouched (or never be created). Each row runs the real command
(`python -m vlsd`, with an optional extra made unimportable where the row says so), whose standard
error must never hold a traceback."""

from __future__ import annotations

import io
import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format

from vlsd.config import MAX_CONFIG_BYTES
from vlsd.errors import EX_CONFIG, EX_DATAERR, EX_USAGE
from vlsd.model.file import MAX_MODEL_BYTES

N_FRAMES = 50


def candump_lines(first_stamp: str | None = None) -> str:
    """N_FRAMES EEC1 frames in candump -L, 10 ms apart; `first_stamp` replaces the first time."""
    lines = [
        f"({1765000000 + 0.01 * k:.6f}) can0 0CF00400#F07D7D000000F07D R\n" for k in range(N_FRAMES)
    ]
    if first_stamp is not None:
        lines[0] = f"({first_stamp}) can0 0CF00400#F07D7D000000F07D R\n"
    return "".join(lines)


def npy_header(shape: tuple[int, ...], descr: str = "<f4") -> bytes:
    out = io.BytesIO()
    npy_format.write_array_header_1_0(out, {"descr": descr, "fortran_order": False, "shape": shape})
    return out.getvalue()


def zip_of(members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", method) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out.getvalue()


def object_array_npz() -> bytes:
    out = io.BytesIO()
    np.savez(out, allow_pickle=True, **{"head.bias": np.array([{"x": 1}], dtype=object)})
    return out.getvalue()


def trc_with_bus_errors() -> str:
    header = ";$FILEVERSION=2.1\n;$STARTTIME=45000.5\n;$COLUMNS=N,O,T,B,I,d,R,L,D\n"
    rows = []
    for k in range(20):
        if k % 2:
            rows.append(f"{k + 1:7d} {k * 10.0:13.3f} ER 1 - Rx - 5  00 02 00 00 00\n")
        else:
            rows.append(
                f"{k + 1:7d} {k * 10.0:13.3f} DT 1 0CF00400 Rx - 8  F0 7D 7D 00 00 00 F0 7D\n"
            )
    return header + "".join(rows)


def deep_json() -> bytes:
    return b"[" * 100_000


def long_mass() -> bytes:
    return b'{"mass_kg": ' + b"9" * 400 + b"}"


Setup = Callable[[Path], None]


def files(**contents: bytes | str) -> Setup:
    """A setup writing each file (name -> content); `->target` makes a symlink, `sparse:N` a
    sparse file of N bytes, `dir` a folder."""

    def setup(tmp: Path) -> None:
        for name, content in contents.items():
            path = tmp / name.replace("__", ".")
            if isinstance(content, str) and content.startswith("->"):
                path.symlink_to(content[2:])
            elif isinstance(content, str) and content.startswith("sparse:"):
                with open(path, "wb") as f:
                    f.truncate(int(content.removeprefix("sparse:")))
            elif content == "dir":
                path.mkdir()
            else:
                path.write_bytes(content.encode() if isinstance(content, str) else content)

    return setup


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]  # {tmp} is the case's folder
    setup: Setup
    code: int
    words: tuple[str, ...]  # all in standard error (in stdout's summary for `frames=`)
    untouched: tuple[str, ...] = ()  # files whose bytes must be the same afterwards
    stdin: str | None = None
    frames: int | None = None  # replay --json: the summary's frame count
    daemon: bool = False  # `vlsd run`: stopped by SIGTERM once its start-up is logged
    set_aside: str | None = None  # the state file moved to <name>.bad, bytes kept
    absent: str | None = None  # must not be in standard error
    blocked: tuple[str, ...] = ()  # modules made unimportable (an extra not installed)
    not_created: tuple[str, ...] = ()  # outputs that must not exist afterwards
    counts: tuple[tuple[str, int], ...] = ()  # replay --json: more of the summary's counts
    in_stdout: bool = False  # the key words are in standard output (a text report)


GOOD_LOG = files(**{"x.log": candump_lines()})
REPLAY_MODEL = ("replay", "--json", "--model", "{tmp}/m.npz", "{tmp}/x.log")
MODEL_WORDS = ("error: model", "not a vlsd model file")


def model_case(name: str, content: bytes, *words: str) -> Case:
    def setup(tmp: Path) -> None:
        GOOD_LOG(tmp)
        (tmp / "m.npz").write_bytes(content)

    return Case(name, REPLAY_MODEL, setup, EX_DATAERR, MODEL_WORDS + words, ("m.npz", "x.log"))


def state_case(name: str, content: bytes) -> Case:
    return Case(
        name,
        ("run", "-i", "virtual", "-c", "bad-inputs", "--state-file", "{tmp}/state.json"),
        files(**{"state.json": content, "__state.json.x1y2z3.tmp": '{"mass_kg": 1'}),
        0,
        ("state file", "moved to state.json.bad", "starting without a held mass"),
        daemon=True,
        set_aside="state.json",
    )


def fifo_of(content: str) -> Setup:
    """A FIFO `x.fifo` that a thread fills with `content` once the command opens it."""

    def setup(tmp: Path) -> None:
        path = tmp / "x.fifo"
        os.mkfifo(path)

        def fill() -> None:
            with open(path, "w") as f:
                f.write(content)

        threading.Thread(target=fill, daemon=True).start()

    return setup


def without_socketcan() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return True
    return False


def state_folder_missing(tmp: Path) -> None:
    (tmp / "vlsd.yaml").write_text(f"state_file: {tmp}/var/lib/vlsd/state.json\n")


EXTRA_WORDS = {"matplotlib": "pip install 'vlsd[plot]'", "asammdf": "pip install 'vlsd[mf4]'"}


def extra_case(name: str, module: str, argv: tuple[str, ...], setup: Setup, *outs: str) -> Case:
    """An optional extra not installed: refused before any work, nothing written."""
    return Case(
        name, argv, setup, EX_USAGE, (f"needs {module}", EXTRA_WORDS[module]), blocked=(module,),
        not_created=outs,
    )  # fmt: skip


def config_case(name: str, setup: Setup, *words: str) -> Case:
    return Case(
        name,
        ("run", "--config", "{tmp}/vlsd.yaml", "--state-file", "none"),
        setup,
        EX_CONFIG,
        ("error: config:", *words),
    )


CASES = [
    # model files, checked before any array is read
    model_case(
        "model-declares-40-GB",
        zip_of({"head.bias.npy": npy_header((10**10,)) + bytes(8)}),
        "declared shape (10000000000,)",
    ),
    model_case(
        "model-zip-bomb",
        zip_of({"head.bias.npy": bytes(MAX_MODEL_BYTES + 1)}, zipfile.ZIP_DEFLATED),
        f"at most {MAX_MODEL_BYTES} bytes uncompressed",
    ),
    model_case("model-is-a-pickle", pickle.dumps({"weights": [1, 2]}), "expected an .npz"),
    model_case("model-object-array", object_array_npz(), "expected a numeric dtype"),
    model_case("model-odd-member", zip_of({"../../etc/x.npy": b""}), "unexpected archive member"),
    # logs, recognised by content
    Case(
        "log-named-candump",
        ("replay", "--json", "{tmp}/x.candump"),
        files(**{"x.candump": candump_lines()}),
        0,
        (),
        ("x.candump",),
        frames=N_FRAMES,
    ),
    Case(
        "log-without-suffix",
        ("replay", "--json", "{tmp}/capture"),
        files(capture=candump_lines()),
        0,
        (),
        ("capture",),
        frames=N_FRAMES,
    ),
    Case(
        "log-stdin",
        ("replay", "--json", "-"),
        files(),
        0,
        (),
        stdin=candump_lines(),
        frames=N_FRAMES,
    ),
    Case(
        "log-stdin-zeros",  # binary, no line end: refused at once, never held whole
        ("replay", "--json", "-"),
        files(),
        EX_DATAERR,
        ("standard input", "expected a CAN log", "longer than 65536 characters"),
        stdin="\0" * 10_000_000,
    ),
    Case(
        "log-stdin-zeros-between-frames",  # after the first lines: one bad line, read past
        ("replay", "--json", "-"),
        files(),
        0,
        (),
        stdin=candump_lines() + "\0" * 10_000_000 + "\n" + candump_lines(),
        frames=2 * N_FRAMES,
        counts=(("bad_lines", 1),),
    ),
    Case(
        "log-is-a-folder",
        ("replay", "{tmp}/logs"),
        files(logs="dir"),
        EX_DATAERR,
        ("is a directory",),
    ),
    Case(
        "log-is-a-truth-csv",
        ("replay", "{tmp}/x.truth.csv"),
        files(**{"x.truth.csv": "t_s,run_t_s,mass_kg,speed_mps\n1765000000.0,0.0,9000.0,0\n"}),
        EX_DATAERR,
        ("is a truth CSV written by vlsd simulate", "give the log beside it"),
        ("x.truth.csv",),
    ),
    Case(
        "log-not-can",
        ("replay", "{tmp}/notes.log"),
        files(**{"notes.log": "dear diary\n"}),
        EX_DATAERR,
        ("expected a CAN log",),
    ),
    *(
        Case(
            f"log-first-timestamp-{stamp}",
            ("replay", "--json", "{tmp}/x.log"),
            files(**{"x.log": candump_lines(stamp)}),
            0,
            (),
            ("x.log",),
            frames=N_FRAMES - 1,
            counts=(("bad_timestamps", 1),),
        )
        for stamp in ("nan", "inf", "1e400", "1e300")
    ),
    Case(
        "log-trc-bus-errors-quiet",
        ("replay", "--json", "{tmp}/x.trc"),
        files(**{"x.trc": trc_with_bus_errors()}),
        0,
        (),
        frames=10,
        absent="TRCReader",
        counts=(("bus_errors", 10),),
    ),
    Case(
        "log-trc-bus-errors-in-the-text-summary",
        ("replay", "{tmp}/x.trc"),
        files(**{"x.trc": trc_with_bus_errors()}),
        0,
        ("frames: 10 (bad lines 0, bus errors 10)",),
        absent="TRCReader",
        in_stdout=True,
    ),
    Case(
        "log-is-a-fifo",
        ("replay", "--json", "{tmp}/x.fifo"),
        fifo_of(candump_lines()),
        0,
        (),
        frames=N_FRAMES,
    ),
    # optional extras, checked before any work
    extra_case(
        "plot-without-matplotlib",
        "matplotlib",
        ("replay", "--plot", "{tmp}/x.png", "{tmp}/x.log"),
        GOOD_LOG,
        "x.png",
    ),
    extra_case(
        "evaluate-without-matplotlib",
        "matplotlib",
        ("evaluate", "-o", "{tmp}/evaluation"),
        files(),
        "evaluation",
    ),
    extra_case(
        "simulate-mf4-without-asammdf",
        "asammdf",
        ("simulate", "manoeuvre", "--mass-kg", "9000", "-o", "{tmp}/x.mf4"),
        files(),
        "x.mf4",
        "x.truth.csv",
    ),
    extra_case(
        "replay-mf4-without-asammdf",
        "asammdf",
        ("replay", "{tmp}/x.mf4"),
        files(**{"x.mf4": b"MDF     4.10    " + bytes(48)}),
    ),
    # flags named in their messages; nothing created by a refused command
    Case(
        "simulate-negative-mass",
        ("simulate", "cycle", "--mass-kg", "-5", "-o", "{tmp}/x.log"),
        files(),
        EX_USAGE,
        ("--mass-kg: Expected a mass between",),
        not_created=("x.log", "x.truth.csv"),
    ),
    Case(
        "demo-negative-mass",
        ("demo", "--mass-kg", "-5"),
        files(),
        EX_USAGE,
        ("--mass-kg: Expected a mass between",),
    ),
    # vlsd run on a development machine: what to do instead, in the one line
    Case(
        "run-state-folder-missing",
        ("run", "--config", "{tmp}/vlsd.yaml"),
        state_folder_missing,
        EX_CONFIG,
        ("does not exist", "--state-file none", "-i virtual", "vlsd demo"),
        not_created=("var",),
    ),
    *(
        [
            Case(
                "run-without-socketcan",
                ("run", "-i", "socketcan", "-c", "can0", "--state-file", "none"),
                files(),
                1,
                ("no SocketCAN", "-i virtual", "vlsd demo"),
            )
        ]
        if without_socketcan()
        else []
    ),
    # state files: set aside, never fatal
    state_case("state-400-digits", long_mass()),
    state_case("state-nested-100k", deep_json()),
    state_case("state-1e300", b'{"mass_kg": 1e300}'),
    state_case("state-nan", b'{"mass_kg": NaN}'),
    # configuration: exit 78, one line
    config_case(
        "config-list-as-key",
        files(**{"vlsd.yaml": "? [a, b]\n: 1\n"}),
        "expected a name as each key",
        "a list",
    ),
    config_case(
        "config-dev-zero",
        files(**{"vlsd.yaml": "->/dev/zero"}),
        f"at most {MAX_CONFIG_BYTES // 1024} KiB",
    ),
    config_case(
        "config-100-MB",
        files(**{"vlsd.yaml": f"sparse:{100 * 1024 * 1024}"}),
        f"at most {MAX_CONFIG_BYTES // 1024} KiB",
    ),
    config_case("config-unknown-key", files(**{"vlsd.yaml": "bus: {chanel: can1}\n"}), "chanel"),
    config_case(
        "config-key-twice",
        files(**{"vlsd.yaml": "log_level: info\nlog_level: debug\n"}),
        "expected each key once",
    ),
]


# `python -m vlsd` with some modules made unimportable, as when an extra is not installed
BLOCKED_RUN = """
import sys
for name in sys.argv[1].split(","):
    sys.modules[name] = None
from vlsd.cli import main
sys.exit(main(sys.argv[2:]))
"""


def vlsd(
    argv: list[str], cwd: Path, stdin: str | None, blocked: tuple[str, ...] = ()
) -> subprocess.CompletedProcess[str]:
    """The command in a fresh process whose temporary files go to `cwd` (so that what it leaves
    there is seen)."""
    cmd = [sys.executable, "-c", BLOCKED_RUN, ",".join(blocked)] if blocked else [
        sys.executable, "-m", "vlsd"
    ]  # fmt: skip
    return subprocess.run(
        [*cmd, *argv],
        cwd=cwd,
        input=stdin if stdin is not None else "",
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "TMPDIR": str(cwd)},
    )


def daemon(argv: list[str], cwd: Path) -> tuple[int, str]:
    """Start `vlsd run`, wait for its first address claim, stop it with SIGTERM."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlsd", *argv],
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    err = []
    for line in proc.stderr:
        err.append(line)
        if "claimed" in line or "Traceback" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=60)
    return proc.returncode, "".join(err) + rest


def summary(stdout: str) -> dict[str, object]:
    last = json.loads(stdout.strip().splitlines()[-1])
    assert last["summary"] is True
    return dict(last)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(tmp_path: Path, case: Case) -> None:
    case.setup(tmp_path)
    before = {name: (tmp_path / name).read_bytes() for name in case.untouched}
    kept = (tmp_path / case.set_aside).read_bytes() if case.set_aside else b""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in case.argv]
    if case.daemon:
        code, err = daemon(argv, tmp_path)
        stdout = ""
    else:
        done = vlsd(argv, tmp_path, case.stdin, case.blocked)
        code, err, stdout = done.returncode, done.stderr, done.stdout
    assert "Traceback" not in err, err
    assert code == case.code, err
    for word in case.words:
        assert word in (stdout if case.in_stdout else err), err
    if case.code != 0:
        lines = [line for line in err.splitlines() if line.startswith("error:")]
        assert len(lines) == 1, err
        assert "allow_pickle" not in err
    if case.frames is not None:
        assert summary(stdout)["frames"] == case.frames
    for key, n in case.counts:
        assert summary(stdout)[key] == n, key
    for name in case.not_created:
        assert not (tmp_path / name).exists(), name
    assert not list(tmp_path.glob("vlsd-demo-*"))  # the demo's state folder, removed
    if case.absent is not None:
        assert case.absent not in err, err
    for name, data in before.items():
        assert (tmp_path / name).read_bytes() == data, name
    if case.set_aside:
        assert not (tmp_path / case.set_aside).exists()
        assert (tmp_path / f"{case.set_aside}.bad").read_bytes() == kept
        assert not list(tmp_path.glob(f".{case.set_aside}.*.tmp"))  # a kill's leftovers
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]  # no half-written file
