"""Reading logs: every format round trips, candump's default format, garbage, real captures."""

from __future__ import annotations

import gzip
import io
import logging
import os
import sys
import threading
import tracemalloc
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest
from support import REAL_LOGS_DIR

from vlsd.errors import DataError
from vlsd.logs import log_format, read_log

REAL = REAL_LOGS_DIR


def messages() -> list[can.Message]:
    return [
        can.Message(
            timestamp=1765000000.0 + 0.0125 * i,
            arbitration_id=(0x18FEF100, 0x0CF00400, 0x18F00503)[i % 3] | (i % 7),
            is_extended_id=True,
            data=bytes((i * 17 + k) % 256 for k in range(8)),
            channel="can0",
        )
        for i in range(40)
    ]


def same_frames(a: list[can.Message], b: list[can.Message], tol_s: float = 1e-6) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert abs(x.timestamp - y.timestamp) <= tol_s
        assert (x.arbitration_id, x.is_extended_id, bytes(x.data)) == (
            y.arbitration_id,
            y.is_extended_id,
            bytes(y.data),
        )


@pytest.mark.parametrize(
    "suffix", [".log", ".asc", ".blf", ".trc", ".mf4", ".csv", ".db", ".log.gz", ".asc.gz"]
)
def test_round_trip_through_python_can_writers(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"x{suffix}"
    sent = messages()
    with can.Logger(str(path)) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    stats: Counter[str] = Counter()
    got = list(read_log(path, stats))
    same_frames(sent, got)
    assert stats["frames"] == len(sent)
    assert stats["bad_lines"] == 0


def candump_default(sent: list[can.Message], stamp: str = "float") -> str:
    lines = []
    for m in sent:
        t = f"({m.timestamp:.6f})" if stamp == "float" else ""
        data = " ".join(f"{b:02X}" for b in m.data)
        lines.append(f"{t}  can0  {m.arbitration_id:08X}   [{len(m.data)}]  {data}")
    return "\n".join(lines) + "\n"


def test_candump_default_format(tmp_path: Path) -> None:
    sent = messages()
    path = tmp_path / "screen.log"
    path.write_text(candump_default(sent))
    assert log_format(path) == "candump-default"
    got = list(read_log(path))
    same_frames(sent, got)
    assert got[0].channel == "can0"


def test_candump_default_with_ascii_column_and_date_stamps(tmp_path: Path) -> None:
    path = tmp_path / "screen.txt"
    path.write_text(
        "(2025-12-06 05:46:40.000000)  can0  18FEF100   [8]  31 30 30 2E 35 20 46 4D   '100.5 FM'\n"
        "(2025-12-06 05:46:40.500000)  can0  123   [2]  01 02\n"
        "(2025-12-06 05:46:41.000000)  can0  18EA00FE   [0]  remote request\n"
    )
    got = list(read_log(path))
    assert [m.arbitration_id for m in got] == [0x18FEF100, 0x123, 0x18EA00FE]
    assert bytes(got[0].data) == b"100.5 FM"
    assert [m.is_extended_id for m in got] == [True, False, True]
    assert got[2].is_remote_frame
    assert got[1].timestamp - got[0].timestamp == pytest.approx(0.5)


def test_candump_default_without_timestamps_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "screen.log"
    path.write_text(candump_default(messages(), stamp="none"))
    with pytest.raises(DataError, match="expected timestamps"):
        list(read_log(path))


def test_candump_l_special_frames(tmp_path: Path) -> None:
    path = tmp_path / "special.log"
    path.write_text(
        "(1.000000) can0 18FEF100#0011223344556677 R\n"
        "(1.100000) vcan1 123#R\n"
        "(1.200000) can0 20000080#0000000000000000\n"  # error frame (CAN_ERR_FLAG in the id)
        "(1.300000) can0 18FEF100##3DEADBEEF\n"  # CAN FD, flags 3
        "(1.400000) can0 18FEF100#00 T\n"
    )
    got = list(read_log(path))
    assert len(got) == 5
    assert got[1].is_remote_frame and not got[1].is_extended_id and got[1].channel == "vcan1"
    assert got[2].is_error_frame
    assert got[3].is_fd and got[3].bitrate_switch and bytes(got[3].data) == b"\xde\xad\xbe\xef"
    assert not got[4].is_rx and got[0].is_rx


def test_garbage_lines_are_counted_not_fatal(tmp_path: Path) -> None:
    sent = messages()
    lines = [
        f"({m.timestamp:.6f}) can0 {m.arbitration_id:08X}#{m.data.hex().upper()} R" for m in sent
    ]
    lines[3] = "(1765000000.1 can0 18FEF100#00"  # no closing parenthesis
    lines[7] = "(1765000000.2) can0 18FEF100#0G1122"  # not hex
    lines[9] = "\x00\x00\x00 rubbish"
    lines.insert(12, "")  # blank lines are not garbage
    path = tmp_path / "dirty.log"
    path.write_text("\n".join(lines) + "\n")
    stats: Counter[str] = Counter()
    got = list(read_log(path, stats))
    assert stats["bad_lines"] == 3
    assert stats["frames"] == len(sent) - 3
    same_frames([m for k, m in enumerate(sent) if k not in (3, 7, 9)], got)


def test_asc_content_under_a_log_suffix(tmp_path: Path) -> None:
    sent = messages()
    asc = tmp_path / "x.asc"
    with can.Logger(str(asc)) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    renamed = tmp_path / "x.log.gz"
    with gzip.open(renamed, "wb") as out:
        out.write(asc.read_bytes())
    assert log_format(renamed) == ".asc"
    same_frames(sent, list(read_log(renamed)))


def test_unknown_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"x\.pcap: no such file"):
        read_log(tmp_path / "x.pcap")
    with pytest.raises(DataError, match="is a directory"):
        read_log(tmp_path)
    with pytest.raises(DataError, match="no such file"):
        read_log(tmp_path / "absent.blf")
    text = tmp_path / "notes.log"
    text.write_text("hello\nthis is not a CAN log\n")
    with pytest.raises(DataError, match="expected a CAN log .* match none"):
        read_log(text)
    blf = tmp_path / "fake.blf"
    blf.write_bytes(b"not a blf file at all" * 10)
    with pytest.raises(DataError, match=r"fake\.blf: not readable as \.blf"):
        list(read_log(blf))


def test_truncated_binary_log_stops_with_a_count(tmp_path: Path) -> None:
    sent = messages() * 50
    blf = tmp_path / "x.blf"
    with can.Logger(str(blf)) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    cut = tmp_path / "cut.blf"
    data = blf.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    stats: Counter[str] = Counter()
    got = list(read_log(cut, stats))  # never raises once frames came
    assert 0 < len(got) < len(sent)
    assert stats["frames"] == len(got)


@pytest.mark.skipif(not (REAL / "css-j1939-stationary-186s.MF4").exists(), reason="no capture")
def test_real_log_and_mf4_hold_the_frames_asammdf_finds_in_the_mf4() -> None:
    """The shipped .log was converted from the .MF4 by python-can, whose MF4 reader read_log
    uses: both are checked against the raw CAN_DataFrame records asammdf reads from the file."""
    import asammdf

    mdf = asammdf.MDF(str(REAL / "css-j1939-stationary-186s.MF4"))
    raw = {f: mdf.get(f"CAN_DataFrame.{f}") for f in ("ID", "IDE", "DataLength", "DataBytes")}
    channels = mdf.get("CAN_DataFrame.BusChannel").samples
    t0 = mdf.start_time.timestamp()
    records = [
        can.Message(
            timestamp=t0 + float(t),
            arbitration_id=int(can_id),
            is_extended_id=bool(ide),
            data=bytes(payload[:length]),
        )
        for t, can_id, ide, length, payload in zip(
            raw["ID"].timestamps, *(raw[f].samples for f in raw), strict=True
        )
    ]
    from_log = list(read_log(REAL / "css-j1939-stationary-186s.log"))
    from_mf4 = list(read_log(REAL / "css-j1939-stationary-186s.MF4"))  # upper-case suffix
    assert len(records) == 1815
    same_frames(from_mf4, records)
    same_frames(from_log, records)
    assert [m.channel for m in from_log] == [f"can{c}" for c in channels]


def write_candump_l(path: Path, sent: list[can.Message]) -> None:
    with can.Logger(str(path.with_suffix(".log"))) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    if path.suffix != ".log":
        path.with_suffix(".log").rename(path)


@pytest.mark.parametrize("name", ["x.candump", "capture", "x.LOG.txt"])
def test_candump_recognised_by_content_whatever_the_name(tmp_path: Path, name: str) -> None:
    sent = messages()
    write_candump_l(tmp_path / name, sent)
    assert log_format(tmp_path / name) == "candump-l"
    same_frames(sent, list(read_log(tmp_path / name)))


@pytest.mark.parametrize(("suffix", "fmt"), [(".blf", ".blf"), (".asc", ".asc"), (".trc", ".trc")])
def test_binary_and_text_formats_recognised_under_another_name(
    tmp_path: Path, suffix: str, fmt: str
) -> None:
    sent = messages()
    real = tmp_path / f"x{suffix}"
    with can.Logger(str(real)) as writer:
        for msg in sent:
            writer.on_message_received(msg)
    renamed = tmp_path / "capture.bin"
    with gzip.open(renamed, "wb") as out:  # compressed, and no .gz in the name
        out.write(real.read_bytes())
    assert log_format(renamed) == fmt
    same_frames(sent, list(read_log(renamed)), tol_s=1e-3)


class Pipe:
    """A standard input that records how many lines were taken from it."""

    def __init__(self, lines: list[str]) -> None:
        self.lines = iter(lines)
        self.taken = 0

    def readline(self, size: int = -1) -> str:
        line = next(self.lines, "")
        self.taken += bool(line)
        return line


def test_standard_input_is_read_as_it_arrives(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sent = messages()
    write_candump_l(tmp_path / "x.log", sent)
    pipe = Pipe((tmp_path / "x.log").read_text().splitlines(keepends=True))
    monkeypatch.setattr(sys, "stdin", pipe)
    assert log_format("-") == "candump-l"
    frames = read_log("-")
    first = next(frames)
    assert pipe.taken == 1  # live: one line in, one frame out
    same_frames(sent, [first, *frames])


def test_standard_input_refuses_what_is_not_candump(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "stdin", io.StringIO("date Mon Dec 1 10:00:00 2025\nbase hex\n"))
    with pytest.raises(DataError, match="standard input: expected candump text"):
        read_log("-")


def test_truth_csv_given_as_a_log(tmp_path: Path) -> None:
    truth = tmp_path / "x.truth.csv"
    truth.write_text("t_s,run_t_s,mass_kg,speed_mps\n1765000000.0,0.0,9000.0,0.0\n")
    with pytest.raises(DataError, match="is a truth CSV written by vlsd simulate; give the log"):
        read_log(truth)


@pytest.mark.parametrize("stamp", ["nan", "inf", "1e400", "-inf", "1e300"])
def test_non_finite_or_absurd_timestamps_are_counted_and_dropped(
    tmp_path: Path, stamp: str
) -> None:
    sent = messages()
    path = tmp_path / "x.log"
    write_candump_l(path, sent)
    lines = path.read_text().splitlines(keepends=True)
    lines[0] = f"({stamp}) can0 18FEF100#0011223344556677 R\n"  # the very first frame
    lines[5] = f"({stamp}) can0 18FEF100#0011223344556677 R\n"
    path.write_text("".join(lines))
    stats: Counter[str] = Counter()
    got = list(read_log(path, stats))
    assert stats["bad_timestamps"] == 2
    same_frames([m for k, m in enumerate(sent) if k not in (0, 5)], got)


TRC_WITH_BUS_ERRORS = """\
;$FILEVERSION=2.1
;$STARTTIME=45000.5
;$COLUMNS=N,O,T,B,I,d,R,L,D
;
      1         0.100 DT 1 18FEF100 Rx - 8  00 11 22 33 44 55 66 77
      2         0.200 ER 1 - Rx - 5  00 02 00 00 00
      3         0.300 DT 1 18FEF100 Rx - 8  00 11 22 33 44 55 66 78
      4         0.400 ER 1 - Rx - 5  00 02 00 00 00
      5         0.500 ST 1 - Rx - 4  00 00 00 08
"""


def test_trc_bus_error_records_are_counted_not_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "x.trc"
    path.write_text(TRC_WITH_BUS_ERRORS)
    stats: Counter[str] = Counter()
    with caplog.at_level(logging.INFO):
        got = list(read_log(path, stats))
    assert [bytes(m.data)[-1] for m in got] == [0x77, 0x78]
    assert stats["bus_errors"] == 3
    assert not [r for r in caplog.records if r.name.startswith("can.")]
    assert not logging.getLogger("can.io.trc").filters  # the filter goes with the reader


def pipe_of(chunks: list[bytes]) -> tuple[io.TextIOWrapper, threading.Thread]:
    """A real pipe, read as strict UTF-8 text, that a thread fills with `chunks` (stopping if
    the reader goes away)."""
    read_fd, write_fd = os.pipe()

    def fill() -> None:
        with open(write_fd, "wb") as out:
            try:
                for chunk in chunks:
                    out.write(chunk)
            except BrokenPipeError:
                pass

    writer = threading.Thread(target=fill, daemon=True)
    writer.start()
    return io.TextIOWrapper(open(read_fd, "rb"), encoding="utf-8", errors="strict"), writer


@contextmanager
def peak_memory() -> Iterator[list[int]]:
    """The peak of Python's allocations in the block, in bytes (appended on leaving it)."""
    peak: list[int] = []
    tracemalloc.start()
    try:
        yield peak
    finally:
        peak.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()


MIB_OF_ZEROS = [bytes(1 << 20)] * 10  # 10 MiB, no line end


def test_binary_standard_input_is_refused_without_holding_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    stdin, writer = pipe_of(MIB_OF_ZEROS)
    monkeypatch.setattr(sys, "stdin", stdin)

    with (
        peak_memory() as peak,
        pytest.raises(DataError, match="standard input: expected a CAN log .* longer than"),
    ):
        read_log("-")
    assert peak[0] < 2 << 20  # a line is read 64 Ki characters at a time
    stdin.close()
    writer.join(10.0)


def test_binary_garbage_between_frames_is_one_bad_line_read_past(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After the first lines, standard input and a file alike: 10 MiB of zeros and invalid
    UTF-8 with no line end count as one bad line, and the frames after it are read."""
    sent = messages()
    write_candump_l(tmp_path / "x.log", sent)
    text = (tmp_path / "x.log").read_bytes()
    chunks = [text, *MIB_OF_ZEROS, b"\xff\xfe" * 1000, b"\n", text]
    (tmp_path / "dirty.log").write_bytes(b"".join(chunks))
    stdin, writer = pipe_of(chunks)
    monkeypatch.setattr(sys, "stdin", stdin)
    for path in ("-", tmp_path / "dirty.log"):
        stats: Counter[str] = Counter()
        with peak_memory() as peak:
            got = list(read_log(path, stats))
        assert peak[0] < 2 << 20
        assert stats["bad_lines"] == 1
        same_frames(sent + sent, got)
    writer.join(10.0)
