"""The state file: round trip, atomic replacement, and never a crash on a damaged file."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest

from vlsd.aggregate import Published
from vlsd.errors import VlsdError
from vlsd.statefile import held_mass_kg, load_state, save_state, state_from_published

STATE = {"mass_kg": 9012.5, "spread_kg": 41.0, "t_s": 1765000123.4, "model": "N4.npz"}


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, STATE)
    loaded = load_state(path)
    assert loaded is not None
    assert {k: loaded[k] for k in STATE} == STATE
    assert loaded["version"] == 1
    assert held_mass_kg(loaded) == 9012.5
    assert os.listdir(tmp_path) == ["state.json"]  # no temp file left behind
    assert (path.stat().st_mode & 0o777) == 0o644


def test_missing_file_is_no_state(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        assert load_state(tmp_path / "absent.json") is None
    assert not caplog.records  # nothing wrong: the first start
    assert held_mass_kg(None) is None


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b'{"mass_kg": 9000',  # cut off by a power loss on a non-atomic writer
        b"\xff\xfe\x00garbage",
        b"[1, 2, 3]",
        b'{"spread_kg": 3.0}',
        b'{"mass_kg": -100}',
        b'{"mass_kg": "9000"}',
        b'{"mass_kg": true}',
        b'{"mass_kg": NaN}',
        b'{"mass_kg": Infinity}',
        b'{"mass_kg": 1e300}',
        b'{"mass_kg": 1e400}',
        b'{"mass_kg": ' + b"9" * 400 + b"}",  # float() overflows
        b'{"mass_kg": ' + b"9" * 5000 + b"}",  # beyond Python's int digits limit
        b"[" * 100_000,  # json recursion
        b'{"mass_kg": 9000.0, "pad": "' + b"x" * 70_000 + b'"}',  # over MAX_STATE_BYTES
    ],
)
def test_unusable_file_is_set_aside_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, content: bytes
) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="vlsd.statefile"):
        assert load_state(path) is None
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert str(path) in message and "moved to state.json.bad" in message
    assert len(message) < 300 and "\n" not in message
    assert not path.exists() and (tmp_path / "state.json.bad").read_bytes() == content
    assert load_state(path) is None  # the next start: no state, quietly


def test_stale_temp_files_are_removed_at_load(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, STATE)
    stale = tmp_path / ".state.json.k2j4x9.tmp"  # what save_state's mkstemp names
    stale.write_text('{"mass_kg": 1')
    other = tmp_path / ".other.json.k2j4x9.tmp"
    other.write_text("kept")
    assert held_mass_kg(load_state(path)) == STATE["mass_kg"]
    assert sorted(os.listdir(tmp_path)) == [".other.json.k2j4x9.tmp", "state.json"]


def test_unreadable_path_is_no_state(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="vlsd.statefile"):
        assert load_state(tmp_path) is None  # a folder, not a file
    assert len(caplog.records) == 1


def test_save_replaces_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "state.json"
    save_state(path, STATE)
    before = path.read_bytes()

    def fail(*_args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(VlsdError, match="cannot write state file"):
        save_state(path, {**STATE, "mass_kg": 12000.0})
    assert path.read_bytes() == before  # the old state is intact
    assert os.listdir(tmp_path) == ["state.json"]  # and the temp file is gone
    monkeypatch.undo()
    save_state(path, {**STATE, "mass_kg": 12000.0})
    assert json.loads(path.read_text())["mass_kg"] == 12000.0


def test_save_into_a_missing_folder_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(VlsdError, match="cannot write state file"):
        save_state(tmp_path / "nowhere" / "state.json", STATE)


def test_save_refuses_a_state_without_mass(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="positive mass_kg"):
        save_state(tmp_path / "s.json", {"mass_kg": None})
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_state(tmp_path / "s.json", {"mass_kg": 9000.0, "t_s": float("nan")})
    assert not list(tmp_path.iterdir())


def test_state_only_from_a_converged_estimate() -> None:
    converged = Published(9000.0, 30.0, 12, "converged", 9010.0, 50.0, 3)
    state = state_from_published(converged, "N4.npz")
    assert state == {
        "mass_kg": 9000.0,
        "spread_kg": 30.0,
        "t_s": 50.0,
        "windows_used": 12,
        "model": "N4.npz",
    }
    assert state_from_published(Published(8000.0, None, 0, "held", None, 1.0), "m") is None
    assert state_from_published(Published(None, None, 2, "converging", 1.0, 1.0), "m") is None
