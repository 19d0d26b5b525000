"""Training windows from simulated CAN traffic: the grid, determinism, the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlsd.dataset import DatasetSpec, build, digest, range_masses
from vlsd.pipeline import PipelineConfig

SPEC = DatasetSpec(range_t=4, masses=2, manoeuvre_stride=40)  # 2 masses x 11 runs
CONFIG = PipelineConfig(accel_source="wheel")


def test_grid_design_matches_the_paper() -> None:
    full = DatasetSpec(range_t=4).runs()
    assert len(full) == 3960
    assert sum(v for *_rest, v in full) == 495  # validation runs
    assert range_masses(1) == [6800 + 125 * j for j in range(9)]
    assert range_masses(4)[-1] == 10800
    for _mass, _seed, m, lead_in, _v in full[:440]:
        assert 56 <= m.initial_speed_kmh <= 94 and 1.0 <= lead_in <= 4.0


@pytest.fixture(scope="module")
def dataset_pair(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    a = build(SPEC, CONFIG, workers=1, cache=False, progress=False)
    b = build(SPEC, CONFIG, workers=2, cache=False, progress=False)
    return a, b


def test_windows_come_from_the_pipeline_with_true_masses(dataset_pair) -> None:  # type: ignore[no-untyped-def]
    ds, _ = dataset_pair
    assert ds.x.ndim == 3 and ds.x.shape[1:] == (100, 5) and len(ds.x) >= 10
    assert set(ds.y.tolist()) == {6800.0, 10800.0}
    speed_kmh = ds.x[:, :, 0] * 3.6
    assert speed_kmh.min() >= 60.0 and speed_kmh.max() <= 95.0  # the gate held
    assert ds.validation.any() and not ds.validation.all()
    assert sum(ds.rejections.values()) > 0


def test_same_spec_same_dataset_whatever_the_workers(dataset_pair) -> None:  # type: ignore[no-untyped-def]
    a, b = dataset_pair
    assert a.digest == b.digest
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)


def test_cache_by_content_hash(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VLSD_CACHE", str(tmp_path))
    small = DatasetSpec(range_t=1, masses=2, manoeuvre_stride=110)
    first = build(small, CONFIG, workers=1, progress=False)
    files = list((tmp_path / "datasets").iterdir())
    assert len(files) == 1 and first.digest in files[0].name
    again = build(small, CONFIG, workers=1, progress=False)
    np.testing.assert_array_equal(first.x, again.x)
    assert digest(small, PipelineConfig(accel_source="vdc2")) != first.digest
    assert digest(DatasetSpec(range_t=1, masses=2, manoeuvre_stride=110, seed=1), CONFIG) != (
        first.digest
    )


def test_random_conditions_are_seeded_and_span_roads_and_winds() -> None:
    """Every run of a "random" grid has its own road and wind, the same for the same seed;
    grades stay within the motorway's +-5 %, winds within 8 m/s; "flat" is the paper's road."""
    from vlsd.sim.road import parse_road
    from vlsd.sim.wind import parse_wind

    spec = DatasetSpec(range_t=4, conditions="random")
    drawn = [spec.run_conditions(k) for k in range(300)]
    assert drawn == [spec.run_conditions(k) for k in range(300)]
    assert drawn != [DatasetSpec(range_t=4, conditions="random", seed=1).run_conditions(k)
                     for k in range(300)]  # fmt: skip
    kinds = {(road.split(":")[0], wind.split(":")[0]) for road, wind in drawn}
    assert {r for r, _ in kinds} == {"flat", "grade", "hills"}
    assert {w for _, w in kinds} == {"calm", "head", "tail", "gusts"}
    for road, wind in drawn:
        grade = parse_road(road, 3)
        g = 0.0 if grade is None else max(abs(grade(x)) for x in range(0, 3000, 25))
        assert g <= np.arctan(0.05) + 1e-12
        w = parse_wind(wind, 3)
        assert abs(w if isinstance(w, float) else w.mean_mps) <= 8.0
    assert DatasetSpec(range_t=4).run_conditions(7) == ("flat", "calm")
    with pytest.raises(ValueError, match="Expected conditions one of flat, random"):
        DatasetSpec(range_t=4, conditions="hilly")


def test_random_conditions_change_the_windows_not_the_grid(dataset_pair) -> None:  # type: ignore[no-untyped-def]
    """The same manoeuvres at the same masses on random roads: other torques for the same
    pulls (the grade and wind act), the flat dataset unchanged."""
    flat, _ = dataset_pair
    rough = build(
        DatasetSpec(range_t=4, masses=2, manoeuvre_stride=40, conditions="random"),
        CONFIG, workers=1, cache=False, progress=False,
    )  # fmt: skip
    assert rough.digest != flat.digest
    assert set(rough.y.tolist()) == {6800.0, 10800.0}
    torque = 3  # FEATURES: speed, accel, engine speed, torque, pedal
    assert not np.allclose(rough.x[:1, :, torque], flat.x[:1, :, torque])
