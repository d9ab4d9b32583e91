"""The simulated community: data, batteries and the hour-by-hour record (pure core, no ROS).

Hour ``start`` is the uncontrolled first row (as CityLearn's first time step: no battery energy);
control runs from ``start + 1``. At the start of hour k the community reports hour k-1
(``observation(k)``), then applies the energy requested for hour k (``apply(k, request)``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .battery import Battery
from .dataset import EXOGENOUS_COLUMNS, CommunityData

TIMESERIES_COLUMNS = (
    "step",
    "building_id",
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "requested_energy_kwh",
    "battery_energy_kwh",
    "soc_kwh",
    "net_consumption_kwh",
    "net_consumption_no_battery_kwh",
    "price_per_kwh",
    "carbon_kg_per_kwh",
)


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the community publishes at the start of hour ``step`` (arrays per building)."""

    step: int
    building_ids: tuple[str, ...]
    non_shiftable_load_kwh: np.ndarray
    solar_generation_kwh: np.ndarray
    battery_energy_kwh: np.ndarray
    net_consumption_kwh: np.ndarray
    soc_kwh: np.ndarray
    capacity_kwh: np.ndarray
    nominal_power_kw: np.ndarray
    efficiency: np.ndarray
    price_per_kwh: np.ndarray  # hours step .. step+Hp-1
    carbon_kg_per_kwh: np.ndarray
    previous_price_per_kwh: float  # hour step-1
    previous_carbon_kg_per_kwh: float
    exogenous_names: tuple[str, ...]
    exogenous_values: np.ndarray  # row step-1
    done: bool


class Community:
    """Batteries driven through ``hours`` hours of ``data`` from ``start``."""

    def __init__(
        self,
        data: CommunityData,
        start: int = 0,
        hours: int | None = None,
        price_horizon: int = 24,
        initial_soc_kwh=None,
        initial_capacity_kwh=None,
    ):
        """``initial_soc_kwh`` / ``initial_capacity_kwh`` (per building) resume batteries where a
        recorded run left them (default: CityLearn's empty, new batteries).
        """
        hours = data.n_steps - start if hours is None else int(hours)
        if not 0 <= start < data.n_steps:
            raise ValueError(f"start_step: {start} outside 0..{data.n_steps - 1}")
        if hours < 2 or start + hours > data.n_steps:
            raise ValueError(
                f"hours: {hours} must be >= 2 and start_step + hours <= {data.n_steps}"
            )
        self.data = data
        self.start = start
        self.hours = hours
        self.price_horizon = price_horizon
        self.batteries = [
            Battery(
                b.capacity_kwh,
                b.nominal_power_kw,
                b.efficiency,
                b.capacity_loss_coefficient,
                b.loss_coefficient,
                step_hours=data.step_hours,
            )
            for b in data.batteries
        ]
        for name, values in (
            ("initial_soc_kwh", initial_soc_kwh),
            ("initial_capacity_kwh", initial_capacity_kwh),
        ):
            if values is not None and (
                np.shape(values) != (len(self.batteries),) or not np.all(np.isfinite(values))
            ):
                raise ValueError(
                    f"{name}: expected {len(self.batteries)} finite values, got {values}"
                )
        for i, bat in enumerate(self.batteries):
            if initial_capacity_kwh is not None:
                bat.capacity_kwh = bat._previous_capacity_kwh = float(initial_capacity_kwh[i])
            if initial_soc_kwh is not None:
                bat.soc_kwh = float(np.clip(initial_soc_kwh[i], 0.0, bat.capacity_kwh))
        n = len(data.building_ids)
        self.requested = np.zeros((hours, n))
        self.applied = np.zeros((hours, n))
        self.soc_end = np.zeros((hours, n))
        self.next_step = start  # the hour that apply() expects next

    @property
    def end(self) -> int:
        """One past the last simulated hour."""
        return self.start + self.hours

    @property
    def n_buildings(self) -> int:
        """The number of buildings."""
        return len(self.data.building_ids)

    def _window(self, series: np.ndarray, step: int) -> np.ndarray:
        """Hours step .. step+Hp-1 of a yearly series, wrapping past the end of the data."""
        return series[np.arange(step, step + self.price_horizon) % series.shape[0]]

    def measured(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The measured inputs the observation of hour ``step`` carries, which no battery moves:
        hour step-1's load, solar generation and exogenous row (copies). A simulation knows them
        before it has applied hour step-2's energy; the node announces them a step ahead.
        """
        if not self.start < step <= self.end:
            raise ValueError(f"step: {step} outside {self.start + 1}..{self.end}")
        d = self.data
        return (
            d.non_shiftable_load_kwh[step - 1].copy(),
            d.solar_generation_kwh[step - 1].copy(),
            d.exogenous[step - 1].copy(),
        )

    def observation(self, step: int) -> Observation:
        """What the community reports at the start of hour ``step``: hour step-1 and prices on."""
        load, solar, exogenous = self.measured(step)
        i = step - 1 - self.start
        d = self.data
        return Observation(
            step=step,
            building_ids=d.building_ids,
            non_shiftable_load_kwh=load,
            solar_generation_kwh=solar,
            battery_energy_kwh=self.applied[i].copy(),
            net_consumption_kwh=load - solar + self.applied[i],
            soc_kwh=np.array([b.soc_kwh for b in self.batteries]),
            capacity_kwh=np.array([b.capacity_kwh for b in self.batteries]),
            nominal_power_kw=np.array([b.nominal_power_kw for b in self.batteries]),
            efficiency=np.array([b.efficiency for b in self.batteries]),
            price_per_kwh=self._window(d.price_per_kwh, step),
            carbon_kg_per_kwh=self._window(d.carbon_kg_per_kwh, step),
            previous_price_per_kwh=float(d.price_per_kwh[step - 1]),
            previous_carbon_kg_per_kwh=float(d.carbon_kg_per_kwh[step - 1]),
            exogenous_names=EXOGENOUS_COLUMNS,
            exogenous_values=exogenous,
            done=step == self.end,
        )

    def apply(self, step: int, request_kwh: np.ndarray) -> np.ndarray:
        """Apply hour ``step``'s requested energies (the first hour applies none).

        Returns what was applied.
        """
        if step != self.next_step:
            raise ValueError(f"step: expected {self.next_step}, got {step}")
        request = np.asarray(request_kwh, dtype=float)
        if request.shape != (self.n_buildings,):
            raise ValueError(
                f"request_kwh: expected {self.n_buildings} values, got shape {request.shape}"
            )
        if not np.all(np.isfinite(request)):
            raise ValueError("request_kwh: non-finite value")
        i = step - self.start
        if step == self.start:
            request = np.zeros_like(request)
        else:
            self.applied[i] = [b.charge(e) for b, e in zip(self.batteries, request)]
        self.requested[i] = request
        self.soc_end[i] = [b.soc_kwh for b in self.batteries]
        self.next_step += 1
        return self.applied[i].copy()

    @property
    def finished(self) -> bool:
        """Whether every hour of the run has been applied."""
        return self.next_step == self.end

    def timeseries(self):
        """The run's record as a long DataFrame, one row per hour and building.

        See docs/design.md section 6.
        """
        import pandas as pd

        d = self.data
        n_done = self.next_step - self.start
        rows = slice(self.start, self.start + n_done)
        load = d.non_shiftable_load_kwh[rows]
        solar = d.solar_generation_kwh[rows]
        applied = self.applied[:n_done]
        shape = load.shape
        columns = {
            "step": np.repeat(np.arange(self.start, self.start + n_done), shape[1]),
            "building_id": np.tile(np.array(d.building_ids), n_done),
            "non_shiftable_load_kwh": load.ravel(),
            "solar_generation_kwh": solar.ravel(),
            "requested_energy_kwh": self.requested[:n_done].ravel(),
            "battery_energy_kwh": applied.ravel(),
            "soc_kwh": self.soc_end[:n_done].ravel(),
            "net_consumption_kwh": (load - solar + applied).ravel(),
            "net_consumption_no_battery_kwh": (load - solar).ravel(),
            "price_per_kwh": np.repeat(d.price_per_kwh[rows], shape[1]),
            "carbon_kg_per_kwh": np.repeat(d.carbon_kg_per_kwh[rows], shape[1]),
        }
        frame = pd.DataFrame(columns, columns=list(TIMESERIES_COLUMNS))
        return self._site_columns(frame, rows, shape[1])

    def _site_columns(self, frame, rows, n_buildings):
        """A site's own columns after the standard ones (see :func:`add_site_columns`)."""
        filled = None if self.data.filled is None else self.data.filled[rows].ravel()
        steps = np.arange(self.data.n_steps)[rows]  # rows: a slice of the data's steps
        return add_site_columns(self.data, frame, np.repeat(steps, n_buildings), filled)


def add_site_columns(data, frame, steps, filled=None):
    """A site's own columns after the standard ones, where the CityLearn phases have none, for a
    frame whose rows are at data rows ``steps``: ``time`` (the step's local start),
    ``step_minutes``, ``export_price_per_kwh``, ``kpi_window`` (the calendar-month window label)
    and ``filled`` (a gap was filled; given per row).
    """
    d = data
    plain = (
        d.step_minutes == 60
        and d.export_price_per_kwh is None
        and d.window_labels() is None
        and d.filled is None
    )
    if plain or d.timestamps is None:
        return frame
    steps = np.asarray(steps, dtype=np.int64)
    frame["time"] = d.local_times()[steps].strftime("%Y-%m-%dT%H:%M:%S%z").to_numpy()
    frame["step_minutes"] = d.step_minutes
    if d.export_price_per_kwh is not None:
        frame["export_price_per_kwh"] = d.export_price_per_kwh[steps]
    labels = d.window_labels()
    if labels is not None:
        frame["kpi_window"] = labels[steps]
    if filled is not None:
        frame["filled"] = filled
    return frame
