"""`vlsd run` as a process on a real SocketCAN vcan0, with can-utils as the outside world.

The daemon, the simulator and candump/cansend/canplayer are separate processes talking over the
kernel's vcan0 through python-can's socketcan backend (under tests/vcan/run: a one-CPU UML
guest). Every process has a deadline and is killed on the way out.

Facts checked (SAE J1939-81 network management, J1939-21 requests, J1939-71 CVW, as
summarised in shared/design/j1939.md):
- Address Claimed (PGN 60928) with the configured NAME is the first frame; nothing else goes
  out until the 250 ms contest time has passed; CVW (PGN 65136) follows at its period, all ones
  ("not available") while there is no estimate.
- Requests (PGN 59904): for CVW answered, to us for an unsent group NACKed (PGN 59392, control
  byte 1, requester and PGN in bytes 5-8), global ones for unsent groups ignored, for Address
  Claimed answered with our claim.
- Contention: a lower NAME takes the address (we move into 128..247, or with no arbitrary
  address capability send Cannot Claim from 254 and fall silent until a new attempt 2 s
  later); a higher one loses to our re-asserted claim.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from daemon_support import (
    DAEMON_SA,
    NULL_ADDRESS,
    PGN_ACK,
    PGN_ADDRESS_CLAIMED,
    PGN_CVW,
    PGN_DM1,
    PGN_TP_CM,
    PGN_VLSD_STATUS,
    DaemonProcess,
    Timed,
    TimedCandump,
    claim_frame,
    cvw_gross_kg,
    cvw_kg,
    daemon_config,
    from_sa,
    of_pgn,
    pgn_of,
    request_text,
    status_state,
    write_tiny_model,
)
from vcan_support import VCAN_CHANNEL, CanFrame, CanUtils

pytestmark = pytest.mark.vcan

TESTER_SA = 0xF9  # off-board diagnostic tool
OTHER_SA = 0x81
PGN_ENGINE_TEMPERATURE = 0xFEEE  # ET1, 65262: a group vlsd does not send
PGN_TP_DT = 0xEB00
CLAIM_WAIT_S = 0.25  # J1939-81: no other frame until 250 ms after an uncontested claim
ANSWER_WITHIN_S = 0.2  # J1939-21: a Request is answered within 200 ms
#: a frame sent before the daemon had read a rival's claim: held to the same 200 ms bound
IN_FLIGHT_S = ANSWER_WITHIN_S
#: one CVW period may be late by a scheduling hiccup of the guest (the mean must still hold)
PERIOD_SLACK_S = 0.15

# The NAME fields of the daemon's configuration, and the 64-bit NAME they make, packed here by
# hand from the J1939-81 layout (identity 21 bits, manufacturer 11, ECU instance 3, function
# instance 5, function 8, reserved 1, vehicle system 7, its instance 4, industry group 3,
# arbitrary address capable 1), not by vlsd's own encoder.
NAME_FIELDS = {
    "identity_number": 0x1A2B3,
    "manufacturer_code": 0x2C5,
    "ecu_instance": 2,
    "function_instance": 3,
    "function": 0x8C,
    "vehicle_system": 0x25,
    "vehicle_system_instance": 1,
    "industry_group": 1,
}


def packed_name(arbitrary: bool, fields: dict[str, int] = NAME_FIELDS) -> int:
    return (
        fields["identity_number"]
        | fields["manufacturer_code"] << 21
        | fields["ecu_instance"] << 32
        | fields["function_instance"] << 35
        | fields["function"] << 40
        | fields["vehicle_system"] << 49
        | fields["vehicle_system_instance"] << 56
        | fields["industry_group"] << 60
        | int(arbitrary) << 63
    )


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_model(tmp_path_factory.mktemp("model") / "tiny.npz")


StartDaemon = Callable[..., DaemonProcess]


@pytest.fixture
def start_daemon(tmp_path: Path, tiny_model: Path) -> Iterator[StartDaemon]:
    """start_daemon(**daemon_config overrides) -> a READY daemon (tiny model, state in tmp)."""
    running: list[DaemonProcess] = []

    def _start(label: str = "daemon", **overrides: Any) -> DaemonProcess:
        overrides.setdefault("name", NAME_FIELDS)
        overrides.setdefault("model", str(tiny_model))
        state = overrides.pop("state_file", tmp_path / "state.json")
        model = overrides.pop("model")
        d = DaemonProcess(daemon_config(state, model, **overrides), tmp_path, label=label)
        running.append(d)
        return d.__enter__()

    yield _start
    for d in running:
        d.__exit__(None, None, None)


def sent_by_daemon(frames: Timed, ours: set[CanFrame]) -> Timed:
    """The frames on the bus that we (cansend) did not send: the daemon's."""
    return [(t, f) for t, f in frames if f not in ours]


def test_claims_with_its_name_first_then_cvw_not_available_at_its_period(
    start_daemon: StartDaemon, can_utils: CanUtils, tmp_path: Path
) -> None:
    name = packed_name(arbitrary=True)
    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5)
        frames = dump.wait_until(lambda fs: len(of_pgn(fs, PGN_CVW)) >= 6, timeout_s=15.0)
        assert daemon.stop() == 0, daemon.log_tail()

    assert frames, "the daemon sent nothing"
    t_claim, first = frames[0]
    assert first == claim_frame(DAEMON_SA, name), f"first frame {first.text}"
    assert all(sa_f == DAEMON_SA for sa_f in (f.can_id & 0xFF for _, f in frames))
    assert len(of_pgn(frames, PGN_ADDRESS_CLAIMED)) == 1  # uncontested: claimed once

    cvw = of_pgn(frames, PGN_CVW)
    assert len(cvw) >= 6
    assert all(f.can_id == 0x18FE7000 | DAEMON_SA for _, f in cvw)  # priority 6, broadcast
    assert all(cvw_kg(f) is None and cvw_gross_kg(f) is None for _, f in cvw)
    assert all(f.data == b"\xff" * 8 for _, f in cvw)
    # nothing but the claim during the 250 ms contest time
    assert frames[1][0] - t_claim >= CLAIM_WAIT_S - 0.005
    periods = [b[0] - a[0] for a, b in zip(cvw, cvw[1:], strict=False)]
    assert all(abs(p - 0.5) <= PERIOD_SLACK_S for p in periods), periods
    assert abs(sum(periods) / len(periods) - 0.5) < 0.02, periods

    status = of_pgn(frames, PGN_VLSD_STATUS)
    assert status and all(status_state(f) == 0 for _, f in status)  # no estimate
    assert not (tmp_path / "state.json").exists()  # nothing to keep without an estimate


def test_answers_requests_for_cvw_and_its_claim_and_nacks_other_groups(
    start_daemon: StartDaemon, can_utils: CanUtils
) -> None:
    name = packed_name(arbitrary=True)
    claim = claim_frame(DAEMON_SA, name)
    ours: set[CanFrame] = set()

    def request(da: int, pgn: int, sa: int = TESTER_SA) -> tuple[float, Timed]:
        """cansend one Request; its candump time and the daemon's frames since."""
        text = request_text(da, sa, pgn)
        sent = CanFrame(int(text[:8], 16), bytes.fromhex(text[9:]), True)
        ours.add(sent)
        before = len(dump.timed())
        can_utils.run("cansend", VCAN_CHANNEL, text)
        seen = dump.wait_until(lambda fs: sent in [f for _, f in fs[before:]], 5.0)
        t_sent = next(t for t, f in seen[before:] if f == sent)
        time.sleep(0.6)  # answers come at once; this is the silence that must follow otherwise
        after = sent_by_daemon(dump.timed()[before:], ours)
        # DM1 (every second, by BAM while inputs are missing) is not an answer
        periodic = (PGN_DM1, PGN_TP_CM, PGN_TP_DT)
        return t_sent, [(t, f) for t, f in after if pgn_of(f) not in periodic]

    with TimedCandump() as dump:
        # long periods: any CVW after the first periodic one is an answer
        daemon = start_daemon(broadcast_period_s=60.0, status_period_s=60.0)
        dump.wait_until(lambda fs: len(of_pgn(fs, PGN_CVW)) >= 1, timeout_s=10.0)
        time.sleep(0.2)

        t, answer = request(DAEMON_SA, PGN_CVW)
        assert [f.can_id for _, f in answer] == [0x18FE7000 | DAEMON_SA]  # PDU2: broadcast
        assert answer[0][1].data == b"\xff" * 8
        latency_s = [answer[0][0] - t]

        t, answer = request(0xFF, PGN_CVW, sa=OTHER_SA)  # a global request
        assert [f.can_id for _, f in answer] == [0x18FE7000 | DAEMON_SA]
        latency_s.append(answer[0][0] - t)

        t, answer = request(DAEMON_SA, PGN_ENGINE_TEMPERATURE)
        nack = CanFrame(
            0x18E8FF00 | DAEMON_SA,
            bytes([1, 0xFF, 0xFF, 0xFF, TESTER_SA]) + PGN_ENGINE_TEMPERATURE.to_bytes(3, "little"),
            True,
        )
        assert [f for _, f in answer] == [nack]
        assert (nack.can_id >> 8) & 0x3FF00 == PGN_ACK
        latency_s.append(answer[0][0] - t)

        _, answer = request(0xFF, PGN_ENGINE_TEMPERATURE, sa=OTHER_SA)
        assert answer == []  # no NACK to a global request

        _, answer = request(0x90, PGN_CVW)  # to another node
        assert answer == []

        t, answer = request(DAEMON_SA, PGN_ADDRESS_CLAIMED)
        assert [f for _, f in answer] == [claim]
        latency_s.append(answer[0][0] - t)

        t, answer = request(0xFF, PGN_ADDRESS_CLAIMED, sa=OTHER_SA)
        assert [f for _, f in answer] == [claim]
        latency_s.append(answer[0][0] - t)

        assert daemon.stop() == 0, daemon.log_tail()
    assert max(latency_s) < ANSWER_WITHIN_S, latency_s
    print(f"request -> answer latency (candump times): {[f'{x * 1e3:.1f} ms' for x in latency_s]}")


def contest(start_daemon: StartDaemon, can_utils: CanUtils, rival: CanFrame) -> Timed:
    """Start the daemon, let it broadcast, send the rival's claim; the frames seen after it."""
    with TimedCandump() as dump:
        daemon = start_daemon(broadcast_period_s=0.5)
        dump.wait_until(lambda fs: len(of_pgn(fs, PGN_CVW)) >= 1, timeout_s=10.0)
        before = len(dump.timed())
        can_utils.run("cansend", VCAN_CHANNEL, rival.text)
        frames = dump.wait_until(lambda fs: len(of_pgn(fs[before:], PGN_CVW)) >= 3, timeout_s=10.0)
        assert daemon.stop() == 0, daemon.log_tail()
    return frames[before:]


def test_lower_name_takes_the_address_and_the_daemon_moves(
    start_daemon: StartDaemon, can_utils: CanUtils
) -> None:
    name = packed_name(arbitrary=True)
    rival = claim_frame(DAEMON_SA, name - 1)  # lower NAME: wins 128
    frames = contest(start_daemon, can_utils, rival)

    t_rival = next(t for t, f in frames if f == rival)
    mine = sent_by_daemon(frames, {rival})
    claims = of_pgn(mine, PGN_ADDRESS_CLAIMED)
    assert claims, "no new claim after the contest"
    t_new, new_claim = claims[0]
    new_sa = new_claim.can_id & 0xFF
    assert new_claim == claim_frame(new_sa, name), new_claim.text
    assert new_sa != DAEMON_SA and 128 <= new_sa <= 247
    # a frame already on its way when the rival's claim arrived may still carry the old address
    in_flight = [(t, f) for t, f in mine if t < t_new]
    assert all(t - t_rival < IN_FLIGHT_S for t, _ in in_flight), in_flight
    assert not from_sa([x for x in mine if x[0] >= t_new], DAEMON_SA), "still sending from 128"
    cvw = of_pgn([x for x in mine if x[0] >= t_new], PGN_CVW)
    assert len(cvw) >= 2 and all(f.can_id & 0xFF == new_sa for _, f in cvw)
    assert cvw[0][0] - t_new >= CLAIM_WAIT_S - 0.005


def test_higher_name_loses_and_the_daemon_reasserts_its_claim(
    start_daemon: StartDaemon, can_utils: CanUtils
) -> None:
    name = packed_name(arbitrary=True)
    rival = claim_frame(DAEMON_SA, name + 1)  # higher NAME: loses
    frames = contest(start_daemon, can_utils, rival)

    mine = sent_by_daemon(frames, {rival})
    claims = of_pgn(mine, PGN_ADDRESS_CLAIMED)
    assert [f for _, f in claims] == [claim_frame(DAEMON_SA, name)]
    assert all(f.can_id & 0xFF == DAEMON_SA for _, f in mine)
    assert len(of_pgn(mine, PGN_CVW)) >= 3


def test_without_arbitrary_address_capability_losing_means_cannot_claim_and_silence(
    start_daemon: StartDaemon, can_utils: CanUtils
) -> None:
    name = packed_name(arbitrary=False)
    rival = claim_frame(DAEMON_SA, name - 1)
    cannot_claim = claim_frame(NULL_ADDRESS, name)
    with TimedCandump() as dump:
        daemon = start_daemon(arbitrary=False, broadcast_period_s=0.5)
        first = dump.wait_until(lambda fs: len(of_pgn(fs, PGN_CVW)) >= 1, timeout_s=10.0)
        assert first[0][1] == claim_frame(DAEMON_SA, name)
        before = len(dump.timed())
        can_utils.run("cansend", VCAN_CHANNEL, rival.text)
        time.sleep(1.0)  # two CVW periods, before the daemon's first new attempt (2 s)
        after_rival = dump.timed()[before:]
        # a global request for Address Claimed is answered with Cannot Claim (after 0..153 ms)
        ask = request_text(0xFF, TESTER_SA, PGN_ADDRESS_CLAIMED)
        asked = CanFrame(int(ask[:8], 16), bytes.fromhex(ask[9:]), True)
        mark = len(dump.timed())
        can_utils.run("cansend", VCAN_CHANNEL, ask)
        time.sleep(0.4)
        answered = sent_by_daemon(dump.timed()[mark:], {asked})
        # the rival (one cansend) never claims again: the new attempt gets the address back
        retried = dump.wait_until(lambda fs: len(of_pgn(fs[mark:], PGN_CVW)) >= 1, 10.0)[mark:]
        assert daemon.alive()
        assert daemon.stop() == 0, daemon.log_tail()

    t_rival = next(t for t, f in after_rival if f == rival)
    mine = sent_by_daemon(after_rival, {rival})
    gave_up = [i for i, (_, f) in enumerate(mine) if f == cannot_claim]
    assert gave_up, [f.text for _, f in mine]
    in_flight, rest = mine[: gave_up[0]], mine[gave_up[0] :]
    assert all(t - t_rival < IN_FLIGHT_S for t, _ in in_flight), in_flight
    assert [f for _, f in rest] == [cannot_claim]  # then silence, for two CVW periods
    t_retry, again = of_pgn(from_sa(retried, DAEMON_SA), PGN_ADDRESS_CLAIMED)[0]
    assert again == claim_frame(DAEMON_SA, name) and t_retry - t_rival >= 2.0 - 0.01
    # the answer, before the new attempt (on a loaded machine the 0.4 s after the request can
    # reach past the attempt at 2 s, whose claim is then among the frames after the request)
    assert [f for t, f in answered if t < t_retry] == [cannot_claim]
