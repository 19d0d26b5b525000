"""A whole log as arrays: timestamps, identifiers, payloads, and their signals decoded at once.

`read_frames` gives the frames of a log in file order as `Frames` (one row per message, what
`vlsd.logs.read_log` yields, with the same counts in `stats`). candump `-L` text is parsed with
array operations: the file is read into one byte array, its lines found by their newlines, and
each field (time, identifier, payload) gathered by position and converted by lookup tables. A
line this parse does not take for certain (leading blanks, CAN FD, remote or error frames,
anything unusual) goes through `vlsd.logs`' own line parser, so both read every line alike.
Other formats are read by `read_log` and put into arrays frame by frame (no faster than it).

Vector BLF and ASC are read by `vlsd.bulk.blf` and `vlsd.bulk.asc` where they can be (python-can's
readers otherwise).

`decode` turns the payloads of many frames of one group into one array per signal with
integer bit operations on the payload as a 64-bit little-endian word: the same fields, scales
and "not available" limits as `vlsd.j1939.codec.Codec.decode_payload` (NaN where it gives None).
"""

from __future__ import annotations

import gzip
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from vlsd.bulk.asc import read_asc
from vlsd.bulk.blf import read_blf
from vlsd.bulk.text import (
    BLANK_OR_ODD,
    MAX_EXACT,
    SPACE,
    any_set,
    decimal,
    hex_bytes,
    not_digits,
    read_layouts,
)
from vlsd.errors import DataError
from vlsd.j1939.codec import Group
from vlsd.logs import CAN_ERR_FLAG, MAX_ABS_TIMESTAMP_S, _read_candump_l, log_format, read_log

DATA_WIDTH = 8  # payload bytes kept in `Frames.data` (longer CAN FD payloads: `Frames.long`)
KIND_J1939 = 0  # an extended data frame: what the pipeline takes
KIND_ERROR = 1  # an error frame
KIND_OTHER = 2  # an 11-bit or remote frame (not J1939)


@dataclass
class Frames:
    """Messages of a log, one row each, in file order."""

    t: np.ndarray  # float64 timestamps, s
    can_id: np.ndarray  # int64 identifiers (flags removed)
    data: np.ndarray  # uint8 (n, DATA_WIDTH) payloads, 0xFF past each frame's length
    length: np.ndarray  # int64 payload lengths (remote frames: 0)
    kind: np.ndarray  # uint8: KIND_J1939, KIND_ERROR or KIND_OTHER
    long: dict[int, bytes] = field(default_factory=dict)  # row -> payload longer than 8 bytes

    def __len__(self) -> int:
        return len(self.t)

    def payload(self, row: int) -> bytes:
        """One frame's payload as the reader gave it."""
        long = self.long.get(row)
        if long is not None:
            return long
        return self.data[row, : self.length[row]].tobytes()


def _from_rows(rows: list[tuple[float, int, bytes, int]]) -> Frames:
    """Frames from (t, can_id, payload, kind) tuples."""
    n = len(rows)
    data = np.full((n, DATA_WIDTH), 0xFF, dtype=np.uint8)
    length = np.zeros(n, dtype=np.int64)
    long: dict[int, bytes] = {}
    for k, (_, _, payload, _) in enumerate(rows):
        size = len(payload)
        length[k] = size
        data[k, : min(size, DATA_WIDTH)] = np.frombuffer(payload[:DATA_WIDTH], dtype=np.uint8)
        if size > DATA_WIDTH:
            long[k] = payload
    return Frames(
        np.array([r[0] for r in rows], dtype=np.float64),
        np.array([r[1] for r in rows], dtype=np.int64),
        data,
        length,
        np.array([r[3] for r in rows], dtype=np.uint8),
        long,
    )


def _row(msg: can.Message) -> tuple[float, int, bytes, int]:
    if msg.is_error_frame:
        kind = KIND_ERROR
    elif not msg.is_extended_id or msg.is_remote_frame:
        kind = KIND_OTHER
    else:
        kind = KIND_J1939
    return msg.timestamp, msg.arbitration_id, bytes(msg.data), kind


def _concat(parts: list[Frames]) -> Frames:
    if len(parts) == 1:
        return parts[0]
    long: dict[int, bytes] = {}
    base = 0
    for p in parts:
        long.update({base + k: v for k, v in p.long.items()})
        base += len(p)
    return Frames(
        np.concatenate([p.t for p in parts]),
        np.concatenate([p.can_id for p in parts]),
        np.concatenate([p.data for p in parts]),
        np.concatenate([p.length for p in parts]),
        np.concatenate([p.kind for p in parts]),
        long,
    )


def _template(line: bytes) -> tuple[int, int, int, int, int, int] | None:
    """Where the fields of this candump -L line sit: (dot, close, id space, hash, data end,
    content end), or None for a line the arrays do not take (the line parser reads it)."""
    text = line.rstrip(b" \t\r\v\f")
    close = text.find(b")")
    hash_ = text.find(b"#")
    dot = text.find(b".")
    if not text.startswith(b"(") or not 1 < dot < close < hash_:
        return None
    id_space = text.rfind(b" ", 0, hash_)
    data_end = text.find(b" ", hash_)
    data_end = len(text) if data_end < 0 else data_end
    id_len, data_len = hash_ - id_space - 1, data_end - hash_ - 1
    if text[close + 1 : close + 2] != b" " or id_space <= close + 1 or not 1 <= id_len <= 8:
        return None
    if data_len % 2 or data_len > 2 * DATA_WIDTH or dot - 1 > 16 or close - dot - 1 > 15:
        return None
    return dot, close, id_space, hash_, data_end, len(text)


Parsed = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _by_template(rows: np.ndarray, tpl: tuple[int, int, int, int, int, int]) -> Parsed:
    """Lines of one length read by one layout (`rows`: (n, line length) bytes): (ok, t,
    can_id, data, length); `ok` is False where a line does not fit the layout."""
    dot, close, id_space, hash_, data_end, end = tpl
    n = len(rows)
    ok = (rows[:, 0] == ord("(")) & (rows[:, dot] == ord(".")) & (rows[:, close] == ord(")"))
    ok &= (rows[:, close + 1] == ord(" ")) & (rows[:, id_space] == ord(" "))
    ok &= rows[:, hash_] == ord("#")
    if data_end < end:
        ok &= rows[:, data_end] == ord(" ")
    elif end < rows.shape[1]:
        ok &= SPACE[rows[:, end]]
    ok &= ~any_set(BLANK_OR_ODD[rows[:, close + 2 : id_space]])  # one word, nothing odd
    # time = (whole * 10^d + frac) / 10^d: exact integers below 2^53, so the one rounding of
    # the division gives what float() gives for the decimal text
    digits = np.concatenate([rows[:, 1:dot], rows[:, dot + 1 : close]], axis=1) - np.uint8(48)
    ok &= ~not_digits(digits)
    numerator = decimal(digits)
    ok &= numerator < MAX_EXACT
    t = numerator.astype(np.float64) / 10.0 ** (close - dot - 1)
    id_len = hash_ - id_space - 1
    hex_id = np.full((n, 8), ord("0"), dtype=np.uint8)  # the identifier, zeros before
    hex_id[:, 8 - id_len :] = rows[:, id_space + 1 : hash_]
    id_bytes, bad = hex_bytes(hex_id)
    ok &= ~bad
    can_id = id_bytes.view(">u4")[:, 0].astype(np.int64)
    ok &= (can_id & CAN_ERR_FLAG) == 0  # error frames: the line parser
    nbytes = (data_end - hash_ - 1) // 2
    data = np.full((n, DATA_WIDTH), 0xFF, dtype=np.uint8)
    data[:, :nbytes], bad = hex_bytes(rows[:, hash_ + 1 : data_end])
    ok &= ~bad
    return ok, t, can_id, data, np.full(n, nbytes, dtype=np.int64)


def _parse_candump_l(buf: np.ndarray, counts: Counter[str]) -> Frames:
    """candump -L lines in `buf`: lines of the usual layouts by arrays (grouped by length and
    layout), the others by the line parser of `vlsd.logs`, each frame in its line's place."""
    lines = read_layouts(buf, _template, _by_template)
    parts: list[Frames] = []
    lines_of: list[np.ndarray] = []
    for taken, tpl, (t, can_id, data, length) in lines.taken:
        kind = KIND_J1939 if tpl[3] - tpl[2] - 1 > 3 else KIND_OTHER
        parts.append(Frames(t, can_id, data, length, np.full(len(t), kind, np.uint8)))
        lines_of.append(taken)
    rows_slow: list[tuple[float, int, bytes, int]] = []
    line_slow: list[int] = []
    for k in lines.left.tolist():
        for msg in _read_candump_l([lines.line(k)], counts):
            rows_slow.append(_row(msg))
            line_slow.append(k)
    if rows_slow:
        parts.append(_from_rows(rows_slow))
        lines_of.append(np.array(line_slow, dtype=np.int64))
    if not parts:
        return _from_rows([])
    if len(parts) == 1 and len(lines_of[0]) == len(lines.starts):  # one layout, in order
        return parts[0]
    return _take(_concat(parts), np.argsort(np.concatenate(lines_of), kind="stable"))


def _take(frames: Frames, rows: np.ndarray) -> Frames:
    """The frames at `rows`, in that order."""
    where: dict[int, int] = {}
    if frames.long:
        where = {old: new for new, old in enumerate(rows.tolist()) if old in frames.long}
    return Frames(
        frames.t[rows],
        frames.can_id[rows],
        frames.data[rows],
        frames.length[rows],
        frames.kind[rows],
        {new: frames.long[old] for old, new in where.items()},
    )


BLOCK_BYTES = 32 << 20  # text parsed at a time (about 600,000 candump lines)


def _blocks(path: Path) -> Iterator[bytes]:
    """The file (gunzipped) in blocks of whole lines."""
    with open(path, "rb") as f:
        head = f.read(2)
    opener: Any = gzip.open if head == b"\x1f\x8b" else open
    with opener(path, "rb") as f:
        rest = b""
        while block := f.read(BLOCK_BYTES):
            text = rest + block
            cut = text.rfind(b"\n") + 1
            rest = text[cut:]
            if cut:
                yield text[:cut]
        if rest:
            yield rest


def read_frames(path: str | Path, stats: Counter[str] | None = None) -> tuple[Frames, str]:
    """The messages of a log as arrays, and its format (`vlsd.logs.log_format`). `stats` gets
    what `read_log` counts: `frames`, `bad_lines`, `bad_timestamps`, ... candump -L is parsed a
    block at a time, so only the arrays stay (about 40 bytes a frame)."""
    counts: Counter[str] = stats if stats is not None else Counter()
    fmt = log_format(path)
    p = Path(path)
    readers = {".blf": read_blf, ".asc": read_asc}
    arrays = readers[fmt](p) if fmt in readers and p.is_file() else None
    if arrays is not None:
        t, can_id, data, length, j1939 = arrays
        kind = np.where(j1939, KIND_J1939, KIND_OTHER).astype(np.uint8)
        frames = Frames(t, can_id, data, length, kind)
    elif fmt != "candump-l" or not p.is_file():
        frames = _from_rows([_row(m) for m in read_log(path, counts)])
        return frames, fmt
    else:
        try:
            blocks = (np.frombuffer(b, dtype=np.uint8) for b in _blocks(p))
            parts = [_parse_candump_l(b, counts) for b in blocks]
        except (OSError, EOFError) as exc:
            raise DataError(f"log {path}: cannot read ({str(exc).splitlines()[0]})") from None
        frames = _concat(parts) if parts else _from_rows([])
    good = np.isfinite(frames.t) & (np.abs(frames.t) <= MAX_ABS_TIMESTAMP_S)
    if not good.all():
        counts["bad_timestamps"] += int((~good).sum())
        frames = _take(frames, np.flatnonzero(good))
    counts["frames"] += len(frames)
    return frames, fmt


def decode(group: Group, data: np.ndarray) -> dict[str, np.ndarray]:
    """The fields of a single-frame group (its fields within 8 bytes) in each payload row
    (uint8 (n, 8), 0xFF past the frame's end), in its features' units; NaN where the raw value
    is "not available" or an error."""
    words = np.ascontiguousarray(data[:, :DATA_WIDTH]).view("<u8")[:, 0]
    out: dict[str, np.ndarray] = {}
    for f in group.fields:
        if f.start + f.length > 8 * DATA_WIDTH:
            raise ValueError(
                f"Expected a single-frame group, but {group.name}.{f.feature} lies past byte 8."
            )
        raw = (words >> np.uint64(f.start)) & np.uint64(f.mask)
        value = raw.astype(np.float64) * f.scale + f.offset
        out[f.feature] = np.where(raw <= f.max_valid, value, math.nan)
    return out


__all__ = [
    "DATA_WIDTH",
    "KIND_ERROR",
    "KIND_J1939",
    "KIND_OTHER",
    "Frames",
    "decode",
    "read_frames",
]
