"""Bad input at the edges (issue 7, item 3): every message handler, fuzzed with hypothesis.

Each handler gets real ems_msgs messages built from a valid one by zero or more random
corruptions (NaN, inf, huge, negative, zero values; dropped, extra or emptied array entries; wrong
counts, origins and building ids). The property for each: either a ValueError whose message names
one of the message's fields, or a valid result (finite, of the right shape); never another
exception, never NaN in an output; a non-finite value in a field the handler reads is always
rejected; and a rejected input leaves the handler as if it had never come (checked by feeding the
same stream without the rejected inputs to a fresh handler and comparing every output).
"""

from __future__ import annotations

import math
import threading
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_core.schedule import ReplanSchedule
from ems_msgs.msg import BatteryPlan, CommunityObservation, ScenarioForecast

NAN, INF = float("nan"), float("inf")
NONFINITE = ("nan", "inf", "-inf")
ARRAY_KINDS = NONFINITE + ("huge", "big", "negative", "zero", "drop", "extra", "empty")
SCALAR_KINDS = NONFINITE + ("huge", "negative", "zero")
IDS = ["Building_1", "Building_2"]
B = len(IDS)


def fuzz(examples: int):
    """No example database in the tree; no wall-clock deadline (a solve or a model's predict
    takes milliseconds, more on a loaded machine)."""
    return settings(max_examples=examples, deadline=None, database=None)


def _corrupt_value(kind: str, value: float) -> float:
    return {
        "nan": NAN,
        "inf": INF,
        "-inf": -INF,
        "huge": 1e300,
        "big": 1e7,
        "negative": -abs(value) - 1.0,
        "zero": 0.0,
    }[kind]


@st.composite
def corrupted(draw, valid: dict, fields: dict, max_changes: int = 2, min_changes: int = 0):
    """``valid`` message fields, with up to ``max_changes`` corruptions of ``fields``
    (name -> "array", "scalar", "uint" or "ids"). Returns (fields, [(field, kind), ...])."""
    out = {k: (list(v) if isinstance(v, list) else v) for k, v in valid.items()}
    touched = []
    # each field at most once, so that ``touched`` says what the field finally holds
    for field in draw(
        st.lists(
            st.sampled_from(sorted(fields)),
            min_size=min_changes,
            max_size=max_changes,
            unique=True,
        )
    ):
        what = fields[field]
        if what == "array":
            kind = draw(st.sampled_from(ARRAY_KINDS))
            values = out[field]
            if kind == "drop":
                values = values[:-1]
            elif kind == "extra":
                values = values + [1.0]
            elif kind == "empty":
                values = []
            elif values:
                i = draw(st.integers(0, len(values) - 1))
                values = values[:i] + [_corrupt_value(kind, values[i])] + values[i + 1 :]
            out[field] = values
        elif what == "scalar":
            kind = draw(st.sampled_from(SCALAR_KINDS))
            out[field] = _corrupt_value(kind, out[field])
        elif what == "uint":
            kind = "int"
            out[field] = draw(st.one_of(st.integers(0, 80), st.just(2**32 - 1)))
        else:  # building ids
            kind = draw(st.sampled_from(("drop", "extra", "rename", "empty")))
            ids = out[field]
            out[field] = {
                "drop": ids[:-1],
                "extra": ids + ["Building_99"],
                "rename": ["Building_99"] + ids[1:],
                "empty": [],
            }[kind]
        touched.append((field, kind))
    return out, touched


def outcome(call, names):
    """(True, result) or (False, error); a ValueError must name one of ``names``,
    anything else fails."""
    try:
        return True, call()
    except ValueError as exc:
        assert any(n in str(exc) for n in names), f"error names none of the fields: {exc!r}"
        return False, exc


def nonfinite_in(touched, read_fields) -> bool:
    return any(field in read_fields and kind in NONFINITE for field, kind in touched)


floats = st.floats(-3.0, 3.0, allow_nan=False)


# -- the optimiser: effective_forecast and the planner ------------------------------------------
FORECAST_FIELDS = {
    "origin_step": "uint",
    "next_origin_step": "uint",
    "n_scenarios": "uint",
    "horizon": "uint",
    "building_ids": "ids",
    "point": "array",
    "scenarios": "array",
    "weights": "array",
}


@st.composite
def forecast_fields(draw, origin=None, v_f=None, n=None, leads=None, b=B):
    n = draw(st.integers(1, 3)) if n is None else n
    leads = draw(st.integers(1, 6)) if leads is None else leads
    origin = draw(st.integers(0, 100)) if origin is None else origin
    v_f = draw(st.integers(1, 3)) if v_f is None else v_f
    point = draw(st.lists(floats, min_size=b * leads, max_size=b * leads))
    spread = draw(st.lists(floats, min_size=n * b * leads, max_size=n * b * leads))
    return dict(
        origin_step=origin,
        next_origin_step=origin + v_f,
        n_scenarios=n,
        horizon=leads,
        building_ids=(IDS * 2)[:b],
        point=point,
        scenarios=[p + 0.1 * s for p, s in zip(point * n, spread)] if n > 1 else list(point),
        weights=[1.0 / n] * n,
        method="fuzz",
    )


@given(data=st.data())
@fuzz(150)
def test_effective_forecast_names_the_field_or_gives_a_finite_forecast(data):
    from ems_optimizer.optimizer_node import effective_forecast

    fields, touched = data.draw(corrupted(data.draw(forecast_fields()), FORECAST_FIELDS, 3))
    msg = ScenarioForecast(**fields)
    ok, fc = outcome(lambda: effective_forecast(msg), FORECAST_FIELDS)
    if not touched:
        assert ok, fc
    if nonfinite_in(touched, ("scenarios", "weights")):
        assert not ok
    if ok:
        assert fc.scenarios.shape == (msg.n_scenarios, len(msg.building_ids), msg.horizon)
        assert np.all(np.isfinite(fc.scenarios)) and np.all(np.isfinite(fc.weights))
        assert fc.weights.shape == (msg.n_scenarios,) and np.all(fc.weights > 0)
        assert fc.weights.sum() == pytest.approx(1.0, abs=1e-6)
        assert fc.next_origin_step > fc.origin_step


OBS_PLANNER_FIELDS = {
    "step": "uint",
    "net_consumption_kwh": "array",
    "soc_kwh": "array",
    "capacity_kwh": "array",
    "nominal_power_kw": "array",
    "efficiency": "array",
    "price_per_kwh": "array",
    "carbon_kg_per_kwh": "array",
}
OBS_READ_BY_PLANNER = set(OBS_PLANNER_FIELDS) - {"step"}


def observation_fields(step, rng_values=(1.0, -0.5), hp=24, b=B):
    return dict(
        step=step,
        building_ids=(IDS * 2)[:b],
        non_shiftable_load_kwh=[1.5] * b,
        solar_generation_kwh=[0.5] * b,
        battery_energy_kwh=[0.0] * b,
        net_consumption_kwh=list(rng_values)[:b],
        soc_kwh=[1.0] * b,
        capacity_kwh=[6.4] * b,
        nominal_power_kw=[5.0] * b,
        efficiency=[0.9] * b,
        price_horizon=hp,
        price_per_kwh=list(np.linspace(0.2, 0.5, hp)),
        carbon_kg_per_kwh=[0.3] * hp,
        previous_price_per_kwh=0.22,
        previous_carbon_kg_per_kwh=0.3,
        exogenous_names=[],
        exogenous_values=[],
    )


H_PLAN = 12  # >= the planner's default adaptive_max_v


@pytest.fixture(scope="module")
def problems():
    from ems_optimizer.fhc import FhcProblem

    return {n: FhcProblem(B, H_PLAN, n, 0.5) for n in (1, 2, 3)}


def new_planner(problems, v_o, first_step):
    from ems_optimizer.planner import Planner

    planner = Planner(problems[1], ReplanSchedule(first_step, v_o))
    planner._problems.update(problems)  # the sibling problems, built once for the module
    return planner


def check_plan(result, state_fields):
    """A plan the community can apply: finite, [B, H],
    inside the batteries' limits; or a failure."""
    assert result is not None
    if result.ok:
        assert result.energy_kwh.shape == (B, H_PLAN) and result.soc_kwh.shape == (B, H_PLAN)
        assert np.all(np.isfinite(result.energy_kwh)) and np.all(np.isfinite(result.soc_kwh))
        assert math.isfinite(result.objective)
        power = np.asarray(state_fields["nominal_power_kw"])[:, None]
        capacity = np.asarray(state_fields["capacity_kwh"])[:, None]
        assert np.all(np.abs(result.energy_kwh) <= power * (1 + 1e-6) + 1e-6)
        assert np.all(result.soc_kwh >= -1e-6) and np.all(
            result.soc_kwh <= capacity * (1 + 1e-6) + 1e-6
        )
    else:  # the documented failure: no schedule, the status says why (objective NaN by design)
        assert result.energy_kwh.size == 0 and result.status


def same_plan(a, b):
    assert (a is None) == (b is None)
    if a is not None:
        assert a.status == b.status and a.origin_step == b.origin_step
        assert a.forecast_origin_step == b.forecast_origin_step
        np.testing.assert_array_equal(a.energy_kwh, b.energy_kwh)
        np.testing.assert_array_equal(a.soc_kwh, b.soc_kwh)
        assert a.objective == b.objective or (math.isnan(a.objective) and math.isnan(b.objective))


@given(data=st.data())
@fuzz(80)
def test_planner_rejects_bad_observations_and_stays_usable(data, problems):
    from ems_optimizer.optimizer_node import effective_forecast
    from ems_optimizer.planner import PlanningState

    v_o = data.draw(st.sampled_from([1, 2]))
    v_f = data.draw(st.integers(v_o, 3))
    step = data.draw(st.integers(1, 40))
    n = data.draw(st.sampled_from([1, 2]))
    fc = ScenarioForecast(
        **data.draw(forecast_fields(origin=step, v_f=v_f, n=n, leads=H_PLAN + v_f - 1))
    )
    good = observation_fields(step, data.draw(st.tuples(floats, floats)))
    bad, touched = data.draw(corrupted(good, OBS_PLANNER_FIELDS, 2))

    planner, reference = new_planner(problems, v_o, step), new_planner(problems, v_o, step)
    for p in (planner, reference):
        assert p.on_forecast(effective_forecast(fc)) is None
    ok, result = outcome(
        lambda: planner.on_state(PlanningState.from_observation(CommunityObservation(**bad))),
        OBS_PLANNER_FIELDS,
    )
    if not touched:
        assert ok, result
    if nonfinite_in(touched, OBS_READ_BY_PLANNER):
        assert not ok
    if ok:
        if result is not None:
            check_plan(result, bad)
        return
    # rejected: the valid observation gives exactly what it gives a planner
    # that never saw the bad one
    again = planner.on_state(PlanningState.from_observation(CommunityObservation(**good)))
    check_plan(again, good)
    same_plan(
        again, reference.on_state(PlanningState.from_observation(CommunityObservation(**good)))
    )


@given(data=st.data())
@fuzz(80)
def test_planner_rejects_bad_forecasts_and_stays_usable(data, problems):
    from ems_optimizer.optimizer_node import effective_forecast
    from ems_optimizer.planner import PlanningState

    v_f = data.draw(st.integers(1, 3))
    step = data.draw(st.integers(1, 40))
    n = data.draw(st.sampled_from([1, 2]))
    good = data.draw(forecast_fields(origin=step, v_f=v_f, n=n, leads=H_PLAN + v_f - 1))
    bad, touched = data.draw(corrupted(good, FORECAST_FIELDS, 3))
    earlier = data.draw(st.booleans())  # a forecast already held, due for revision at `step`
    obs = CommunityObservation(**observation_fields(step))

    planner, reference = new_planner(problems, 1, step), new_planner(problems, 1, step)
    if earlier:
        old = ScenarioForecast(
            **data.draw(forecast_fields(origin=step - 1, v_f=1, n=1, leads=H_PLAN))
        )
        for p in (planner, reference):
            p.on_forecast(effective_forecast(old))
    ok, result = outcome(
        lambda: planner.on_forecast(effective_forecast(ScenarioForecast(**bad))), FORECAST_FIELDS
    )
    if not touched:
        assert ok, result
    if nonfinite_in(touched, ("scenarios", "weights")):
        assert not ok
    if ok:
        assert result is None  # no state yet
        # whatever forecast was taken, the next observation plans with it or names a field
        ok2, plan = outcome(
            lambda: planner.on_state(PlanningState.from_observation(obs)), FORECAST_FIELDS
        )
        if ok2 and plan is not None:
            check_plan(plan, observation_fields(step))
        return
    for p in (planner, reference):
        assert p.on_forecast(effective_forecast(ScenarioForecast(**good))) is None
    plan = planner.on_state(PlanningState.from_observation(obs))
    check_plan(plan, observation_fields(step))
    same_plan(plan, reference.on_state(PlanningState.from_observation(obs)))


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(capacity_kwh=[0.0, 6.4]), "capacity_kwh"),
        (dict(nominal_power_kw=[5.0, -1.0]), "nominal_power_kw"),
        (dict(efficiency=[1.5, 0.9]), "efficiency"),
        (dict(efficiency=[0.0, 0.9]), "efficiency"),
        (dict(price_per_kwh=[-0.1] * 24), "price_per_kwh"),
        (dict(carbon_kg_per_kwh=[0.3] * 23 + [-1.0]), "carbon_kg_per_kwh"),
        (
            dict(
                net_consumption_kwh=[],
                soc_kwh=[],
                capacity_kwh=[],
                nominal_power_kw=[],
                efficiency=[],
            ),
            "net_consumption_kwh",
        ),
        (
            dict(
                net_consumption_kwh=[1.0] * 3,
                soc_kwh=[1.0] * 3,
                capacity_kwh=[6.4] * 3,
                nominal_power_kw=[5.0] * 3,
                efficiency=[0.9] * 3,
            ),
            "soc_kwh",
        ),  # three buildings for a two-building planner
    ],
)
def test_planner_names_the_observation_field_before_solving(problems, change, field):
    """Found by the fuzz test: these reached FhcProblem.solve, which named its own arguments
    ("capacity", "soc0") and ran after the planner had dropped its pending state."""
    from ems_optimizer.optimizer_node import effective_forecast
    from ems_optimizer.planner import PlanningState

    planner = new_planner(problems, 1, 5)
    planner.on_forecast(effective_forecast(ScenarioForecast(**forecast_fields_fixed(5, H_PLAN))))
    with pytest.raises(ValueError, match=f"^{field}:"):
        planner.on_state(
            PlanningState.from_observation(
                CommunityObservation(**{**observation_fields(5), **change})
            )
        )


def forecast_fields_fixed(origin, leads, b=B, n=1, weights=None):
    return dict(
        origin_step=origin,
        next_origin_step=origin + 1,
        n_scenarios=n,
        horizon=leads,
        building_ids=(IDS * 2)[:b],
        point=[1.0] * (b * leads),
        scenarios=[1.0] * (n * b * leads),
        weights=weights or [1.0 / n] * n,
    )


@pytest.mark.parametrize(
    "fields, field",
    [
        (forecast_fields_fixed(5, H_PLAN, b=3), "building_ids"),  # the planner's problem has two
        (forecast_fields_fixed(5, H_PLAN, n=2, weights=[0.5, 0.7]), "weights"),  # sums to 1.2
        (forecast_fields_fixed(5, H_PLAN, n=2, weights=[1e7, 1e7]), "weights"),
    ],
)
def test_planner_refuses_a_forecast_it_cannot_plan_with(problems, fields, field):
    from ems_optimizer.optimizer_node import effective_forecast
    from ems_optimizer.planner import PlanningState

    planner = new_planner(problems, 1, 5)
    with pytest.raises(ValueError, match=f"^{field}:"):
        planner.on_forecast(effective_forecast(ScenarioForecast(**fields)))
    assert (
        planner.forecasts == []
    )  # not held: the next observation finds no forecast, as if none came
    assert (
        planner.on_state(
            PlanningState.from_observation(CommunityObservation(**observation_fields(5)))
        )
        is None
    )


# -- metrics -------------------------------------------------------------------------------------
OBS_METRICS_FIELDS = {
    "step": "uint",
    "net_consumption_kwh": "array",
    "non_shiftable_load_kwh": "array",
    "solar_generation_kwh": "array",
    "previous_price_per_kwh": "scalar",
    "previous_carbon_kg_per_kwh": "scalar",
    "building_ids": "ids",
}
OBS_READ_BY_METRICS = (
    "net_consumption_kwh",
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "previous_price_per_kwh",
    "previous_carbon_kg_per_kwh",
)
H_METRICS = 3


def _metrics_stream(data, t, v_f):
    """A valid stream of (kind, fields) events of a t-hour run, some corrupted,
    plus stray extras."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2**16)))
    events = []
    for k in range(1, t + 1):
        if (k - 1) % v_f == 0:
            fc = data.draw(
                forecast_fields(
                    origin=k,
                    v_f=v_f,
                    n=data.draw(st.sampled_from([1, 3])),
                    leads=H_METRICS + v_f - 1,
                )
            )
            events.append(("forecast", fc, FORECAST_FIELDS))
        load, solar = rng.uniform(0.5, 2.0, B), rng.uniform(0.0, 1.0, B)
        obs = dict(
            observation_fields(k),
            non_shiftable_load_kwh=load.tolist(),
            solar_generation_kwh=solar.tolist(),
            net_consumption_kwh=(load - solar + rng.uniform(-0.5, 0.5, B)).tolist(),
            previous_price_per_kwh=float(rng.uniform(0.1, 0.5)),
            previous_carbon_kg_per_kwh=float(rng.uniform(0.1, 0.3)),
        )
        events.append(("observation", obs, OBS_METRICS_FIELDS))
    out = []
    for kind, fields, schema in events:
        if (
            data.draw(st.integers(0, 3)) == 0
        ):  # a corrupted copy arrives first, the valid one after
            bad, touched = data.draw(corrupted(fields, schema, 2, min_changes=1))
            if (
                bad != fields
            ):  # (a corruption can leave the value as it was: then it is no corruption)
                out.append((kind, bad, touched))
        out.append((kind, fields, []))
        if data.draw(st.integers(0, 9)) == 0:  # a stray repeat
            out.append((kind, fields, [("repeat", "repeat")]))
    return out


def _feed_metrics(svc, kind, fields):
    if kind == "observation":
        return svc.on_observation_msg(CommunityObservation(**fields))
    return svc.on_forecast_msg(ScenarioForecast(**fields))


@given(data=st.data())
@fuzz(60)
def test_metrics_service_rejects_bad_messages_and_stays_as_if_they_never_came(data):
    from ems_metrics.service import MetricsService

    t, v_f = data.draw(st.integers(2, 8)), data.draw(st.sampled_from([1, 2]))
    stream = _metrics_stream(data, t, v_f)
    svc = MetricsService(H_METRICS, end_step=t)
    accepted, pristine = [], True  # pristine: no corrupted message was taken so far
    for kind, fields, touched in stream:
        ok, out = outcome(
            lambda: _feed_metrics(svc, kind, fields), {**FORECAST_FIELDS, **OBS_METRICS_FIELDS}
        )
        if not touched and pristine:
            assert ok, out  # every valid message of the run is taken, after any rejected one
        pristine = pristine and (ok is False or not touched)
        if nonfinite_in(
            touched, OBS_READ_BY_METRICS + ("point", "scenarios")
        ) and not _scenarios_ignored(fields, touched):
            assert not ok, (kind, touched)
        if ok:
            accepted.append((kind, fields, out))
        report = svc.report()
        assert all(math.isfinite(v) for v in report.values()), report
    # a fresh service fed only what was accepted gives the same outputs, bit for bit
    fresh = MetricsService(H_METRICS, end_step=t)
    for kind, fields, out in accepted:
        again = _feed_metrics(fresh, kind, fields)
        assert again == out
    assert fresh.report() == svc.report()
    if pristine:
        assert "cost" in svc.report() and "mae" in svc.report()  # the valid run was scored


def _scenarios_ignored(fields, touched):
    """A point forecast (N = 1) carries no scenario set the metrics read:
    its scenarios field is unused."""
    return int(fields.get("n_scenarios", 0)) <= 1 and all(
        f == "scenarios" for f, k in touched if k in NONFINITE
    )


def _valid_metrics_service():
    from ems_metrics.service import MetricsService

    svc = MetricsService(H_METRICS, end_step=10)
    svc.on_forecast_msg(ScenarioForecast(**forecast_fields_fixed(1, H_METRICS)))
    svc.on_observation_msg(CommunityObservation(**observation_fields(1)))
    return svc


@pytest.mark.parametrize(
    "kind, fields, field",
    [
        (
            "observation",
            dict(observation_fields(2), previous_price_per_kwh=NAN),
            "previous_price_per_kwh",
        ),
        (
            "observation",
            dict(observation_fields(2), previous_carbon_kg_per_kwh=INF),
            "previous_carbon_kg_per_kwh",
        ),
        (
            "observation",
            observation_fields(1),
            "step",
        ),  # a repeat: its hour would count twice in the KPIs
        (
            "observation",
            dict(
                observation_fields(2),
                net_consumption_kwh=[1.0],
                non_shiftable_load_kwh=[1.5],
                solar_generation_kwh=[0.5],
            ),
            "net_consumption_kwh",
        ),  # one building of two
        (
            "observation",
            dict(observation_fields(2), non_shiftable_load_kwh=[1e300, 1.0]),
            "non_shiftable_load_kwh",
        ),
        (
            "forecast",
            forecast_fields_fixed(2, H_METRICS, n=2, weights=[0.5, 0.5])
            | dict(scenarios=[NAN] * (2 * B * H_METRICS)),
            "scenarios",
        ),
        (
            "forecast",
            forecast_fields_fixed(2, H_METRICS) | dict(n_scenarios=0, weights=[]),
            "n_scenarios",
        ),
        ("forecast", forecast_fields_fixed(2, H_METRICS - 1), "horizon"),  # does not cover H
        (
            "forecast",
            forecast_fields_fixed(2, H_METRICS) | dict(next_origin_step=2),
            "next_origin_step",
        ),
        ("forecast", forecast_fields_fixed(1, H_METRICS), "origin_step"),  # a repeat
        ("forecast", forecast_fields_fixed(2, H_METRICS, b=3), "building_ids"),
        (
            "forecast",
            forecast_fields_fixed(2, H_METRICS) | dict(point=[1e300] * (B * H_METRICS)),
            "point",
        ),
    ],
)
def test_metrics_service_names_the_field_and_keeps_its_state(kind, fields, field):
    """Found by the fuzz test: NaN tariffs, repeats, other building counts and overlapping or
    short forecasts were taken (NaN or silently wrong KPIs and forecast metrics)
    or failed half-way."""
    svc, reference = _valid_metrics_service(), _valid_metrics_service()
    with pytest.raises(ValueError, match=f"^{field}:"):
        _feed_metrics(svc, kind, fields)
    for s in (svc, reference):
        s.on_forecast_msg(ScenarioForecast(**forecast_fields_fixed(2, H_METRICS)))
    assert svc.on_observation_msg(
        CommunityObservation(**observation_fields(2))
    ) == reference.on_observation_msg(CommunityObservation(**observation_fields(2)))


# -- the forecaster ------------------------------------------------------------------------------
N_LEADS = 4


@pytest.fixture(scope="module")
def tiny_model():
    """A real model, tiny: 4 leads, 5 trees, 400 hours of phase 1
    (as conftest's small_model, smaller)."""
    from ems_forecaster.model import NetLoadForecaster
    from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

    d = load_phase("1")
    model = NetLoadForecaster(N_LEADS, seed=0, n_estimators=5)
    model.fit(
        d.non_shiftable_load_kwh[:400],
        d.solar_generation_kwh[:400],
        d.exogenous[:400],
        EXOGENOUS_COLUMNS,
        progress=False,
    )
    return model, d


OBS_FORECASTER_FIELDS = {
    "step": "uint",
    "non_shiftable_load_kwh": "array",
    "solar_generation_kwh": "array",
    "exogenous_values": "array",
}
OBS_READ_BY_FORECASTER = ("non_shiftable_load_kwh", "solar_generation_kwh", "exogenous_values")


def _forecast_service(model, d, kind, v_f, first_step):
    from ems_forecaster.online import OnlineForecaster, PerfectForecaster
    from ems_forecaster.scenarios import GaussianProportional
    from ems_forecaster.service import ForecastService

    horizon = N_LEADS - v_f + 1
    if kind == "perfect":
        return ForecastService(
            PerfectForecaster(d.uncontrollable_net_load_kwh[:, :B]),
            v_f,
            horizon,
            first_step,
            "perfect",
        )
    online = OnlineForecaster(model)
    generator = GaussianProportional(3, seed=0) if kind == "scenarios" else None
    return ForecastService(
        online, v_f, horizon, first_step, kind, generator, online.level if generator else None
    )


def _feed_forecaster(svc, fields):
    msg = CommunityObservation(**fields)  # as ForecasterNode.on_observation passes it on
    return svc.on_observation(
        msg.step,
        np.asarray(msg.non_shiftable_load_kwh),
        np.asarray(msg.solar_generation_kwh),
        np.asarray(msg.exogenous_values),
    )


@given(data=st.data())
@fuzz(40)
def test_forecast_service_rejects_bad_observations_and_stays_as_if_they_never_came(
    data, tiny_model
):
    model, d = tiny_model
    kind = data.draw(st.sampled_from(["point", "scenarios", "perfect"]))
    v_f = data.draw(st.sampled_from([1, 2]))
    start = data.draw(st.integers(0, 300))
    t = data.draw(st.integers(1, 5))
    stream = []
    for k in range(start + 1, start + t + 1):
        good = dict(
            step=k,
            non_shiftable_load_kwh=d.non_shiftable_load_kwh[k - 1, :B].tolist(),
            solar_generation_kwh=d.solar_generation_kwh[k - 1, :B].tolist(),
            exogenous_values=d.exogenous[k - 1].tolist(),
        )
        if data.draw(st.integers(0, 2)) == 0:
            bad, touched = data.draw(corrupted(good, OBS_FORECASTER_FIELDS, 2, min_changes=1))
            if bad != good:
                stream.append((bad, touched))
        stream.append((good, []))

    svc = _forecast_service(model, d, kind, v_f, start + 1)
    accepted, pristine = [], True
    for fields, touched in stream:
        ok, fc = outcome(lambda: _feed_forecaster(svc, fields), OBS_FORECASTER_FIELDS)
        if not touched and pristine:
            assert ok, fc
        pristine = pristine and (ok is False or not touched)
        if nonfinite_in(touched, OBS_READ_BY_FORECASTER):
            assert not ok
        if ok:
            accepted.append((fields, fc))
            if fc is not None:
                n_b = len(fields["non_shiftable_load_kwh"])
                assert fc.point.shape == (n_b, N_LEADS) and np.all(np.isfinite(fc.point))
                assert fc.scenarios.shape[1:] == (n_b, N_LEADS) and np.all(
                    np.isfinite(fc.scenarios)
                )
                assert fc.weights.sum() == pytest.approx(1.0)
    fresh = _forecast_service(model, d, kind, v_f, start + 1)
    for fields, fc in accepted:
        again = _feed_forecaster(fresh, fields)
        assert (again is None) == (fc is None)
        if fc is not None:
            np.testing.assert_array_equal(again.point, fc.point)
            np.testing.assert_array_equal(again.scenarios, fc.scenarios)
            assert (
                again.origin_step == fc.origin_step
                and again.next_origin_step == fc.next_origin_step
            )


def test_a_bad_observation_past_a_gap_keeps_the_forecasters_history(tiny_model):
    """Found by the fuzz test: a step past a gap reset the history before the NaN was seen, so one
    rejected observation cost the forecaster its week of history (and a new building
    count was taken)."""
    model, d = tiny_model

    def rows(k):
        return (
            d.non_shiftable_load_kwh[k - 1, :B],
            d.solar_generation_kwh[k - 1, :B],
            d.exogenous[k - 1],
        )

    svc, reference = (_forecast_service(model, d, "point", 1, 101) for _ in range(2))
    for k in range(101, 104):
        for s in (svc, reference):
            s.on_observation(k, *rows(k))
    load, solar, exogenous = rows(104)
    for bad in [
        (200, [NAN, 1.0], solar, exogenous),
        (200, load[:1], solar[:1], exogenous),
        (104, [1e300, 1.0], solar, exogenous),
        (104, load, solar, exogenous[:-1]),
    ]:
        with pytest.raises(ValueError, match="^(non_shiftable_load_kwh|exogenous_values):"):
            svc.on_observation(*bad)
    np.testing.assert_array_equal(
        svc.on_observation(104, *rows(104)).point, reference.on_observation(104, *rows(104)).point
    )


@pytest.mark.parametrize(
    "plan, field",
    [
        ((3, 1, np.zeros((B, 0))), "commit_steps"),  # a 0-hour plan, once an IndexError
        ((3, 5, np.zeros((B, 2))), "commit_steps"),
    ],
)  # commits past its horizon
def test_plan_book_refuses_a_commitment_beyond_the_plan(plan, field):
    from ems_core.plans import Plan, PlanBook

    book = PlanBook(B)
    with pytest.raises(ValueError, match=f"^{field}:"):
        book.add(Plan(*plan))
    assert book.latest is None


def test_gateway_refuses_a_commitment_beyond_the_plan():
    from ems_core.plans import validate_plan

    with pytest.raises(ValueError, match="^commit_steps:"):
        validate_plan(1, 3, 2, "optimal", ["a"], [0.0, 0.0], ["a"])


# -- the community: its plan validation (CommunityNode.on_plan) and PlanBook ---------------------
PLAN_FIELDS = {
    "origin_step": "uint",
    "horizon": "uint",
    "commit_steps": "uint",
    "energy_kwh": "array",
    "building_ids": "ids",
}


@st.composite
def plan_fields(draw):
    h = draw(st.integers(1, 6))
    return dict(
        origin_step=draw(st.integers(0, 30)),
        horizon=h,
        commit_steps=draw(st.integers(1, h)),
        forecast_origin_step=0,
        building_ids=list(IDS),
        energy_kwh=draw(st.lists(st.floats(-5, 5), min_size=B * h, max_size=B * h)),
        soc_kwh=[1.0] * (B * h),
        status=draw(st.sampled_from(["optimal", "optimal", "Maximum_Iterations_Exceeded"])),
    )


def _community_stub(book):
    """What CommunityNode.on_plan touches of its node, without a ROS graph."""
    from ems_sim.loop import ControlLoop

    community = types.SimpleNamespace(
        n_buildings=B, hours=40, data=types.SimpleNamespace(building_ids=tuple(IDS))
    )
    loop = ControlLoop(community, ReplanSchedule(1, 1), 30.0)
    loop.book = book
    return types.SimpleNamespace(
        record=lambda topic, raw: None,
        loop=loop,
        cv=threading.Condition(),
        plan_replies={},
        get_logger=lambda: types.SimpleNamespace(error=lambda *a: None),
    )


@given(data=st.data())
@fuzz(150)
def test_community_takes_a_plan_it_can_apply_or_rejects_it_by_field(data):
    from rclpy.serialization import serialize_message

    from ems_core.plans import Plan, PlanBook
    from ems_sim.community_node import CommunityNode

    book = PlanBook(B)
    held = Plan(0, 1, np.full((B, 2), 0.25))
    book.add(held)
    fields, touched = data.draw(corrupted(data.draw(plan_fields()), PLAN_FIELDS, 2))
    node = _community_stub(book)
    CommunityNode.on_plan(node, serialize_message(BatteryPlan(**fields)))
    reply = node.plan_replies[fields["origin_step"]]
    if reply.startswith("rejected plan:"):
        assert any(f in reply for f in PLAN_FIELDS), reply
        assert book.latest is held  # the plan held before still applies
    elif fields["status"] == "optimal":
        assert book.latest.origin_step == fields["origin_step"]
    if nonfinite_in(touched, ("energy_kwh",)) and fields["status"] == "optimal":
        assert reply.startswith("rejected plan:")
    plan = book.latest
    for step in range(
        max(0, plan.origin_step - 2), plan.origin_step + plan.horizon + 3
    ):  # each gives an energy and why
        energy, why = book.energy_for(step)
        assert energy.shape == (B,) and np.all(np.isfinite(energy)) and why
        if plan.origin_step <= step < plan.origin_step + plan.commit_steps:
            assert why == "plan"
            np.testing.assert_array_equal(energy, plan.energy_kwh[:, step - plan.origin_step])


@given(
    origin=st.integers(-5, 30),
    commit=st.integers(-2, 8),
    energy=st.lists(st.sampled_from([0.0, 1.0, -2.0, NAN, INF, 1e300]), max_size=14),
    rows=st.integers(0, 3),
)
@fuzz(150)
def test_plan_book_add_names_the_field_or_keeps_every_hour_applicable(
    origin, commit, energy, rows
):
    from ems_core.plans import Plan, PlanBook

    array = np.asarray(energy, float)
    if rows and array.size % rows == 0:
        array = array.reshape(rows, -1)
    book = PlanBook(B)
    ok, _ = outcome(lambda: book.add(Plan(origin, commit, array)), ("energy_kwh", "commit_steps"))
    if not ok:
        assert book.latest is None
        return
    for step in range(origin - 1, origin + book.latest.horizon + 2):
        e, why = book.energy_for(step)
        assert e.shape == (B,) and np.all(np.isfinite(e)) and why


def test_community_applies_any_finite_plan_energy_inside_the_battery_limits():
    """A plan's energies pass as they are (a finite 1e300 included):
    the battery model bounds them."""
    from ems_sim.community import Community
    from ems_sim.dataset import load_phase

    data = load_phase("1", ["1", "2"])
    com = Community(data, start=0, hours=8)
    com.apply(0, np.zeros(B))
    for step, request in enumerate(
        [[1e300, -1e300], [-1e300, 1e300], [5e-324, -0.0], [7.0, -7.0], [0.0, 0.0]], 1
    ):
        applied = com.apply(step, np.asarray(request))
        assert np.all(np.isfinite(applied))
        for b, battery in enumerate(com.batteries):
            assert abs(applied[b]) <= battery.nominal_power_kw + 1e-9
            assert -1e-9 <= battery.soc_kwh <= battery.capacity_kwh + 1e-9


# -- the gateway's plans (gaps the envelope tests leave: random combinations, the store after) ----
@given(data=st.data())
@fuzz(150)
def test_gateway_plan_validation_and_store_never_give_an_unusable_energy(data):
    from ems_core.plans import PlanBook, validate_plan

    fields, touched = data.draw(corrupted(data.draw(plan_fields()), PLAN_FIELDS, 3))
    store = PlanBook(B)
    ok, plan = outcome(
        lambda: validate_plan(
            fields["origin_step"],
            fields["commit_steps"],
            fields["horizon"],
            fields["status"],
            fields["building_ids"],
            fields["energy_kwh"],
            IDS,
        ),
        (*PLAN_FIELDS, "status"),
    )
    if nonfinite_in(touched, ("energy_kwh",)):
        assert not ok
    if not touched and fields["status"] == "optimal":
        assert ok, plan
    if not ok:
        return
    store.add(plan)
    for step in range(
        max(0, plan.origin_step - 2), plan.origin_step + plan.energy_kwh.shape[1] + 3
    ):
        found = store.lookup(step)
        energy, covered = found.energy_kwh, found.committed
        if covered:  # inside its commitment a plan always has an energy
            assert energy is not None
        if energy is not None:
            assert energy.shape == (B,) and np.all(np.isfinite(energy))


# -- the nodes' own catch of ValueError (optional in the brief): the optimiser node --------------
def test_optimizer_node_logs_and_survives_bad_forecasts():
    """OptimizerNode.on_forecast with garbage: logged, nothing raised out of the callback, the
    planner's forecasts unchanged. The node is not spun (nothing arrives from a graph), and its
    domain is one of its own."""
    import os

    import rclpy

    from ems_optimizer.optimizer_node import OptimizerNode

    rclpy.init(domain_id=100 + os.getpid() % 100)
    try:
        node = OptimizerNode()
        node.on_observation(CommunityObservation(**observation_fields(1)))  # builds the planner
        held = list(node.planner.forecasts)
        example = dict(
            origin_step=1,
            next_origin_step=2,
            n_scenarios=1,
            horizon=24,
            building_ids=list(IDS),
            point=[1.0] * (B * 24),
            scenarios=[1.0] * (B * 24),
            weights=[1.0],
        )
        for change in (
            dict(weights=[0.7]),
            dict(scenarios=[NAN] * (B * 24)),
            dict(building_ids=["x", "y"]),
            dict(horizon=0),
            dict(next_origin_step=1),
            dict(n_scenarios=2),
        ):
            node.on_forecast(ScenarioForecast(**{**example, **change}))
            assert node.planner.forecasts == held
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
