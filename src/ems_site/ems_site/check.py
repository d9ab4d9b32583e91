"""``ems site check``: load a site as a run would and summarise it (or name what is wrong)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import format as site_format
from .loader import Notes, load_site


@dataclasses.dataclass(frozen=True)
class Summary:
    """What a site holds, as ``ems site check`` prints it."""

    name: str
    time_zone: str
    step_minutes: int
    start: str  # local time of the first step
    end: str  # local time the last step ends
    steps: int
    buildings: list[dict]
    tariff: str
    carbon: str
    filled: list[str]
    warnings: list[str]

    def lines(self) -> list[str]:
        """The summary as text lines."""
        days = self.steps * self.step_minutes / 1440
        out = [
            f"site {self.name!r}: {len(self.buildings)} building(s), {self.step_minutes}-minute "
            f"steps, time zone {self.time_zone}",
            f"span: {self.start} .. {self.end} ({self.steps} steps, {days:.1f} days)",
            f"tariff: {self.tariff}; carbon: {self.carbon}",
        ]
        for b in self.buildings:
            out.append(
                f"  {b['id']}: battery {b['capacity_kwh']:g} kWh / {b['nominal_power_kw']:g} kW,"
                f" PV {b['pv_kw']:g} kW; mean load {b['mean_load_kw']:.3g} kW, "
                f"PV {b['pv_kwh_per_day']:.3g} kWh/day; {b['filled_steps']} filled step(s)"
            )
        out += [f"filled: {f}" for f in self.filled]
        out += [f"note: {w}" for w in self.warnings]
        out.append("ok: the site loads")
        return out


def check(folder) -> Summary:
    """Load ``folder`` fully (SiteError names the first problem) and summarise it."""
    spec = site_format.read(folder)
    notes = Notes()
    data = load_site(folder, notes=notes)
    local = data.local_times()
    step_h = data.step_hours
    end = local[-1] + (local[1] - local[0]) if len(local) > 1 else local[-1]
    buildings = []
    for i, b in enumerate(spec.buildings):
        filled = 0 if data.filled is None else int(data.filled[:, i].sum())
        buildings.append(
            dict(
                id=b.id,
                capacity_kwh=b.battery.capacity_kwh,
                nominal_power_kw=b.battery.nominal_power_kw,
                pv_kw=b.pv_kw,
                mean_load_kw=float(np.mean(data.non_shiftable_load_kwh[:, i]) / step_h),
                pv_kwh_per_day=float(np.mean(data.solar_generation_kwh[:, i]) * 24 / step_h),
                filled_steps=filled,
            )
        )
    t = spec.tariff
    tariff = {
        "flat": f"flat {t.import_per_kwh:g} import, {t.export_per_kwh:g} export per kWh",
        "time_of_use": f"time of use, {len(t.rules)} rule(s)",
        "series": f"series {t.file}",
    }[t.kind]
    if data.export_price_per_kwh is None:
        tariff += " (exports earn nothing)"
    carbon = spec.carbon_file or f"flat {spec.carbon_kg_per_kwh:g} kg/kWh"
    return Summary(
        name=spec.name,
        time_zone=spec.time_zone,
        step_minutes=spec.step_minutes,
        start=str(local[0]),
        end=str(end),
        steps=data.n_steps,
        buildings=buildings,
        tariff=tariff,
        carbon=carbon,
        filled=notes.filled,
        warnings=notes.warnings,
    )
