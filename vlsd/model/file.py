"""The model file: one `.npz` holding the weight arrays and the metadata, never a pickle.

Layout: one array per weight (names from `runtime.weight_shapes`, e.g. `lstm1.weight_ih`) and the
metadata as UTF-8 JSON stored as a uint8 array under `__metadata__`. It is read with
its own reader, which checks the zip's central directory (member names, declared sizes, at most
`MAX_MODEL_BYTES` in all) and each `.npy` header (a plain numeric dtype, a shape that matches the
declared size) before inflating anything, so a file can neither run code (no pickle) nor make the
reader allocate more than a model's size.

The metadata carries everything needed to use the weights (nanoGPT's checkpoint habit):

    format, format_version     "vlsd-lstm", FORMAT_VERSION
    architecture               {"kind": "lstm", "n_features", "hidden_sizes", "output": "last",
                                "head": "linear", "gate_order": "ifgo", "dropout"}
    features, feature_units    names and units, in the column order of the windows
    normalisation              {"kind": "minmax", "feature_min", "feature_max",
                                "target_min_kg", "target_max_kg"}
    sample_rate_hz, window_len the windows the model was trained on
    gate                       the window gate's settings (opaque to this module)
    mass_range_kg, truck       what the training data covered
    truck_profile              the truck profile it was made for: {"name", "digest"}, or
                               {"class"} for a model of a class of trucks (vlsd.truck.profile;
                               absent: made before profiles, for class2-rigid)
    dataset_sha256             the dataset the model was trained on
    train_command, vlsd_version
    training                   summary: epochs, best epoch, best validation loss, seed, wall time...

Only the keys the runtime needs are required (`REQUIRED_KEYS`); the daemon checks the others it
relies on through `load_model(path, expect=...)`.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import zipfile
from collections.abc import Mapping
from typing import IO, Any

import numpy as np

from vlsd.errors import DataError, check_writable
from vlsd.model.runtime import LstmModel

FORMAT_NAME = "vlsd-lstm"
FORMAT_VERSION = 1
METADATA_KEY = "__metadata__"
# Bounds checked before anything is inflated: a model is tens of kilobytes (the shipped ones are
# about 18 kB), so 4 MiB leaves room for much larger networks and refuses a zip bomb unread.
MAX_MODEL_BYTES = 4 * 1024 * 1024
MAX_MEMBERS = 64
MAX_NPY_HEADER = 10_000  # numpy's own default bound on an .npy header
_MEMBER_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.]{0,63}\.npy")
REQUIRED_KEYS = (
    "format",
    "format_version",
    "architecture",
    "features",
    "feature_units",
    "normalisation",
    "sample_rate_hz",
    "window_len",
)


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple | set):
        return list(value)
    raise TypeError(f"expected JSON-serialisable metadata, but got {type(value).__name__}")


def _to_json(value: object) -> str:
    return json.dumps(value, default=_json_default, allow_nan=False, sort_keys=True)


def _short(value: object, limit: int = 160) -> str:
    text = _to_json(value) if value is not None else "null"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def save_model(path: str, weights: Mapping[str, np.ndarray], metadata: Mapping[str, Any]) -> None:
    """Write the model file atomically (temp file in the same folder, then os.replace).

    The weights and metadata are checked by building the runtime model first, so a file that
    `load_model` would refuse is never written.
    """
    meta = dict(metadata)
    meta["format"] = FORMAT_NAME
    meta["format_version"] = FORMAT_VERSION
    try:
        text = _to_json(meta)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot save model {path}: {exc}") from None
    meta = json.loads(text)  # exactly what a reader will see
    if METADATA_KEY in weights:
        raise ValueError(f"expected no weight named {METADATA_KEY!r}, but got one")
    try:
        LstmModel(weights, meta)
    except ValueError as exc:
        raise ValueError(f"cannot save model {path}: {exc}") from None
    check_writable(path)
    arrays = {name: np.ascontiguousarray(array) for name, array in weights.items()}
    arrays[METADATA_KEY] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as out:
            np.savez(out, allow_pickle=False, **arrays)
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; the daemon may run as another user
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _not_model(path: str, why: str) -> DataError:
    return DataError(f"model {path}: not a vlsd model file ({why})")


def _read_npy(path: str, member: IO[bytes], name: str, size: int) -> np.ndarray:
    """One `.npy` member, its header checked (plain dtype, declared shape matches the member's
    declared size) before any of its data is read; at most `size` bytes are inflated."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(member)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"expected .npy format 1.0 or 2.0, but got {version}")
        reader = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran_order, dtype = reader(member, max_header_size=MAX_NPY_HEADER)
        header_size = member.tell()
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, SyntaxError) as exc:
        raise _not_model(path, f"{name}: {_first_line(exc)}") from None
    if dtype.hasobject or dtype.kind not in "fiu" or dtype.itemsize > 8:
        raise _not_model(path, f"{name}: expected a numeric dtype, but got {dtype}")
    if any(dim < 0 for dim in shape):
        raise _not_model(path, f"{name}: expected a shape of sizes >= 0, but got {shape}")
    count = 1
    for dim in shape:
        count *= dim
    nbytes = count * dtype.itemsize
    if nbytes != size - header_size:
        raise _not_model(
            path,
            f"{name}: expected {size - header_size} data bytes for its declared shape "
            f"{shape}, but the shape needs {nbytes}",
        )
    try:
        data = member.read(nbytes + 1)
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise _not_model(path, f"{name}: {_first_line(exc)}") from None
    if len(data) != nbytes:
        raise _not_model(path, f"{name}: expected {nbytes} data bytes, but got {len(data)}")
    array = np.frombuffer(data, dtype=dtype)
    return array.reshape(shape, order="F" if fortran_order else "C").copy()


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _read_archive(path: str) -> dict[str, np.ndarray]:
    """The arrays of the archive at `path`; its size, member names, compression and declared
    sizes are checked from the zip's central directory before anything is inflated."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            magic = f.read(6)
        if magic == b"\x93NUMPY":
            raise _not_model(path, "expected an .npz archive, but got a bare array")
        if size > MAX_MODEL_BYTES:
            raise _not_model(path, f"expected at most {MAX_MODEL_BYTES} bytes, but got {size}")
        if not magic.startswith(b"PK"):
            raise _not_model(path, "expected an .npz (zip) archive, but got other bytes")
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
            if len(infos) > MAX_MEMBERS:
                raise _not_model(
                    path, f"expected at most {MAX_MEMBERS} arrays, but got {len(infos)}"
                )
            total = 0
            for info in infos:
                if not _MEMBER_NAME.fullmatch(info.filename):
                    raise _not_model(path, f"unexpected archive member {info.filename[:80]!r}")
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise _not_model(path, f"{info.filename}: unsupported compression")
                total += info.file_size
                if total > MAX_MODEL_BYTES:
                    raise _not_model(
                        path,
                        f"expected at most {MAX_MODEL_BYTES} bytes uncompressed, "
                        f"but the archive declares {total} or more",
                    )
            arrays: dict[str, np.ndarray] = {}
            for info in infos:
                name = info.filename[: -len(".npy")]
                if name in arrays:
                    raise _not_model(path, f"array {name!r} stored twice")
                with archive.open(info) as member:
                    arrays[name] = _read_npy(path, member, name, info.file_size)
    except FileNotFoundError:
        raise DataError(f"model {path}: no such file") from None
    except IsADirectoryError:
        raise DataError(f"model {path}: is a directory, not a model file") from None
    except (OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, ValueError) as exc:
        raise _not_model(path, _first_line(exc)) from None
    return arrays


def _read(path: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    arrays = _read_archive(path)
    raw = arrays.pop(METADATA_KEY, None)
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise DataError(f"model {path}: expected a {METADATA_KEY} entry, but it is missing")
    try:
        metadata = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DataError(f"model {path}: metadata is not valid JSON ({_first_line(exc)})") from None
    if not isinstance(metadata, dict):
        raise DataError(f"model {path}: expected metadata as a JSON object, but got otherwise")
    return arrays, metadata


def _check_format(path: str, metadata: Mapping[str, Any]) -> None:
    for key, wanted in (("format", FORMAT_NAME), ("format_version", FORMAT_VERSION)):
        if metadata.get(key) != wanted:
            raise DataError(
                f"model {path}: expected {key} {_short(wanted)}, "
                f"but the file has {_short(metadata.get(key))}"
            )
    for key in REQUIRED_KEYS:
        if key not in metadata:
            raise DataError(f"model {path}: expected metadata key {key!r}, but it is missing")


def read_metadata(path: str) -> dict[str, Any]:
    """The metadata of a model file, checked for format only (for `info`-style commands)."""
    _, metadata = _read(path)
    _check_format(path, metadata)
    return metadata


def load_model(path: str, expect: Mapping[str, object] | None = None) -> LstmModel:
    """Load and check a model file; refuse it (DataError, one line) if anything is off.

    `expect` maps metadata keys to the values the caller runs with (e.g. features,
    sample_rate_hz, window_len, gate); each must equal the file's value after a JSON round trip
    (so tuples match lists, 10 matches 10.0).
    """
    arrays, metadata = _read(path)
    _check_format(path, metadata)
    for key, wanted in (expect or {}).items():
        if key not in metadata:
            raise DataError(
                f"model {path}: expected {key} {_short(wanted)}, but the file has no {key!r}"
            )
        try:
            wanted_json = json.loads(_to_json(wanted))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"expected JSON-like values in expect[{key!r}], {exc}") from None
        if metadata[key] != wanted_json:
            raise DataError(
                f"model {path}: expected {key} {_short(wanted)}, "
                f"but the file has {_short(metadata[key])}"
            )
    try:
        return LstmModel(arrays, metadata)
    except ValueError as exc:
        raise DataError(f"model {path}: {exc}") from None
