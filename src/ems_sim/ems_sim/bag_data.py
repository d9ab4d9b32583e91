"""A community's data read back from a bag: what a replay simulates instead of the CityLearn
files.

An observation published at the start of hour k carries hour k-1's load, solar and exogenous row
and the tariff and carbon of hours k .. k+Hp-1, so a bag's observations hold every series a
community needs for the hours they cover. The batteries come from the bag's custom data (the
recorder of a run stores their specs) or, for a bag without it, from the first observation with
CityLearn's default coefficients.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from .bag import bag_custom_data, ems_typestore, read_bag
from .dataset import EXOGENOUS_COLUMNS, BatterySpec, CommunityData, DatasetError


@dataclasses.dataclass(frozen=True)
class RecordedRun:
    """A recorded run's community data, the hours it covered and the bag's custom data."""

    data: CommunityData  # arrays indexed by absolute hour, as a CityLearn phase's
    start_step: int
    hours: int
    custom_data: dict


def battery_custom_data(batteries) -> str:
    """The batteries' specs as the JSON a bag's custom data stores under ``ems.batteries``."""
    return json.dumps([dataclasses.asdict(b) for b in batteries])


def _check_observation(o, ids: tuple, names: tuple) -> None:
    """An observation a replay can use, or DatasetError naming its step and field."""
    where = f"observation of step {int(o.step)}"
    if tuple(o.building_ids) != ids:
        raise DatasetError(
            f"building_ids: the {where} has {list(o.building_ids)}, the first one {list(ids)}"
        )
    if tuple(o.exogenous_names) != names:
        raise DatasetError(f"exogenous_names: the {where} differs from the first one's")
    sizes = {
        "non_shiftable_load_kwh": len(ids),
        "solar_generation_kwh": len(ids),
        "exogenous_values": len(names),
        "price_per_kwh": None,
        "carbon_kg_per_kwh": None,
    }
    for field, size in sizes.items():
        values = np.asarray(getattr(o, field), float)
        if size is not None and values.shape != (size,):
            raise DatasetError(f"{field}: the {where} has {values.size} values, expected {size}")
        if not np.all(np.isfinite(values)):
            raise DatasetError(f"{field}: the {where} has a non-finite value")
        if field != "exogenous_values" and np.any(values < 0):
            raise DatasetError(f"{field}: the {where} has a negative value {values.min()!r}")
    if len(o.price_per_kwh) != int(o.price_horizon) or len(o.carbon_kg_per_kwh) != int(
        o.price_horizon
    ):
        raise DatasetError(
            f"price_horizon: the {where} says {int(o.price_horizon)} hours, its price_per_kwh has "
            f"{len(o.price_per_kwh)} and carbon_kg_per_kwh {len(o.carbon_kg_per_kwh)}"
        )
    for field in ("previous_price_per_kwh", "previous_carbon_kg_per_kwh"):
        value = float(getattr(o, field))
        if not (np.isfinite(value) and value >= 0):
            raise DatasetError(
                f"{field}: the {where} has {value!r} (expected a finite value >= 0)"
            )


def recorded_run(bag: str | pathlib.Path) -> RecordedRun:
    """The run a bag recorded, for a replay to simulate; DatasetError naming what is unusable."""
    bag = pathlib.Path(bag)
    store = ems_typestore()
    obs = []
    for i, m in enumerate(read_bag(bag, ["/ems/observation"])):
        try:
            obs.append(store.deserialize_cdr(m.data, m.msgtype))
        except Exception as exc:  # rosbags' SerdeError and the struct/Unicode errors under it
            raise DatasetError(
                f"bag: observation message {i} (t = {m.log_time_ns} ns) of {bag} "
                "cannot be decoded "
                f"({type(exc).__name__}: {exc})"
            ) from None
    if len(obs) < 2:
        raise DatasetError(f"bag: {bag} has {len(obs)} observations; a replay needs at least 2")
    ids = tuple(obs[0].building_ids)
    names = tuple(obs[0].exogenous_names)
    if names != EXOGENOUS_COLUMNS:
        raise DatasetError(
            f"exogenous_names: the bag's {names[:3]}... are not the simulator's columns"
        )
    start, end = int(obs[0].step) - 1, int(obs[-1].step)
    steps = [int(o.step) for o in obs]
    if steps != list(range(start + 1, end + 1)):
        missing = sorted(set(range(start + 1, end + 1)) - set(steps))
        if missing:
            raise DatasetError(
                f"step: observations of hours {missing[:5]}... are missing from bag {bag} "
                "(repair or trim the bag)"
            )
        raise DatasetError(
            f"step: bag {bag} has repeated or out-of-order observations (steps {steps[:8]}...)"
        )
    for o in obs:
        _check_observation(o, ids, names)
    hp = int(obs[-1].price_horizon)
    n, b = end + hp, len(ids)
    load, solar = np.full((n, b), np.nan), np.full((n, b), np.nan)
    price, carbon = np.full(n, np.nan), np.full(n, np.nan)
    exogenous = np.full((n, len(names)), np.nan)
    for o in obs:
        k = int(o.step)
        load[k - 1], solar[k - 1], exogenous[k - 1] = (
            o.non_shiftable_load_kwh,
            o.solar_generation_kwh,
            o.exogenous_values,
        )
        price[k - 1], carbon[k - 1] = o.previous_price_per_kwh, o.previous_carbon_kg_per_kwh
        price[k : k + len(o.price_per_kwh)] = o.price_per_kwh
        carbon[k : k + len(o.carbon_kg_per_kwh)] = o.carbon_kg_per_kwh
    custom = bag_custom_data(bag)
    if "ems.batteries" in custom:
        try:
            batteries = tuple(BatterySpec(**spec) for spec in json.loads(custom["ems.batteries"]))
        except (
            TypeError,
            ValueError,
        ) as exc:  # not JSON, not a list of specs, or other attributes
            raise DatasetError(
                f"ems.batteries: the bag's battery specs cannot be read ({exc})"
            ) from None
    else:
        first = obs[0]
        for field in ("capacity_kwh", "nominal_power_kw", "efficiency"):
            values = np.asarray(getattr(first, field), float)
            if values.shape != (b,) or not np.all(np.isfinite(values)) or np.any(values <= 0):
                raise DatasetError(
                    f"{field}: the first observation needs {b} finite values > 0 "
                    "(no ems.batteries in the bag)"
                )
        batteries = tuple(
            BatterySpec(
                float(first.capacity_kwh[i]),
                float(first.nominal_power_kw[i]),
                float(first.efficiency[i]),
                1e-5,
                0.0,
            )
            for i in range(b)
        )
    if len(batteries) != b:
        raise DatasetError(f"ems.batteries: {len(batteries)} specs for {b} buildings")
    phase = custom.get("ems.phase", "bag")
    # hours before the run are never read by a community starting at `start`; zeros keep them
    # finite
    for a in (load, solar, exogenous, price, carbon):
        a[:start] = 0.0
    data = CommunityData(phase, ids, load, solar, price, carbon, exogenous, batteries)
    return RecordedRun(data, start, end - start, custom)


def last_observation(bag: str | pathlib.Path):
    """The newest observation a bag holds (where a killed community got to)."""
    store = ems_typestore()
    last = None
    for m in read_bag(bag, ["/ems/observation"]):
        last = m
    if last is None:
        raise DatasetError(f"resume_bag: {bag} has no observation to resume from")
    return store.deserialize_cdr(last.data, last.msgtype)
