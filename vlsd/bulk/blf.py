"""Vector BLF read into arrays: the same messages as python-can's `BLFReader`, without a Python
object per frame.

A BLF file is a header and a run of objects; the CAN frames sit in LOG_CONTAINER objects, most
often zlib-compressed (Vector's "binlog" format, as python-can reads and writes it). The
containers are read and inflated as python-can does (its own reader parses the file header);
their contents, one stream of objects, are then taken apart by arrays: every place the
signature "LOBJ" occurs, and each object's size, give the chain of objects python-can walks
(the next one found within the few bytes of padding after the last one's end). Where the chain
is exactly every signature found, each object's header fields, time and CAN message are
gathered at their offsets.

`read_blf` gives None, and the caller python-can's reader, for whatever this does not take
for certain: a signature inside a payload (the chain and the signatures differ), a compression
or header version python-can warns about, error frames and CAN FD objects, a gzipped file, or
anything that fails.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import can
import numpy as np

CAN_BYTES = 8  # a classic CAN frame's payload at most
LOBJ = b"LOBJ"
BASE = struct.Struct("<4sHHLL")  # signature, header size, header version, object size, type
CONTAINER = struct.Struct("<H6xL4x")  # compression method, uncompressed size
LOG_CONTAINER = 10
NO_COMPRESSION, ZLIB_DEFLATE = 0, 2
CAN_MESSAGE, CAN_MESSAGE2 = 1, 86
# objects python-can turns into messages that this does not read (error frames, CAN FD)
NOT_TAKEN = (73, 100, 101)
HEADER_SIZE = {1: 16, 2: 24}  # the v1 / v2 header after the base one (flags at 0, time at 8)
TIME_TEN_MICS = 1  # the header's flags: time in 10 us units, else in ns
CAN_MSG_EXT = 0x80000000
REMOTE_FLAG = 0x80


def _contents(reader: can.BLFReader) -> bytes | None:
    """Every LOG_CONTAINER's contents, inflated, in order (python-can's loop over the file's
    objects); None where python-can would warn (an unknown compression)."""
    f = reader.file
    parts: list[bytes] = []
    while head := f.read(BASE.size):
        signature, _, _, size, kind = BASE.unpack(head)
        if signature != LOBJ:
            return None
        body = f.read(size - BASE.size)
        f.read(size % 4)
        if kind != LOG_CONTAINER:
            continue
        method, _ = CONTAINER.unpack_from(body)
        data = body[CONTAINER.size :]
        if method == ZLIB_DEFLATE:
            parts.append(zlib.decompressobj().decompress(data))
        elif method == NO_COMPRESSION:
            parts.append(data)
        else:
            return None
    return b"".join(parts)


def _at_every_byte(buf: np.ndarray, dtype: str) -> np.ndarray:
    """`buf` (contiguous bytes) read as the values of type `dtype` that begin at each of its
    offsets (an unaligned view, nothing copied)."""
    size = np.dtype(dtype).itemsize
    return np.ndarray((max(len(buf) - size + 1, 0),), dtype, buffer=buf, strides=(1,))


def _u(buf: np.ndarray, at: np.ndarray, dtype: str) -> np.ndarray:
    """The little-endian field of type `dtype` at each offset `at` of `buf`."""
    return _at_every_byte(buf, dtype)[at]


def _objects(buf: np.ndarray) -> np.ndarray | None:
    """The offsets of the objects python-can walks in the inflated stream (the last one
    complete), or None where they are not simply every signature found."""
    n = len(buf)
    if n < BASE.size:
        return np.empty(0, np.int64) if n < 8 else None
    at = np.flatnonzero(_at_every_byte(buf, "<u4") == int.from_bytes(LOBJ, "little"))
    at = at[at + BASE.size <= n]
    if not len(at) or at[0] > 4:  # the first one within the padding python-can skips
        return None
    size = _u(buf, at + 8, "<u4").astype(np.int64)
    end = at + size
    if (size < BASE.size).any():
        return None
    # each object's successor: the first signature at or after its end, at most 4 bytes on
    following = np.searchsorted(at, end[:-1])
    if not (following == np.arange(1, len(at))).all() or (at[1:] > end[:-1] + 4).any():
        return None
    complete = end <= n
    if not complete[:-1].all():
        return None
    if complete[-1] and end[-1] + 8 <= n:  # bytes after the last one python-can refuses
        return None
    return at[complete]


def read_blf(
    path: Path,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(t, can_id, data, length, extended data frame) of a BLF file's CAN messages in file
    order, as python-can's BLFReader gives them; None where it must read the file itself."""
    try:
        with open(path, "rb") as f:
            if f.read(2) == b"\x1f\x8b":
                return None
        with can.BLFReader(str(path)) as reader:
            start = float(reader.start_timestamp)
            stream = _contents(reader)
        if stream is None:
            return None
        buf = np.frombuffer(stream, dtype=np.uint8)
        at = _objects(buf)
        if at is None:
            return None
        kind = _u(buf, at + 12, "<u4")
        version = _u(buf, at + 6, "<u2")
        if np.isin(kind, NOT_TAKEN).any() or not np.isin(version, (1, 2)).all():
            return None
        at = at[(kind == CAN_MESSAGE) | (kind == CAN_MESSAGE2)]
        version = _u(buf, at + 6, "<u2")
        msg = at + BASE.size + np.where(version == 1, HEADER_SIZE[1], HEADER_SIZE[2])
        if len(msg) and msg[-1] + 16 > len(buf):
            return None
        flags = _u(buf, at + BASE.size, "<u4")
        ticks = _u(buf, at + BASE.size + 8, "<u8").astype(np.float64)
        # python-can: float(Decimal(ticks) * 1e-5 or 1e-9) + start; one correctly rounded
        # division is the same where the count is exact in a float (below 2^53)
        if len(ticks) and ticks.max() >= 2.0**53:
            return None
        t = np.where(flags == TIME_TEN_MICS, ticks / 1e5, ticks / 1e9) + start
        msg_flags = buf[msg + 2]
        dlc = buf[msg + 3].astype(np.int64)
        raw_id = _u(buf, msg + 4, "<u4").astype(np.int64)
        remote = (msg_flags & REMOTE_FLAG) != 0
        length = np.where(remote, 0, np.minimum(dlc, CAN_BYTES))  # a remote frame: no data
        data = _at_every_byte(buf, f"V{CAN_BYTES}")[msg + 8].view(np.uint8).reshape(-1, CAN_BYTES)
        data = np.where(np.arange(CAN_BYTES) < length[:, None], data, np.uint8(0xFF))
        j1939 = ((raw_id & CAN_MSG_EXT) != 0) & ~remote
        return t, raw_id & 0x1FFFFFFF, data.astype(np.uint8), length, j1939
    except Exception:  # python-can's reader says what is wrong, its own way
        return None


__all__ = ["read_blf"]
