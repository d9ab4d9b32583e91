"""The structured interior point method (ems_optimizer/ipm.py) at district scale and at its edges.

tests/test_fhc.py checks it against the plain LP in HiGHS on small random problems; here it meets
PIQP and HiGHS on districts tiled from phase 3, the shapes it is for.
"""

import pathlib

import numpy as np
import pytest
from test_fhc import assert_feasible, random_instance

from ems_bringup.config import ConfigError, load_config
from ems_optimizer import ipm
from ems_optimizer.fhc import FhcProblem
from ems_site.district import tile
from ems_site.source import community_data
from reference_lp import reference_lp

PARAMS = pathlib.Path(__file__).resolve().parents[1] / "src/ems_bringup/config/params.yaml"


def district_instance(n_buildings, n_scenarios, hour, seed=0):
    """The optimiser's input at one hour: a tiled phase-3 district, scenarios ±20 % about the
    truth (independent per building and hour), SOC at half capacity."""
    data = tile(community_data(phase="3"), n_buildings, seed)
    rng = np.random.default_rng(seed + hour)
    net = data.non_shiftable_load_kwh - data.solar_generation_kwh
    cap = np.array([b.capacity_kwh for b in data.batteries])
    truth = net[hour : hour + 24].T
    z = rng.standard_normal((n_scenarios, n_buildings, 24))
    return dict(
        soc0=cap / 2,
        capacity=cap,
        nominal_power=np.array([b.nominal_power_kw for b in data.batteries]),
        efficiency=np.full(n_buildings, 0.91),
        forecast=truth[None] * (1 + 0.2 * z),
        weights=np.full(n_scenarios, 1.0 / n_scenarios),
        price=data.price_per_kwh[hour : hour + 24],
        carbon=data.carbon_kg_per_kwh[hour : hour + 24],
        prev_district_net=float(net[hour - 1].sum()),
    )


@pytest.mark.parametrize("hour", [1000, 5000])
def test_a_district_plan_matches_piqp(hour):
    """21 buildings x 75 scenarios x 24 h: the same optimum, and the same plan up to the
    solvers' tolerance (epsilon's tie-break makes the plan unique)."""
    inst = district_instance(21, 75, hour)
    ours = FhcProblem(21, 24, 75, 0.5, solver="ipm").solve(**inst)
    piqp = FhcProblem(21, 24, 75, 0.5, solver="piqp").solve(**inst)
    assert ours.status == piqp.status == "optimal"
    assert ours.objective == pytest.approx(piqp.objective, rel=1e-7)
    np.testing.assert_allclose(ours.energy_kwh, piqp.energy_kwh, atol=0.05)
    assert_feasible(ours, inst, True)


def test_a_district_plan_matches_the_plain_lp():
    """14 buildings x 10 scenarios against HiGHS on the plain LP (one epigraph per scenario)."""
    inst = district_instance(14, 10, 3000)
    ours = FhcProblem(14, 24, 10, 0.5, solver="ipm").solve(**inst)
    assert ours.status == "optimal"
    assert ours.objective == pytest.approx(reference_lp(inst, 0.5), rel=1e-6)


def test_hourly_efficiencies_match_piqp():
    """A plant-aware planner's efficiency per building and hour."""
    rng = np.random.default_rng(5)
    B, H, N = 4, 12, 6
    inst = random_instance(rng, B, H, N)
    inst["efficiency"] = rng.uniform(0.8, 0.98, (B, H))
    ours = FhcProblem(B, H, N, 0.5, solver="ipm").solve(**inst)
    piqp = FhcProblem(B, H, N, 0.5, solver="piqp").solve(**inst)
    assert ours.status == "optimal"
    assert ours.objective == pytest.approx(piqp.objective, rel=1e-7, abs=1e-10)


def test_serial_and_parallel_kernels_give_the_same_plan(monkeypatch):
    inst = district_instance(7, 75, 7000)
    plans = []
    for threshold in (10**12, 0):  # never parallel, always parallel
        monkeypatch.setattr(ipm, "PARALLEL_FROM", threshold)
        monkeypatch.setattr(ipm, "PARALLEL_FROM_BH", threshold)
        plans.append(FhcProblem(7, 24, 75, 0.5, solver="ipm").solve(**inst))
    assert plans[0].status == plans[1].status == "optimal"
    np.testing.assert_allclose(plans[0].energy_kwh, plans[1].energy_kwh, rtol=0, atol=1e-9)


def test_an_unfinished_solve_is_reported_not_raised(monkeypatch):
    monkeypatch.setattr(ipm, "MAX_ITER", 3)
    sol = FhcProblem(3, 24, 5, 0.5, solver="ipm").solve(
        **random_instance(np.random.default_rng(1), 3, 24, 5)
    )
    assert sol.status == "iteration limit"


def test_a_peak_term_with_ipm_is_a_config_error():
    with pytest.raises(ConfigError, match="^peak_weight: 1.0 needs solver piqp or ipopt"):
        load_config(PARAMS, ["solver=ipm", "peak_weight=1"])
    assert load_config(PARAMS, ["solver=ipm"])["solver"] == "ipm"


@pytest.mark.parametrize("case", ["stalls_near_the_optimum", "singular_at_the_end"])
def test_hours_of_the_stochastic_year_that_once_failed(case):
    """Two optimiser inputs of the study's stochastic graph year (75 gaussian_proportional
    scenarios, phase 3). On the first, rounding took over near the optimum and the iterates
    diverged to the iteration limit; on the second the last Schur complement was singular, which
    raised. Both have an iterate within the tolerances before that: it is the answer."""
    data = np.load(pathlib.Path(__file__).parent / "data" / "ipm" / f"{case}.npz")
    inst = {k: data[k] for k in data.files if k != "switching_weight"}
    inst["prev_district_net"] = float(inst["prev_district_net"])
    B, N = inst["forecast"].shape[1], inst["forecast"].shape[0]
    lam = float(data["switching_weight"])
    ours = FhcProblem(B, 24, N, lam, solver="ipm").solve(**inst)
    piqp = FhcProblem(B, 24, N, lam, solver="piqp").solve(**inst)
    assert ours.status == piqp.status == "optimal"
    assert ours.objective == pytest.approx(piqp.objective, rel=1e-8)


def test_auto_takes_ipm_for_scenarios_and_districts_and_piqp_for_the_rest():
    assert FhcProblem(7, 24, 1, solver="auto").solver == "piqp"  # the deterministic study
    assert FhcProblem(7, 24, 75, solver="auto").solver == "ipm"  # the stochastic one
    assert FhcProblem(250, 24, 1, solver="auto").solver == "ipm"
    assert FhcProblem(7, 24, 75, solver="auto", peak_weight=1.0).solver == "piqp"
    # a reduced copy decides again for its own size
    assert FhcProblem(7, 24, 75, solver="auto").with_scenarios(1).solver == "piqp"
