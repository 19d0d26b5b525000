"""The daemon's configuration: the example file, defaults, and one-line errors with exit 78."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from vlsd.cli import main
from vlsd.config import (
    DEFAULT_STATE_FILE,
    MAX_CONFIG_BYTES,
    DaemonConfig,
    config_keys,
    load_config,
    packaged_model_path,
    parse_config,
)
from vlsd.errors import EX_CONFIG, ConfigError

EXAMPLE = Path(__file__).resolve().parent.parent / "systemd" / "vlsd.yaml"


def leaf_keys(data: dict[str, Any], prefix: str = "") -> set[str]:
    out: set[str] = set()
    for key, value in data.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict) and full != "truck.sources":
            out |= leaf_keys(value, full + ".")
        else:
            out.add(full)
    return out


def test_example_file_loads_and_documents_every_key_with_its_default() -> None:
    example = load_config(EXAMPLE)
    defaults = parse_config({})
    assert example.bus == defaults.bus
    assert example.j1939 == defaults.j1939
    assert example.truck == defaults.truck
    assert example.aggregate_config() == defaults.aggregate_config()
    for key in ("model", "broadcast_period_s", "status_period_s", "state_file", "log_level"):
        assert getattr(example, key) == getattr(defaults, key)
    with open(EXAMPLE) as f:
        written = leaf_keys(yaml.safe_load(f))
    all_keys = set(config_keys())
    leaves = {k for k in all_keys if not any(o.startswith(k + ".") for o in all_keys)}
    assert written == leaves


def test_defaults_and_derived_settings() -> None:
    cfg = parse_config(None)
    assert cfg == DaemonConfig()
    assert cfg.state_file == DEFAULT_STATE_FILE
    assert cfg.model_path() == packaged_model_path()
    assert cfg.model_path().name == "N4.npz"
    assert cfg.aggregate_config().min_separation_s == 4.0  # bench/activation.py's choice
    assert cfg.j1939.full_name.arbitrary_address_capable == 1


def test_values_reach_the_pipeline_node_and_aggregator() -> None:
    cfg = parse_config(
        {
            "bus": {"interface": "virtual", "channel": "x", "bitrate": 500000},
            "j1939": {"source_address": 0x90, "arbitrary_address_capable": False},
            "truck": {
                "top_gear": 12,
                "accel_source": "wheel",
                "reference_torque_nm": 2100,
                "sources": {"CCVS1": 0},
            },
            "aggregation": {
                "min_windows": 5,
                "min_separation_s": 10,
                "activation": {"min_mean_pedal_pct": 40},
                "fit": {"carry_sigmas": 2},
            },
            "state_file": None,
            "model": "/opt/m.npz",
        }
    )
    p = cfg.pipeline_config()
    assert (p.top_gear, p.accel_source, p.reference_torque_nm) == (12, "wheel", 2100.0)
    assert p.sources == {"CCVS1": 0}
    assert cfg.bus.bitrate == 500000 and cfg.j1939.source_address == 0x90
    assert cfg.j1939.full_name.arbitrary_address_capable == 0
    agg = cfg.aggregate_config()
    assert agg.min_windows == 5 and agg.activation.min_mean_pedal_pct == 40.0
    assert agg.min_separation_s == 10.0 and agg.fit.carry_sigmas == 2.0
    assert cfg.state_file is None and str(cfg.model_path()) == "/opt/m.npz"


BAD = [
    (
        "j1939: {source_address: 300}",
        "config: j1939.source_address: expected an integer 0..253, but got 300",
    ),
    (
        "j1939: {source_address: 12.5}",
        "j1939.source_address: expected an integer 0..253, but got 12.5",
    ),
    (
        "j1939: {source_address: true}",
        "j1939.source_address: expected an integer 0..253, but got true",
    ),
    (
        "j1939: {arbitrary_address_capable: 1}",
        "j1939.arbitrary_address_capable: expected true or false, but got 1",
    ),
    (
        "j1939: {name: {function: 256}}",
        "j1939.name.function: expected an integer 0..255, but got 256",
    ),
    (
        "j1939: {name: {arbitrary_address_capable: 1}}",
        "j1939.name.arbitrary_address_capable: expected one of",
    ),
    (
        "bus: {bitrat: 250000}",
        "bus.bitrat: expected one of interface, channel, bitrate, but got an unknown key",
    ),
    ("bus: {interface: socketcann}", "bus.interface: expected one of"),
    ("bus: {channel: ''}", "bus.channel: expected a non-empty string, but got ''"),
    ("bus: can0", "bus: expected a mapping of keys, but got 'can0'"),
    (
        "truck: {accel_source: gps}",
        "truck.accel_source: expected one of vdc2, accs, wheel, but got 'gps'",
    ),
    (
        "truck: {reference_torque_nm: -5}",
        "truck.reference_torque_nm: expected a number 1..64255 or null, but got -5",
    ),
    (
        "truck: {curb_mass_kg: .inf}",
        "truck.curb_mass_kg: expected a number in (0, 642550], but got inf",
    ),
    ("truck: {sources: {CCVS2: 0}}", "truck.sources.CCVS2: expected one of EEC1"),
    (
        "truck: {sources: {CCVS1: 254}}",
        "truck.sources.CCVS1: expected an integer 0..253, but got 254",
    ),
    ("broadcast_period_s: 0", "broadcast_period_s: expected a number 0.1..60, but got 0"),
    ("status_period_s: fast", "status_period_s: expected a number 0.1..60, but got 'fast'"),
    (
        "log_level: verbose",
        "log_level: expected one of debug, info, warning, error, but got 'verbose'",
    ),
    ("model: [a, b]", "model: expected a non-empty string or null, but got a list"),
    (
        "aggregation: {max_spread_pct: 0}",
        "aggregation.max_spread_pct: expected a number in (0, 100], but got 0",
    ),
    (
        "aggregation: {activation: {min_mean_pedal_pct: .nan}}",
        "aggregation.activation.min_mean_pedal_pct: expected a number 0..100, but got nan",
    ),
    (
        "aggregation: {min_windows: 0}",
        "aggregation.min_windows: expected an integer 1..1000, but got 0",
    ),
    ("aggregation: {loading_stop: 60}", "aggregation.loading_stop: expected one of"),
    (
        "aggregation: {fit: {carry_sigmas: -1}}",
        "aggregation.fit.carry_sigmas: expected a number 0..100, but got -1",
    ),
    (
        "aggregation: {fit: {min_gated_seconds: -1}}",
        "aggregation.fit.min_gated_seconds: expected an integer 0..100000, but got -1",
    ),
    (
        "aggregation: {network_wait_gated_s: -5}",
        "aggregation.network_wait_gated_s: expected a number 0..3600, but got -5",
    ),
    ("verbose: true", "verbose: expected one of bus, j1939, truck"),
    ("- bus\n- truck\n", "config: expected a mapping of keys at the top level, but got a list"),
    ("? [a, b]\n: 1\n", "config: expected a name as each key, but got a list on line 1"),
    ("bus:\n  ? {x: 1}\n  : 2\n", "expected a name as each key, but got a mapping on line 2"),
    ("[" * 100_000, "expected YAML, but got nesting too deep"),
    (
        "bus: {channel: a}\nbus: {channel: b}\n",
        "config: bus: expected each key once, but got it again on line 2",
    ),
    ("bus: {channel: [}\n", "not valid YAML (line 1"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_values_are_one_line_naming_key_value_and_expectation(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "vlsd.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert message in str(err)
    assert "\n" not in str(err)
    assert err.exit_code == EX_CONFIG


@pytest.mark.parametrize(
    ("text", "message"),
    [
        BAD[0],
        BAD[6],
        BAD[-2],
        BAD[-1],
        (
            "state_file: /nonexistent-folder/state.json",
            "state_file: expected a file in an existing",
        ),
    ],
)
def test_cli_prints_one_line_and_exits_78(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    path = tmp_path / "vlsd.yaml"
    path.write_text(text)
    assert main(["run", "--config", str(path)]) == EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: config: ") and message in err[0]


def test_cli_missing_file_and_bad_override(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nope.yaml"
    assert main(["run", "--config", str(missing)]) == EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: config: cannot read {missing}: No such file or directory"]
    assert main(["run", "--interface", "nosuchbus", "--state-file", "none"]) == EX_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bus.interface: expected one of" in err[0]


@pytest.mark.parametrize("kind", ["dev_zero", "huge_file"])
def test_a_config_beyond_its_size_bound_is_refused_unread(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "vlsd.yaml"
    if kind == "dev_zero":
        path.symlink_to("/dev/zero")  # endless: reading it all would never end
    else:
        with open(path, "wb") as f:  # sparse, 100 MB
            f.truncate(100 * 1024 * 1024)
    with pytest.raises(
        ConfigError,
        match=f"expected a configuration file of at most {MAX_CONFIG_BYTES // 1024} KiB",
    ):
        load_config(path)


def test_the_grade_rule_can_be_switched_off_with_inf(tmp_path: Path) -> None:
    """`.inf` is taken where the key's range is open upwards (max_grade_pct), nowhere else."""
    path = tmp_path / "vlsd.yaml"
    path.write_text("aggregation:\n  activation:\n    max_grade_pct: .inf\n")
    assert load_config(path).aggregate_config().activation.max_grade_pct == math.inf
    path.write_text("aggregation:\n  max_spread_pct: .inf\n")
    with pytest.raises(ConfigError, match="max_spread_pct"):
        load_config(path)
