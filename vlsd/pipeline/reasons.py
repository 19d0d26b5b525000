"""Why samples were refused, in words: the gate's conditions as physical sentences.

`explain_conditions` turns the counts of every failing condition (`PipelineStats.conditions`)
and who sent each signal (`PipelineStats.signals`) into sentences a user can act on, most
frequent first: "never in top gear (highest gear seen: 4)", "speed never reached 60 km/h
(highest 55 km/h)", "ETC2 (current gear) never received", "wheel-based speed not available
from any sender (CCVS1 from 0x00, 0x31)".
"""

from __future__ import annotations

from collections.abc import Mapping

from vlsd.pipeline.config import PipelineConfig
from vlsd.pipeline.signals import ACCEL_GROUPS, SignalReport

# signal -> (the group carrying it, what it is in words)
WORDS = {
    "speed_mps": ("CCVS1", "wheel-based speed"),
    "engine_speed_rpm": ("EEC1", "engine speed"),
    "actual_torque_pct": ("EEC1", "actual engine torque"),
    "pedal_pct": ("EEC2", "accelerator pedal position"),
    "brake_switch": ("CCVS1", "brake switch"),
    "clutch_switch": ("CCVS1", "clutch switch"),
    "current_gear": ("ETC2", "current gear"),
    "driveline_engaged": ("ETC1", "driveline engaged"),
    "lockup_engaged": ("ETC1", "torque converter lockup"),
    "shift_in_process": ("ETC1", "shift in process"),
}
DRIVELINE_WORDS = {
    "manual": "clutch pedal pressed (CCVS1 clutch switch)",
    "amt": "driveline open or shifting (ETC1)",
    "torque_converter": "torque converter not locked up, or shifting (ETC1)",
}


def _sas(sas: tuple[int, ...]) -> str:
    return ", ".join(f"0x{sa:02X}" for sa in sas)


def _signal_sentence(
    reason: str, share: str, signals: Mapping[str, SignalReport], config: PipelineConfig
) -> str:
    kind, name = reason.split(":", 1)
    report = signals.get(name)
    if name == "accel_mps2":
        if config.accel_from_wheel:
            speed = signals.get("speed_mps")
            if speed is None or not speed.valid_from:
                return "acceleration not derived: no valid wheel-based speed"
            return f"acceleration from wheel speed not derived (too few CCVS1 frames) {share}"
        group, words = ACCEL_GROUPS[config.accel_source], "acceleration"
    else:
        group, words = WORDS.get(name, ("?", name))
    if report is None or not (report.valid_from or report.missing_from):
        return f"{group} ({words}) never received"
    if not report.valid_from:
        return f"{words} not available from any sender ({group} from {_sas(report.missing_from)})"
    if kind == "invalid":
        return f"{words} not available {share} ({group} from {_sas(report.valid_from)})"
    return f"{words} ({group} from {_sas(report.valid_from)}) not received in time {share}"


def _gears(config: PipelineConfig) -> str:
    """The gated gears in words: "top gear (6)", or "gears 11, 12" where several are gated."""
    gears = config.gated_gears
    if gears == (config.top_gear,):
        return f"top gear ({config.top_gear})"
    return "gears " + ", ".join(map(str, gears))


def _never(signals: Mapping[str, SignalReport], config: PipelineConfig) -> dict[str, str]:
    """What the whole log never did, whichever condition a sample failed first: the sentences
    for not_top_gear and speed_low when the highest gear or speed seen falls short."""
    out: dict[str, str] = {}
    gear = signals.get("current_gear")
    lowest = config.gated_gears[0]
    if gear is not None and gear.peak is not None and round(gear.peak) < lowest:
        gears = "top gear" if len(config.gated_gears) == 1 else _gears(config)
        out["not_top_gear"] = f"never in {gears} (highest gear seen: {round(gear.peak)})"
    speed = signals.get("speed_mps")
    if speed is not None and speed.peak is not None and speed.peak * 3.6 < config.min_speed_kmh:
        out["speed_low"] = (
            f"speed never reached {config.min_speed_kmh:.0f} km/h "
            f"(highest {speed.peak * 3.6:.0f} km/h)"
        )
    return out


def explain_conditions(
    conditions: Mapping[str, int],
    refused: int,
    signals: Mapping[str, SignalReport],
    config: PipelineConfig,
    gearbox: str | None = None,
    top: int = 5,
) -> list[str]:
    """Why samples were refused, as at most `top` sentences: first what the log never did
    (top gear, the lowest speed), then the failing conditions met by at least 1 % of the
    refused samples (`refused`, also the base of the shares), most frequent first."""
    never = _never(signals, config)
    out = list(never.values())
    ranked = sorted(conditions.items(), key=lambda kv: (-kv[1], kv[0]))
    for reason, n in ranked:
        if len(out) >= top:
            break
        if n < 0.01 * refused or reason in never:
            continue
        share = f"in {100.0 * n / refused:.0f} % of the refused samples" if refused else ""
        if reason.startswith(("stale:", "invalid:")):
            out.append(_signal_sentence(reason, share, signals, config))
        elif reason == "not_top_gear":
            out.append(f"not in {_gears(config)} {share}")
        elif reason == "speed_low":
            out.append(f"below {config.min_speed_kmh:.0f} km/h {share}")
        elif reason == "speed_high":
            out.append(f"above {config.max_speed_kmh:.0f} km/h {share}")
        elif reason == "braking":
            out.append(f"braking {share}")
        elif reason == "clutch_open":
            lockup = signals.get("lockup_engaged")
            if gearbox == "torque_converter" and lockup is not None and lockup.peak != 1.0:
                out.append("torque converter lockup never engaged (ETC1 SPN 573)")
            else:
                out.append(f"{DRIVELINE_WORDS.get(gearbox or 'manual', 'driveline open')} {share}")
        elif reason == "implausible:accel_mps2":
            group = ACCEL_GROUPS.get(config.accel_source, "?")
            out.append(
                f"acceleration ({group}) inconsistent with the change of wheel speed {share}"
            )
        elif reason == "no_reference_torque":
            out.append(
                "no engine reference torque: no EC1 from the engine (give the reference torque "
                "in the settings)"
            )
        else:
            out.append(f"{reason} {share}")
    return [sentence.strip() for sentence in out]


__all__ = ["WORDS", "explain_conditions"]
