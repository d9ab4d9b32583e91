"""Districts of any size from the real buildings: tiled copies, each with its own perturbation.

Copy 0 of each building is the building itself; copy j >= 1 of building b (id ``<id>~<j>``) is b
with its load scaled by one factor, its PV by another (each lognormal, sigma ``SIGMA``, clipped
to ``CLIP``), its battery's capacity and power scaled with its load, and all its series shifted
by a whole number of hours (``SHIFT_HOURS`` either way, the year wrapping round). Weather, prices
and carbon are the site's: one district, one weather and one tariff. The draws come from one
generator seeded by ``seed``, copy by copy, so a district of N buildings is the first N of a
larger one. Benchmarks and scale tests get real shapes (the same daily and weekly patterns,
the same PV-load correlation within a building) without identical buildings, whose identical
plans would flatter a decomposition.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .data import CommunityData

SIGMA = 0.2  # lognormal sigma of the load and PV scale factors
CLIP = (0.5, 2.0)  # the factors' range
SHIFT_HOURS = 3  # copies shift by up to this many hours, either way


@dataclasses.dataclass(frozen=True)
class Copy:
    """How copy ``j`` of building ``source`` differs from it."""

    source: int  # index of the real building
    j: int  # 0: the building itself
    load_factor: float = 1.0
    pv_factor: float = 1.0
    shift_steps: int = 0


def copies(n_real: int, n: int, seed: int, steps_per_hour: int = 1) -> list[Copy]:
    """The first ``n`` copies of a district tiled from ``n_real`` buildings."""
    if n_real < 1:
        raise ValueError("district: the data has no buildings to tile")
    rng = np.random.default_rng([seed, 0x5D15])  # its own stream: not the scenarios' draws
    out = []
    for i in range(n):
        b, j = i % n_real, i // n_real
        draw = rng.standard_normal(3)  # drawn for every copy, so prefixes agree
        if j == 0:
            out.append(Copy(b, 0))
            continue
        load, pv = np.clip(np.exp(SIGMA * draw[:2]), *CLIP)
        shift = int(np.clip(np.round(draw[2] * SHIFT_HOURS / 2), -SHIFT_HOURS, SHIFT_HOURS))
        out.append(Copy(b, j, float(load), float(pv), shift * steps_per_hour))
    return out


def tile(data: CommunityData, n: int, seed: int = 0) -> CommunityData:
    """``data`` with ``n`` buildings: its own, then perturbed copies (module docstring)."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"district: expected a number of buildings >= 1, got {n!r}")
    plan = copies(len(data.building_ids), n, seed, data.steps_per_hour)

    def series(a, c: Copy, factor: float):
        return np.roll(a[:, c.source], c.shift_steps) * factor

    load = np.column_stack([series(data.non_shiftable_load_kwh, c, c.load_factor) for c in plan])
    pv = np.column_stack([series(data.solar_generation_kwh, c, c.pv_factor) for c in plan])
    batteries = tuple(
        dataclasses.replace(
            data.batteries[c.source],
            capacity_kwh=data.batteries[c.source].capacity_kwh * c.load_factor,
            nominal_power_kw=data.batteries[c.source].nominal_power_kw * c.load_factor,
        )
        for c in plan
    )
    ids = tuple(
        data.building_ids[c.source] if c.j == 0 else f"{data.building_ids[c.source]}~{c.j}"
        for c in plan
    )
    filled = None
    if data.filled is not None:
        filled = np.column_stack([np.roll(data.filled[:, c.source], c.shift_steps) for c in plan])
    return dataclasses.replace(
        data,
        building_ids=ids,
        non_shiftable_load_kwh=load,
        solar_generation_kwh=pv,
        batteries=batteries,
        filled=filled,
    )
