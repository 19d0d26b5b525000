"""What vlsd puts on the bus: CVW and VLSD_STATUS payloads, the rejection codes (a contract with
the receivers), and the main rejection between two session snapshots."""

from __future__ import annotations

from dataclasses import replace

import cantools
import pytest

from vlsd.aggregate import ACTIVATION_REASONS, Published
from vlsd.j1939.codec import Codec, default_dbc_path
from vlsd.pipeline.core import REASONS
from vlsd.publish import (
    PGN_CVW,
    PGN_VLSD_STATUS,
    REJECTION_CODES,
    REJECTION_NOT_AVAILABLE,
    REJECTION_OTHER,
    STATE_CODES,
    combined_rejections,
    cvw_payload,
    main_rejection,
    rejection_between,
    rejection_code,
    status_payload,
)
from vlsd.session import SessionStats

# VlsdMainRejection and VlsdState as receivers decode them: derived from the reasons, so a
# reordered or inserted reason must show here.
WIRE_CODES = {
    "": 0,
    "stale": 1,
    "invalid": 2,
    "no_reference_torque": 3,
    "clutch_open": 4,
    "not_top_gear": 5,
    "braking": 6,
    "speed_low": 7,
    "speed_high": 8,
    "window_pedal_low": 9,
    "window_accel_low": 10,
    "window_pedal_released": 11,
    "window_invalid": 12,
}


def test_codes_on_the_wire_are_stable() -> None:
    assert dict(REJECTION_CODES) == WIRE_CODES
    assert dict(STATE_CODES) == {"no_estimate": 0, "converging": 1, "converged": 2, "held": 3}
    assert (PGN_CVW, PGN_VLSD_STATUS) == (65136, 0xFF50)


def test_status_payload_and_rejection_codes() -> None:
    codec = Codec.default()
    data = status_payload("converged", rejection_code("speed_low"), 150.0, 12, 9020.0)
    decoded = codec.decode(PGN_VLSD_STATUS, 128, data)
    assert decoded is not None
    v = decoded.values
    assert (v["state"], v["main_rejection"], v["spread_kg"]) == (2.0, 7.0, 150.0)
    assert (v["windows_used"], v["last_window_mass_kg"]) == (12.0, 9020.0)
    na = status_payload("no_estimate", REJECTION_NOT_AVAILABLE, None, 0, None)
    assert na[0] == 0xF0 and na[1:3] == b"\xff\xff" and na[5:7] == b"\xff\xff"
    assert cvw_payload(None)[:4] == b"\xff\xff\xff\xff"
    with pytest.raises(ValueError, match="Expected a state"):
        status_payload("bogus", 0, None, 0, None)


def test_every_gate_and_activation_reason_has_its_own_code() -> None:
    reasons = list(REASONS) + [f"window_{r}" for r in ACTIVATION_REASONS]
    codes = {rejection_code(r) for r in reasons}
    assert len(codes) == len(reasons)
    assert all(1 <= c <= 12 for c in codes)
    assert rejection_code("stale:speed_mps") == REJECTION_CODES["stale"]
    assert main_rejection({"braking": 3, "stale:a": 2, "stale:b": 2}, 0) == 1  # 4 stale vs 3
    assert main_rejection({}, 10) == 0
    assert main_rejection({}, 0) == REJECTION_NOT_AVAILABLE


def test_status_rejection_weighs_windows_by_their_hop() -> None:
    gate = {"speed_low": 6, "stale:speed_mps": 3}
    combined = combined_rejections(gate, {"pedal_low": 1}, hop_len=10)
    assert combined == {"speed_low": 6, "stale:speed_mps": 3, "window_pedal_low": 10}
    assert main_rejection(combined, 40) == rejection_code("window_pedal_low") == 9
    assert main_rejection(combined_rejections(gate, {}, 10), 40) == rejection_code("speed_low")


def stats(rejections: dict[str, int], windows: dict[str, int], accepted: int) -> SessionStats:
    published = Published(None, None, 0, "no_estimate", None, None)
    return SessionStats(
        messages=0, frames=0, samples_accepted=accepted, windows=0, windows_used=0, hop_len=10,
        rejections=rejections, activation_rejections=windows, events={}, transport={},
        loading_stops=0, reference_torque_nm=None, reference_torque_source="none",
        last_t_s=None, published=published,
    )  # fmt: skip


def test_main_rejection_counts_only_what_came_since_the_last_snapshot() -> None:
    first = stats({"speed_low": 500}, {}, 0)
    assert rejection_between(None, first) == rejection_code("speed_low")
    # since then: 5 samples braking, one window refused for accel (10 samples' worth)
    second = replace(first, rejections={"speed_low": 500, "braking": 5},
                     activation_rejections={"accel_low": 1}, samples_accepted=30)  # fmt: skip
    assert rejection_between(first, second) == rejection_code("window_accel_low")
    assert rejection_between(second, replace(second, samples_accepted=40)) == 0
    assert rejection_between(second, second) == REJECTION_NOT_AVAILABLE


def test_the_dbc_value_table_names_every_code_and_implausible_reasons_send_13() -> None:
    """VlsdMainRejection is 4 bits: 0-12 the named reasons, 13 "other", 14/15 error / not
    available. The implausible reasons and a window on a grade (no room left for a code of their
    own) send 13."""
    db = cantools.database.load_file(str(default_dbc_path()), strict=True)
    signal = db.get_message_by_name("VLSD_STATUS").get_signal_by_name("VlsdMainRejection")
    choices = {code: str(name) for code, name in signal.choices.items()}
    named = {code: reason.replace("_", " ") for reason, code in WIRE_CODES.items() if reason}
    assert {c: n for c, n in choices.items() if 1 <= c <= 12} == named
    assert choices[13] == "other, implausible or on grade" and choices[15] == "not available"
    for reason in ("implausible:accel_mps2", "implausible:current_gear", "window_on_grade"):
        assert rejection_code(reason) == REJECTION_OTHER == 13
    assert main_rejection({"implausible:current_gear": 5, "braking": 4}, 0) == 13
    decoded = Codec.default().decode(
        PGN_VLSD_STATUS, 128, status_payload("no_estimate", 13, None, 0, None)
    )
    assert decoded is not None and decoded.values["main_rejection"] == 13.0
