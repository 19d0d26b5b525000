"""Vector ASC read into arrays: the same messages as python-can's `ASCReader` (absolute times,
as `vlsd.logs` reads it), without a Python object per frame.

ASC is text, a line per event; a classic CAN frame's line reads
`<time> <channel> <id>[x] Rx|Tx d <dlc> <byte> ...` (hex, the writers' layout: the fields in
fixed columns for lines of one length). As for candump -L (`vlsd.bulk.frames`), the lines are
grouped by length, each group read by the layout of its first line (where every blank and
every field stands) with array operations, checked character by character.

What the arrays do not read stays python-can's: the header and the lines up to the first frame
(date, base, trigger block: the start time), which its reader reads, with that first frame
checked against it. After that, a line none of the layouts took must be one python-can skips
(not a CAN frame, a trigger block or a start of measurement); anything else (error frames,
remote or CAN FD frames, decimal base, a second trigger block) and `read_asc` gives None: the
caller reads the file with python-can.
"""

from __future__ import annotations

import gzip
import io
import re
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.io.asc import ASC_MESSAGE_REGEX, ASC_TRIGGER_REGEX

from vlsd.bulk.text import HEX, as_words, decimal, hex_bytes, not_digits, read_layouts

CAN_BYTES = 8  # a classic CAN frame's payload at most
DLC_LENGTH = np.array(can.util.CAN_FD_DLC)  # a DLC's payload length (python-can's dlc2len)
START = re.compile(r"^\d+\.\d+\s+Start of measurement")  # a line python-can skips
# (time, dot, channel, id, id digits, extended, direction, (d, dlc), data bytes at, blanks)
Layout = tuple[
    tuple[int, int], int, tuple[int, int], int, int, bool, int, tuple[int, int], list[int], Any
]
Arrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _layout(line: bytes) -> Layout | None:
    """Where the fields of this classic frame's line stand, or None for a line the arrays do
    not read."""
    if any(c in line for c in b"\t\r\v\f"):
        return None
    tokens = [(m.start(), m.end()) for m in re.finditer(rb"[^ ]+", line)]
    if len(tokens) < 6:
        return None
    (t0, t1), (c0, c1), (i0, i1), (d0, d1), (k0, k1), (n0, n1) = tokens[:6]
    dot = line.find(b".", t0, t1)
    ident = line[i0:i1]
    extended = ident[-1:] in (b"x", b"X")
    digits = i1 - i0 - extended
    data = tokens[6:]
    if not (t0 < dot < t1 - 1 and dot - t0 <= 16 and t1 - dot - 1 <= 15):
        return None
    if not (1 <= digits <= 8 and d1 - d0 == 2 and line[k0:k1] == b"d" and n1 - n0 == 1):
        return None
    if len(data) > CAN_BYTES or any(b - a != 2 for a, b in data):
        return None
    # the blanks as 64-bit words: a mask of their bytes and the spaces they must hold (every
    # other character is checked by its field)
    blank = np.frombuffer(line, dtype=np.uint8) == ord(" ")
    mask = as_words(np.where(blank, 0xFF, 0).astype(np.uint8)[None, :])[0]
    spaces = as_words(np.where(blank, ord(" "), 0).astype(np.uint8)[None, :])[0]
    at = [a for a, _ in data]
    return (t0, t1), dot, (c0, c1), i0, digits, extended, d0, (k0, n0), at, (mask, spaces)


def _by_layout(rows: np.ndarray, layout: Layout) -> tuple[np.ndarray, ...]:
    """Lines of one length read by one layout: (ok, time after the start, can_id, data,
    length, extended)."""
    (t0, t1), dot, (c0, c1), i0, digits, extended, d0, (k0, n0), data_at, (mask, spaces) = layout
    n = len(rows)
    off = (as_words(rows) & mask) ^ spaces  # the blanks where the layout has them
    ok = (np.bitwise_or.reduce(off, axis=1) == 0) & (rows[:, k0] == ord("d"))
    numbers = np.concatenate([rows[:, t0:dot], rows[:, dot + 1 : t1]], axis=1) - np.uint8(48)
    ok &= (rows[:, dot] == ord(".")) & ~not_digits(numbers)
    ok &= ~not_digits(rows[:, c0:c1] - np.uint8(48))
    numerator = decimal(numbers)
    t = numerator.astype(np.float64) / 10.0 ** (t1 - dot - 1)
    hex_id = np.full((n, 8), ord("0"), dtype=np.uint8)
    hex_id[:, 8 - digits :] = rows[:, i0 : i0 + digits]
    id_bytes, bad = hex_bytes(hex_id)
    ok &= ~bad & (numerator < 1 << 53)
    if extended:
        ok &= (rows[:, i0 + digits] | 0x20) == ord("x")
    direction = rows[:, d0 + 1] == ord("x")
    ok &= direction & ((rows[:, d0] == ord("R")) | (rows[:, d0] == ord("T")))
    dlc = HEX[rows[:, n0]]
    ok &= dlc < 16
    length = np.minimum(DLC_LENGTH[np.minimum(dlc, 15)], CAN_BYTES)
    ok &= length <= len(data_at)  # python-can reads the bytes it needs: all there
    data = np.full((n, CAN_BYTES), 0xFF, dtype=np.uint8)
    if data_at:
        text = np.concatenate([rows[:, a : a + 2] for a in data_at], axis=1)
        values, bad = hex_bytes(text)
        ok &= ~bad
        if (length < len(data_at)).any():  # bytes past the DLC's: not the frame's
            values[np.arange(len(data_at))[None, :] >= length[:, None]] = 0xFF
        data[:, : len(data_at)] = values
    can_id = id_bytes.view(">u4")[:, 0].astype(np.int64)
    return ok, t, can_id, data, length, np.full(n, extended)


def _first_frame(head: str) -> tuple[float, can.Message] | None:
    """python-can's start time and only frame from the lines up to the first one the arrays
    read (None where it gives another count of frames, or a base other than hex)."""
    with can.ASCReader(io.StringIO(head), relative_timestamp=False) as reader:
        msgs = list(reader)
        if len(msgs) != 1 or reader.base != "hex":
            return None
        return float(reader.start_time), msgs[0]


def read_asc(path: Path) -> Arrays | None:
    """(t, can_id, data, length, extended data frame) of an ASC file's CAN messages in file
    order, as python-can's ASCReader gives them; None where it must read the file itself."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        if b"\r" in raw:  # python-can's text mode splits lines there too
            return None
        lines = read_layouts(np.frombuffer(raw, dtype=np.uint8), _layout, _by_layout)
        if not lines.taken:
            return None
        order = np.concatenate([taken for taken, _, _ in lines.taken])
        first = int(order.min())
        head = "".join(lines.line(k) + "\n" for k in range(first + 1))
        found = _first_frame(head)
        if found is None:
            return None
        start, msg = found
        for k in lines.left[lines.left > first].tolist():
            text = lines.line(k).strip()
            skipped = START.match(text) or not ASC_MESSAGE_REGEX.match(text)
            if ASC_TRIGGER_REGEX.match(text) or not skipped:
                return None
        fields = [np.concatenate(f) for f in zip(*(f for _, _, f in lines.taken), strict=True)]
        rows = np.argsort(order, kind="stable")
        t, can_id, data, length, extended = (f[rows] for f in fields)
        t = t + start
        got = (t[0], can_id[0], bytes(data[0, : length[0]]), bool(extended[0]))
        if got != (msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id):
            return None
        return t, can_id, data, length, extended
    except Exception:  # python-can's reader says what is wrong, its own way
        return None


__all__ = ["read_asc"]
