"""Reading CAN logs: one iterator of `can.Message` whatever the file's format or name.

The format is recognised by content, never by the name alone (gzip-compressed files too):

    candump -L    `(t) can0 18FEF100#0011..` (what candump -L/-l and python-can write)
    candump       the default screen format with a timestamp, `(t) can0 18FEF100 [8] 00 11 ..`
                  (-ta/-tz/-tA; python-can has no reader for it)
    .asc .trc     Vector ASC (`date`/`base` header) and PEAK TRC (`;` header), text
    .blf .mf4 .db Vector BLF (`LOGG`), ASAM MDF4 (`MDF     `, needs asammdf), python-can's SQLite
    .csv          python-can's CSV (`timestamp,arbitration_id,...`)

A file whose content fits none of these is read by its suffix's python-can reader, if it has
one. The path `-` is standard input, read as it arrives (candump text only), so
`candump -L can0 | vlsd replay -` runs live; a FIFO or character device given by its path
(`vlsd replay <(candump -L can0)`) is read the same way, once.

The candump variants are parsed here (a plain split is about twice as fast as python-can's `-L`
reader, which is the cost that bounds replay). `stats` counts what is skipped, never raised:
`bad_lines` (text that fits no frame pattern), `bad_timestamps` (frames whose time is not finite
or beyond `MAX_ABS_TIMESTAMP_S`, dropped), `bus_errors` (PEAK TRC bus-error and status records,
which python-can drops) and `read_errors` (a binary reader that broke after some frames: the
iteration ends there with a warning, so a truncated capture replays up to where it breaks). A
file that cannot be opened or whose format is unknown raises `DataError` (one line).

No text line is held whole past `MAX_LINE` characters (binary data may have no line end at all,
`vlsd replay - < /dev/zero`): among the lines that tell the format such a line is refused at
once (not a log), after them it is one of the `bad_lines`, read past in pieces that long.
"""

from __future__ import annotations

import datetime
import gzip
import importlib.util
import io
import logging
import math
import os
import re
import stat
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import ExitStack
from itertools import chain
from pathlib import Path
from typing import IO, Any, TextIO, cast

import can

from vlsd.errors import DataError

log = logging.getLogger(__name__)

CAN_ERR_FLAG = 0x20000000  # linux/can.h: error frame
CAN_RTR_FLAG = 0x40000000
CAN_EFF_MASK = 0x1FFFFFFF

PYTHON_CAN_SUFFIXES = (".asc", ".blf", ".trc", ".mf4", ".csv", ".db")
TEXT_SUFFIXES = (".log", ".txt")
SUFFIXES = TEXT_SUFFIXES + PYTHON_CAN_SUFFIXES
SNIFF_LINES = 200  # non-empty lines looked at to tell the text formats apart
STDIN = "-"
# Characters of a text line read at most. A candump -L line of a 64-byte CAN FD frame is about
# 170, an ASC or TRC line shorter still.
MAX_LINE = 64 * 1024
# Frames stamped further than this from 1970 (about the year 2286) are dropped: no logger writes
# them, and the pipeline's arithmetic on such times would be meaningless.
MAX_ABS_TIMESTAMP_S = 1e10
_GZIP_MAGIC = b"\x1f\x8b"
_BINARY_MAGIC = ((b"LOGG", ".blf"), (b"MDF     ", ".mf4"), (b"SQLite format 3\x00", ".db"))

# candump -L:  (1622547830.084000) can1 0CF00300#FFFE00FFFFFF00FF R
_CANDUMP_L = re.compile(r"^\s*\(\s*[-+.\w]+\)\s+\S+\s+[0-9A-Fa-f]{1,8}##?[0-9A-Fa-fR]*")
# candump default, timestamp optional (-ta / -tz / -tA):
#   (1622547830.084000)  can1  0CF00300   [8]  FF FE 00 FF FF FF 00 FF
#   can1  0CF00300   [8]  FF FE 00 FF FF FF 00 FF
#   (2021-06-01 12:23:50.084000)  can1  0CF00300   [8]  ...
_CANDUMP_DEFAULT = re.compile(
    r"^\s*(?:\((?P<ts>[^)]*)\)\s+)?(?P<channel>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})\s+"
    r"\[(?P<dlc>\d{1,2})\]\s*(?P<data>remote request|(?:[0-9A-Fa-f]{2}(?:\s+|$))*)"
)


class _Stream:
    """Standard input, a FIFO (`vlsd replay <(candump -L can0)`) or a character device: read
    once, as it arrives, its first lines kept once sniffed, so `log_format` and then `read_log`
    see every line once (such a file cannot be opened a second time from its start)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.source: TextIO | None = sys.stdin if name == STDIN else None  # opened on first use
        if isinstance(self.source, io.TextIOWrapper):  # binary garbage: bad lines, no traceback
            self.source.reconfigure(errors="replace")
        self.head: list[str] = []
        self.sniffed = False
        self.fmt: str | None = None  # None: fits no format

    def _open(self) -> TextIO:
        if self.source is None:
            try:
                # kept open from the sniff to the read; `lines` closes it at its end
                self.source = open(self.name, encoding="utf-8", errors="replace")  # noqa: SIM115
            except OSError as exc:
                raise DataError(f"log {self.name}: cannot open ({exc.strerror or exc})") from None
        return self.source

    def sniff(self) -> str:
        if not self.sniffed:
            self.sniffed = True
            lines = _lines(self._open(), self.name)
            self.fmt = _sniff_text(self.name, _peek(lines, self.head))
        if self.fmt is None:
            raise _unknown_text(self.name)
        return self.fmt

    def lines(self, counts: Counter[str]) -> Iterator[str]:
        head, self.head = self.head, []
        source = self._open()
        try:
            yield from chain(head, _lines(source, self.name, counts))
        finally:
            if source is not sys.stdin:
                source.close()
                _streams.pop(self.name, None)


_streams: dict[str, _Stream] = {}


def _stream(path: str) -> _Stream:
    """The one reader of standard input or of this FIFO (a new one when stdin was replaced)."""
    stream = _streams.get(path)
    if stream is None or path == STDIN and stream.source is not sys.stdin:
        stream = _streams[path] = _Stream(path)
    return stream


def _is_stream(path: str) -> bool:
    """Standard input, a FIFO or a character device: what can be read only once."""
    if path == STDIN:
        return True
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)


def log_format(path: str | Path) -> str:
    """The reader for `path`, from its content: 'candump-l', 'candump-default', or a python-can
    suffix ('.asc', '.blf', ...)."""
    if _is_stream(str(path)):
        fmt = _stream(str(path)).sniff()
        if fmt not in ("candump-l", "candump-default"):
            raise DataError(
                f"{_where(str(path))}: expected candump text (candump -L), but got {fmt} "
                "content; give a regular file's path instead"
            )
        return fmt
    p = Path(path)
    if p.is_dir():
        raise DataError(f"log {path}: is a directory; expected one log file")
    if not p.exists():
        raise DataError(f"log {path}: no such file")
    try:
        with open(p, "rb") as f:
            start = f.read(16)
            if start.startswith(_GZIP_MAGIC):
                f.seek(0)
                with gzip.open(f) as z:
                    start = z.read(16)
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise DataError(f"log {path}: cannot read ({_first_line(exc)})") from None
    for magic, binary in _BINARY_MAGIC:
        if start.startswith(magic):
            return binary
    try:
        with _open_text(p) as f:
            text = _sniff_text(str(path), _lines(f, str(path)))
    except (OSError, EOFError) as exc:
        raise DataError(f"log {path}: cannot read ({_first_line(exc)})") from None
    if text is not None:
        return text
    if _real_suffix(p) in PYTHON_CAN_SUFFIXES:
        return _real_suffix(p)  # its reader says what is wrong
    raise _unknown_text(str(path))


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _real_suffix(path: Path) -> str:
    """The format's suffix, lower case, under any .gz."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes.pop()
    return suffixes[-1] if suffixes else ""


def _gz(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(2) == _GZIP_MAGIC


def _open_text(path: Path) -> TextIO:
    try:
        if _gz(path):
            return cast(TextIO, gzip.open(path, "rt", encoding="utf-8", errors="replace"))
        return open(path, encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DataError(f"log {path}: cannot open ({exc.strerror or exc})") from None


def _lines(source: TextIO, name: str, counts: Counter[str] | None = None) -> Iterator[str]:
    """The lines of `source`, none read whole past MAX_LINE characters. A longer one is read
    past in pieces that long and counted in `counts['bad_lines']`; without `counts` (the lines
    that tell the format) it raises DataError: no log has such a line."""
    while line := source.readline(MAX_LINE + 1):
        if len(line) <= MAX_LINE or line.endswith("\n"):
            yield line
            continue
        if counts is None:
            raise DataError(
                f"{_where(name)}: expected a CAN log (text lines), but got a line longer than "
                f"{MAX_LINE} characters (binary data?)"
            )
        counts["bad_lines"] += 1
        while line and not line.endswith("\n"):
            line = source.readline(MAX_LINE + 1)


def _peek(lines: Iterable[str], kept: list[str]) -> Iterator[str]:
    """The lines of `lines`, each also appended to `kept`."""
    for line in lines:
        kept.append(line)
        yield line


def _sniff_text(name: str, lines: Iterable[str]) -> str | None:
    """The text format of the first lines, None if they fit none."""
    seen = 0
    for line in lines:
        text = line.strip()
        if not text:
            continue
        if _CANDUMP_L.match(text):
            return "candump-l"
        if _CANDUMP_DEFAULT.match(text):
            return "candump-default"
        if seen == 0:
            if text.startswith(";"):  # PEAK TRC: `;$FILEVERSION=..` or a `;####` banner
                return ".trc"
            if text.startswith("timestamp,arbitration_id"):
                return ".csv"
            if text.startswith("t_s,") and ",mass_kg," in text:
                raise DataError(
                    f"log {name}: is a truth CSV written by vlsd simulate; give the log beside it"
                )
        if text.startswith(("date ", "base hex", "base dec")):
            return ".asc"
        seen += 1
        if seen >= SNIFF_LINES:
            break
    return None


def _where(name: str) -> str:
    return "standard input" if name == STDIN else f"log {name}"


def _unknown_text(name: str) -> DataError:
    return DataError(
        f"{_where(name)}: expected a CAN log (candump lines such as '(t) can0 18FEF100#0011..', "
        "ASC, BLF, TRC, MF4, CSV), but its first lines match none"
    )


def read_log(path: str | Path, stats: Counter[str] | None = None) -> Iterator[can.Message]:
    """The frames of a log file (`-`: standard input) in file order. `stats` (if given) counts
    `frames` and what was skipped (see the module's notes)."""
    fmt = log_format(path)  # raises before the first frame is asked for
    if fmt == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise DataError(f"log {path}: reading MF4 needs asammdf: pip install 'vlsd[mf4]'")
    counts: Counter[str] = stats if stats is not None else Counter()
    return _frames(str(path), fmt, counts)


def _frames(path: str, fmt: str, counts: Counter[str]) -> Iterator[can.Message]:
    if fmt in ("candump-l", "candump-default"):
        read = _read_candump_l if fmt == "candump-l" else _read_candump_default
        if _is_stream(path):
            source: Iterable[can.Message] = read(_stream(path).lines(counts), counts)
        else:
            source = _from_text_file(Path(path), read, counts)
    else:
        source = _python_can(Path(path), fmt, counts)
    n = 0
    try:
        for msg in source:
            t_s = msg.timestamp
            if not (math.isfinite(t_s) and abs(t_s) <= MAX_ABS_TIMESTAMP_S):
                counts["bad_timestamps"] += 1
                continue
            n += 1
            yield msg
    except DataError:
        raise
    except Exception as exc:  # python-can's readers raise many kinds on broken files
        reason = _first_line(exc)
        if n == 0:
            raise DataError(f"log {path}: not readable as {fmt} ({reason})") from None
        counts["read_errors"] += 1
        log.warning("log %s: reading stopped after %d frames (%s)", path, n, reason)
    finally:
        counts["frames"] += n


def _from_text_file(path: Path, read: Any, counts: Counter[str]) -> Iterator[can.Message]:
    with _open_text(path) as f:
        yield from read(_lines(f, str(path), counts), counts)


class _TrcRecords(logging.Filter):
    """python-can's TRC reader logs one INFO line per record it drops (bus errors, status and
    error-counter changes): count them in `bus_errors` instead, and its unparsable lines in
    `bad_lines`."""

    def __init__(self, counts: Counter[str]) -> None:
        super().__init__()
        self.counts = counts

    def filter(self, record: logging.LogRecord) -> bool:
        text = str(record.msg)
        if text.startswith(("TRCReader: Unsupported type", "TRCReader: Dropping bus info")):
            self.counts["bus_errors"] += 1
            return False
        if text.startswith("TRCReader: Failed to parse"):
            self.counts["bad_lines"] += 1
            return False
        return not text.startswith("TRCReader: No file version")


_READERS: dict[str, Any] = {
    ".asc": can.ASCReader,
    ".trc": can.TRCReader,
    ".csv": can.CSVReader,
    ".blf": can.BLFReader,
    ".mf4": can.MF4Reader,
    ".db": can.SqliteReader,
}


def _python_can(path: Path, fmt: str, counts: Counter[str]) -> Iterator[can.Message]:
    # ASC: absolute times from the header's date, so a simulated log lines up with its truth.
    kwargs: dict[str, Any] = {"relative_timestamp": False} if fmt == ".asc" else {}
    trc_logger = logging.getLogger("can.io.trc")
    records = _TrcRecords(counts)
    with ExitStack() as stack:
        source: str | IO[Any] = str(path)
        if fmt in (".asc", ".trc", ".csv"):
            source = stack.enter_context(_open_text(path))
        elif fmt != ".db" and _gz(path):
            source = cast(IO[bytes], stack.enter_context(gzip.open(path, "rb")))
        trc_logger.addFilter(records)
        stack.callback(trc_logger.removeFilter, records)
        reader = stack.enter_context(_READERS[fmt](source, **kwargs))
        yield from reader


def _message(
    t_s: float,
    channel: str,
    can_id: int,
    extended: bool,
    data: bytes,
    remote: bool = False,
    fd_flags: int | None = None,
    is_rx: bool = True,
) -> can.Message:
    if can_id & CAN_ERR_FLAG:
        return can.Message(
            timestamp=t_s,
            arbitration_id=can_id & CAN_EFF_MASK,
            is_error_frame=True,
            channel=channel,
            data=data,
        )
    return can.Message(
        timestamp=t_s,
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_fd=fd_flags is not None,
        bitrate_switch=bool(fd_flags and fd_flags & 1),
        error_state_indicator=bool(fd_flags and fd_flags & 2),
        dlc=len(data) if not remote else 0,
        data=data,
        channel=channel,
        is_rx=is_rx,
    )


def _read_candump_l(lines: Iterable[str], counts: Counter[str]) -> Iterator[can.Message]:
    """candump -L / -l: `(t) channel id#data [R|T]`, `id#R[dlc]` remote, `id##F data` FD."""
    Message = can.Message
    for line in lines:
        try:
            close = line.index(")")
            t_s = float(line[line.index("(") + 1 : close])
            parts = line[close + 1 :].split()
            channel, frame = parts[0], parts[1]
            id_text, sep, payload = frame.partition("#")
            if not sep or not 1 <= len(id_text) <= 8:
                raise ValueError
            can_id = int(id_text, 16)
            extended = len(id_text) > 3
            is_rx = len(parts) < 3 or parts[2] != "T"
            if payload[:1] == "R":
                yield _message(t_s, channel, can_id, extended, b"", remote=True, is_rx=is_rx)
            elif payload[:1] == "#":
                flags = int(payload[1], 16)
                data = bytes.fromhex(payload[2:])
                yield _message(t_s, channel, can_id, extended, data, False, flags, is_rx)
            elif can_id & CAN_ERR_FLAG:
                yield _message(t_s, channel, can_id, extended, bytes.fromhex(payload))
            else:  # the common case, kept short: this loop bounds replay's speed
                yield Message(
                    timestamp=t_s,
                    arbitration_id=can_id,
                    is_extended_id=extended,
                    data=bytes.fromhex(payload),
                    channel=channel,
                    is_rx=is_rx,
                )
        except (ValueError, IndexError):
            if line.strip():
                counts["bad_lines"] += 1


def _timestamp(text: str | None) -> float:
    if text is None:
        raise DataError(
            "expected timestamps in the candump log (candump -ta, -tz or -tA), but got none"
        )
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        # -tA: (2021-06-01 12:23:50.084000), local time as candump prints it
        return datetime.datetime.fromisoformat(text).timestamp()


def _read_candump_default(lines: Iterable[str], counts: Counter[str]) -> Iterator[can.Message]:
    """candump's screen format, `(t)  channel  id  [dlc]  b0 b1 ..` (timestamp required)."""
    for line in lines:
        m = _CANDUMP_DEFAULT.match(line)
        if m is None:
            if line.strip():
                counts["bad_lines"] += 1
            continue
        try:
            t_s = _timestamp(m.group("ts"))
        except ValueError:
            counts["bad_lines"] += 1
            continue
        id_text = m.group("id")
        can_id = int(id_text, 16)
        data_text = m.group("data")
        remote = data_text == "remote request"
        data = b"" if remote else bytes.fromhex(data_text)
        if not remote and len(data) != int(m.group("dlc")):
            counts["bad_lines"] += 1
            continue
        fd = int(m.group("dlc")) > 8
        msg = _message(
            t_s, m.group("channel"), can_id, len(id_text) > 3, data, remote, 0 if fd else None
        )
        yield msg


__all__ = ["STDIN", "SUFFIXES", "log_format", "read_log"]
