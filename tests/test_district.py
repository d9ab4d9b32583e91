"""Districts of any size tiled from the real buildings (ems_site.district); `ems run` on one."""

import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import ems
from ems_site.district import CLIP, SHIFT_HOURS, copies, tile
from ems_site.source import community_data, of_params


@pytest.fixture(scope="module")
def phase3():
    return community_data(phase="3")


def test_the_real_buildings_come_first_unchanged(phase3):
    d = tile(phase3, 20, seed=0)
    b = len(phase3.building_ids)
    assert len(d.building_ids) == 20 and len(set(d.building_ids)) == 20
    assert d.building_ids[:b] == phase3.building_ids
    np.testing.assert_array_equal(d.non_shiftable_load_kwh[:, :b], phase3.non_shiftable_load_kwh)
    np.testing.assert_array_equal(d.solar_generation_kwh[:, :b], phase3.solar_generation_kwh)
    assert d.batteries[:b] == phase3.batteries
    assert d.building_ids[b] == f"{phase3.building_ids[0]}~1"
    np.testing.assert_array_equal(d.price_per_kwh, phase3.price_per_kwh)  # one tariff
    np.testing.assert_array_equal(d.exogenous, phase3.exogenous)  # one weather


def test_a_copy_is_its_building_scaled_and_shifted(phase3):
    d = tile(phase3, 40, seed=3)
    for i, c in enumerate(copies(len(phase3.building_ids), 40, 3)):
        src_load = phase3.non_shiftable_load_kwh[:, c.source]
        np.testing.assert_allclose(
            d.non_shiftable_load_kwh[:, i], np.roll(src_load, c.shift_steps) * c.load_factor
        )
        assert d.non_shiftable_load_kwh[:, i].sum() == pytest.approx(
            src_load.sum() * c.load_factor
        )  # a shift moves energy in time, never adds any
        assert CLIP[0] <= c.load_factor <= CLIP[1] and CLIP[0] <= c.pv_factor <= CLIP[1]
        assert abs(c.shift_steps) <= SHIFT_HOURS
        b, s = d.batteries[i], phase3.batteries[c.source]
        assert b.capacity_kwh == pytest.approx(s.capacity_kwh * c.load_factor)
        assert b.nominal_power_kw == pytest.approx(s.nominal_power_kw * c.load_factor)
        assert b.efficiency == s.efficiency
    assert len({(c.load_factor, c.shift_steps) for c in copies(7, 40, 3) if c.j}) == 33


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 60), m=st.integers(1, 60), seed=st.integers(0, 2**31))
def test_a_smaller_district_is_the_start_of_a_larger_one(n, m, seed):
    small, large = sorted((n, m))
    assert copies(5, small, seed) == copies(5, large, seed)[:small]


def test_seeded(phase3):
    a, b, c = tile(phase3, 15, 1), tile(phase3, 15, 1), tile(phase3, 15, 2)
    np.testing.assert_array_equal(a.non_shiftable_load_kwh, b.non_shiftable_load_kwh)
    assert not np.array_equal(a.non_shiftable_load_kwh, c.non_shiftable_load_kwh)


def test_copies_shift_by_whole_hours_at_a_sub_hourly_step():
    assert all(c.shift_steps % 4 == 0 for c in copies(3, 30, 0, steps_per_hour=4))


def test_the_settings_name_the_district(phase3):
    d = of_params({"phase": "3", "buildings": "11,12", "district": 5, "seed": 4})
    assert d.building_ids == (
        "Building_11",
        "Building_12",
        "Building_11~1",
        "Building_12~1",
        "Building_11~2",
    )
    assert of_params({"phase": "3", "district": 0}).building_ids == phase3.building_ids
    with pytest.raises(ValueError, match="district"):
        tile(phase3, 0)


@pytest.mark.graph
def test_ems_run_on_a_district_graph_equals_in_process(tmp_path):
    """The nodes all read the same district (the data keys each declares), so the graph run is
    the in-process run frame for frame."""
    sets = ["--set", "district=16", "--set", "start_step=4000", "--set", "hours=24"]
    sets += ["--set", "horizon=6", "--set", "forecast=perfect"]
    out = {}
    for mode in ("inproc", "graph"):
        proc = ems(
            "run", "--quiet", "--mode", mode, "--out", str(tmp_path / mode), *sets, timeout=600
        )
        out[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
    ts = {m: pd.read_csv(tmp_path / m / "timeseries.csv") for m in out}
    assert ts["graph"]["building_id"].nunique() == 16
    assert "Building_11~1" in set(ts["graph"]["building_id"])
    pd.testing.assert_frame_equal(ts["inproc"], ts["graph"])
    assert out["inproc"]["score"] == out["graph"]["score"]
