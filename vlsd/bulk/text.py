"""Numbers in rows of text by 64-bit words: what the array readers of `vlsd.bulk` parse with.

Each helper takes many rows of characters at once (uint8 (n, k), one row per line, one field's
columns) and works on them eight bytes at a time, read as little-endian 64-bit words: decimal
digits combined by multiplies and shifts (SWAR), hex digits two characters at a time through a
table of every pair, checks of a row as one word's bits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_EXACT = 1 << 53  # integers up to this are exact in a float64

# hex digit -> value, 255 for any other byte
HEX = np.full(256, 255, dtype=np.uint8)
for _c in b"0123456789":
    HEX[_c] = _c - ord("0")
for _c in b"abcdef":
    HEX[_c] = HEX[_c - 32] = _c - ord("a") + 10
SPACE = np.zeros(256, dtype=bool)
SPACE[list(b" \t\r\v\f")] = True
# bytes str.split() may take for blanks besides the space (control characters, and any
# non-ASCII byte: U+00A0 and others decode from them): a line with one is left to a line parser
ODD = np.zeros(256, dtype=bool)
ODD[:32] = True
ODD[0x80:] = True
BLANK_OR_ODD = (ODD | (np.arange(256) == ord(" "))).astype(np.uint8)
# two hex characters (the first in the low byte) -> their byte, 0xFFFF where either is not hex
HEX_PAIR = np.where(
    (HEX[np.arange(65536) & 0xFF] < 16) & (HEX[np.arange(65536) >> 8] < 16),
    (HEX[np.arange(65536) & 0xFF].astype(np.uint16) << 4) | HEX[np.arange(65536) >> 8],
    0xFFFF,
).astype(np.uint16)
HIGH_BYTES = 0xFF00FF00FF00FF00  # the high bytes of four 16-bit lanes


def as_words(rows: np.ndarray) -> np.ndarray:
    """uint8 (n, k) rows as little-endian 64-bit words (n, ceil(k / 8)), zeros after the end."""
    n, k = rows.shape
    if k % 8 or not k:
        padded = np.zeros((n, k + 8 - k % 8), dtype=np.uint8)
        padded[:, :k] = rows
        rows = padded
    return np.ascontiguousarray(rows).view("<u8")


def any_set(rows: np.ndarray, bits: int = 0xFFFFFFFFFFFFFFFF) -> np.ndarray:
    """Per row of uint8 (n, k) values (or booleans): whether any has one of `bits` (a byte
    mask repeated in a word) set, a 64-bit word at a time."""
    w = as_words(rows.view(np.uint8))
    hit = np.bitwise_or.reduce(w, axis=1) if w.shape[1] > 1 else w[:, 0]
    return (hit & np.uint64(bits)) != 0


def not_digits(digits: np.ndarray) -> np.ndarray:
    """Per row of characters less "0" (uint8 (n, k), wrapped): whether one is 10 or more. A
    byte b < 128 has its top bit set in b + 118 exactly when b >= 10 (and carries nothing into
    the next byte); a byte of 128 or more has it already."""
    w = as_words(digits)
    top = (w | (w + np.uint64(0x7676767676767676))) & np.uint64(0x8080808080808080)
    return (np.bitwise_or.reduce(top, axis=1) if top.shape[1] > 1 else top[:, 0]) != 0


def packed(digits: np.ndarray) -> np.ndarray:
    """Eight decimal digits per row (uint8 (n, 8), the first the most significant) as one
    number per row (uint64): the row read as a little-endian 64-bit word, and neighbouring
    digits, pairs, then quads combined by one multiply and shift each (SWAR)."""
    x = as_words(digits)[:, 0]
    for radix, shift, mask in (
        (10, 8, 0x00FF00FF00FF00FF),
        (100, 16, 0x0000FFFF0000FFFF),
        (10_000, 32, 0xFFFFFFFF),
    ):
        x = (x * np.uint64(radix) + (x >> np.uint64(shift))) & np.uint64(mask)
    return x


def hex_bytes(text: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hex text (uint8 (n, 2m)) as bytes (uint8 (n, m)), and per row whether a character is
    not a hex digit: two characters at a time through a table of every pair."""
    pairs = HEX_PAIR[np.ascontiguousarray(text).view("<u2")]
    return pairs.astype(np.uint8), any_set(pairs.view(np.uint8), HIGH_BYTES)


def decimal(digits: np.ndarray) -> np.ndarray:
    """Decimal digit values per row (uint8 (n, k), the first the most significant) as int64;
    rows of 17 digits or more as far as int64 holds them (the caller refuses those past 2^53)."""
    n, k = digits.shape
    width = -(-k // 8) * 8
    if width > 16:  # one 64-bit word per 8 digits; two of them can overflow nothing
        out = np.zeros(n, dtype=np.int64)
        for col in range(k):
            out = np.minimum(out, MAX_EXACT) * 10 + digits[:, col]
        return out
    padded = np.zeros((n, width), dtype=np.uint8)
    padded[:, width - k :] = digits
    words = [packed(padded[:, w : w + 8]) for w in range(0, width, 8)]
    out = words[0].astype(np.int64)
    for word in words[1:]:
        out = out * 100_000_000 + word.astype(np.int64)
    return out


MAX_LAYOUTS = 16  # line layouts tried per line length before the rest is left to a line parser


@dataclass
class Layouts:
    """A text's lines (`starts`, `ends` in `raw`) read by layouts: per layout found, the lines
    it took and the fields of each (`taken`); the lines none took, in order (`left`)."""

    raw: np.ndarray  # the text's bytes (uint8)
    starts: np.ndarray
    ends: np.ndarray
    taken: list[tuple[np.ndarray, Any, tuple[np.ndarray, ...]]]
    left: np.ndarray

    def line(self, k: int) -> str:
        text = self.raw[self.starts[k] : self.ends[k]].tobytes()
        return text.decode("utf-8", errors="replace")


SAMPLES = 16  # lines of a group looked at for its commonest layout
# lines parsed by arrays at a time: the parsers pass over their rows' columns some tens of times,
# and the bytes of this many lines (about 1 MB of candump -L) stay in the cache meanwhile (a
# whole log's do not: candump -L read in chunks takes ~20 % less here)
CHUNK_LINES = 16384


def _parsed(
    parse: Callable[[np.ndarray, Any], tuple[np.ndarray, ...]], rows: np.ndarray, layout: Any
) -> tuple[np.ndarray, ...]:
    """`parse(rows, layout)`, CHUNK_LINES rows at a time (its fields: one row per line)."""
    if len(rows) <= CHUNK_LINES:
        return parse(rows, layout)
    chunks = [parse(rows[k : k + CHUNK_LINES], layout) for k in range(0, len(rows), CHUNK_LINES)]
    return tuple(np.concatenate(field) for field in zip(*chunks, strict=True))


def _commonest(rows: np.ndarray) -> int:
    """A row whose blanks stand where they do in most of a few rows spread over `rows`."""
    picks = np.linspace(0, len(rows) - 1, min(len(rows), SAMPLES)).astype(np.int64)
    blanks = [row.tobytes() for row in np.packbits(rows[picks] == ord(" "), axis=1)]
    most = max(set(blanks), key=blanks.count)
    return int(picks[blanks.index(most)])


def read_layouts(
    buf: np.ndarray,
    layout_of: Callable[[bytes], Any | None],
    parse: Callable[[np.ndarray, Any], tuple[np.ndarray, ...]],
) -> Layouts:
    """The lines of `buf` grouped by length; in each group the layout of a line not yet taken
    (`layout_of`: None for a line it does not read; the line of the commonest blanks among a
    few, else the first) is applied to all of them by arrays (`parse(rows, layout)`: (ok,
    field, ...), a row per line), up to MAX_LAYOUTS layouts."""
    n_buf = len(buf)
    newline = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], newline + 1))
    ends = np.append(newline, n_buf)
    if starts[-1] == n_buf:  # nothing after the last newline
        starts, ends = starts[:-1], ends[:-1]
    out = Layouts(buf, starts, ends, [], np.empty(0, np.int64))
    if not len(starts):
        return out
    lengths = ends - starts
    window: np.ndarray | None = None  # every line's bytes from its start (made when needed)
    left: list[np.ndarray] = []
    order = np.argsort(lengths, kind="stable")
    for group in np.split(order, np.flatnonzero(np.diff(lengths[order])) + 1):
        size = int(lengths[group[0]])
        if len(group) == len(starts) and n_buf == len(starts) * (size + 1):
            rows = buf.reshape(len(starts), size + 1)[:, :size]  # every line alike: no copy
        else:
            if window is None:
                longest = max(int(lengths.max()), 1)
                padded = np.concatenate([buf, np.zeros(longest, dtype=np.uint8)])
                window = np.lib.stride_tricks.sliding_window_view(padded, longest)
            rows = window[starts[group], :size]
        for _ in range(MAX_LAYOUTS):
            layout = None
            for k in dict.fromkeys((_commonest(rows), 0)):  # the commonest layout first
                layout = layout_of(buf[starts[group[k]] : ends[group[k]]].tobytes())
                if layout is not None:
                    break
            if layout is None:
                break
            ok, *fields = _parsed(parse, rows, layout)
            if not ok.any():
                break
            if ok.all():  # the whole group: nothing to pick
                out.taken.append((group, layout, tuple(fields)))
                group = group[:0]
                break
            out.taken.append((group[ok], layout, tuple(f[ok] for f in fields)))
            group, rows = group[~ok], rows[~ok]
        left.append(group)
    out.left = np.sort(np.concatenate(left))
    return out
