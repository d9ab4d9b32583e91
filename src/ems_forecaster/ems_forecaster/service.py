"""When the forecaster revises, and what it issues (docs/design.md section 4). Pure core.

At hours with (k - first_step) % v_f == 0 it issues a forecast with horizon H_F = H + v_f - 1,
so that the optimiser still has H hours ahead until the next revision.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
from typing import Callable

import numpy as np

from ems_core.contract import fan_precision


@dataclasses.dataclass(frozen=True)
class IssuedForecast:
    """One issued forecast: point, scenarios and weights, and the origin of the next one."""

    origin_step: int
    next_origin_step: int
    point: np.ndarray  # [B, H_F]
    scenarios: np.ndarray  # [N, B, H_F]
    weights: np.ndarray  # [N]
    method: str

    @property
    def horizon(self) -> int:
        """Hours the forecast covers (H_F)."""
        return self.point.shape[1]


class ForecastService:
    """Feeds observations to a forecaster and issues forecasts on the revision schedule.

    With a scenario ``generator`` each issue carries its N equiprobable scenarios around the point
    forecast; ``level`` (if given) returns the buildings' load levels the generator scales by.
    The fan is issued at the contract's precision (`ems_core.contract.fan_precision`), here, so
    that every consumer, in the graph or in process, sees the same values.

    Stability-aware revision (``revision_blend`` = w > 0): each fresh point forecast is blended
    with the previous issue on the target hours both cover, with a weight that rises linearly from
    0 at the first lead to w at the last: the near leads, which the plan applies, stay fresh; the
    far ones change less from issue to issue (lower MAC_V). Causal: it reads only the previous
    issue.
    """

    def __init__(
        self,
        forecaster,
        v_f: int,
        horizon: int,
        first_step: int,
        method: str,
        generator=None,
        level=None,
        revision_blend: float = 0.0,
        watcher: "ModelWatcher | None" = None,
    ):
        if v_f < 1 or horizon < 1:
            raise ValueError(f"v_f, horizon: must be >= 1, got {v_f}, {horizon}")
        if not 0.0 <= revision_blend < 1.0:
            raise ValueError(f"revision_blend: expected a weight in [0, 1), got {revision_blend}")
        self.revision_blend = float(revision_blend)
        self._last: IssuedForecast | None = None
        self.forecaster = forecaster
        self.v_f = int(v_f)
        self.horizon = int(horizon)
        self.first_step = int(first_step)
        self.method = method
        self.generator = generator
        self.level = level
        self.watcher = watcher  # hot reload of the model file, checked at each revision
        # buildings, exogenous values: a model's columns, else fixed by the first observation taken
        names = getattr(getattr(forecaster, "model", None), "exogenous_names", None)
        self._sizes: tuple[int | None, int | None] = (
            None,
            len(names) if names is not None else None,
        )

    @property
    def n_leads(self) -> int:
        """Leads of each forecast: H + v_f - 1, so the optimiser keeps H hours until the next."""
        return self.horizon + self.v_f - 1

    def is_revision_step(self, step: int) -> bool:
        """Whether a forecast is issued at hour ``step``."""
        return step >= self.first_step and (step - self.first_step) % self.v_f == 0

    def on_observation(
        self, step: int, load_kwh, solar_kwh, exogenous_row
    ) -> IssuedForecast | None:
        """Take hour step-1's data (published at the start of hour ``step``); maybe issue a
        forecast.

        Input that cannot be used raises ValueError naming the field before anything is stored (a
        step past a gap would otherwise reset the forecaster's history first), so the next valid
        observation gives what it would have given without the rejected one.
        """
        load = _checked("non_shiftable_load_kwh", load_kwh, self._sizes[0])
        solar = _checked("solar_generation_kwh", solar_kwh, load.shape[0])
        exogenous = _checked("exogenous_values", exogenous_row, self._sizes[1])
        self.forecaster.observe(step - 1, load, solar, exogenous)
        self._sizes = (load.shape[0], exogenous.shape[0])
        if not self.is_revision_step(step):
            return None
        if self.watcher is not None:  # a retrained model swapped in: forecast with it from now
            self.forecaster = self.watcher.poll(self.forecaster, step)
        point = np.ascontiguousarray(self.forecaster.forecast(step, self.n_leads), dtype=float)
        if not np.all(
            np.isfinite(point)
        ):  # a backstop: bounded, finite input should never get here
            raise ValueError(f"point: the forecast of origin {step} has non-finite values")
        if self.revision_blend and self._last is not None:
            shift = step - self._last.origin_step
            overlap = self.n_leads - shift
            if overlap > 0:
                w = (
                    self.revision_blend
                    * np.arange(self.n_leads)[:overlap]
                    / max(1, self.n_leads - 1)
                )
                point[:, :overlap] = (1.0 - w) * point[:, :overlap] + w * self._last.point[
                    :, shift:
                ]
        if self.generator is None:
            scenarios = point[np.newaxis]
        else:
            level = None if self.level is None else self.level()
            scenarios = np.ascontiguousarray(self.generator.draw(step, point, level))
            if not np.all(scenarios == point):  # the point repeated (the oracle's) stays exact
                scenarios = fan_precision(scenarios)
        n = scenarios.shape[0]
        self._last = IssuedForecast(
            origin_step=step,
            next_origin_step=step + self.v_f,
            point=point,
            scenarios=scenarios,
            weights=np.full(n, 1.0 / n),
            method=self.method,
        )
        return self._last


# Beyond this magnitude (kWh per building and hour, or an exogenous value) an input is a unit or
# encoding error, not data; the model's features square it, so it would overflow into inf.
MAX_ABS = 1e6


def _checked(field: str, values, length: int | None) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size < 1 or (length is not None and array.shape != (length,)):
        raise ValueError(
            f"{field}: expected shape ({length if length is not None else 'n >= 1'},), "
            f"got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(
            f"{field}: non-finite value at index {int(np.flatnonzero(~np.isfinite(array))[0])}"
        )
    if np.max(np.abs(array)) > MAX_ABS:
        raise ValueError(
            f"{field}: |value| {np.max(np.abs(array)):.3g} > {MAX_ABS:g} (wrong units?)"
        )
    return array


def file_signature(path) -> tuple[int, int, int]:
    """(inode, mtime in ns, size) of a file: an atomic swap (``os.replace``) changes the inode."""
    st = os.stat(path)
    return st.st_ino, st.st_mtime_ns, st.st_size


def file_digest(path) -> str:
    """The sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class ModelWatcher:
    """Hot reload: watches a model file and hands the service a forecaster on the new model when
    the file's bytes change (a retrain swapped one in, ``ems_forecaster.retrain``).

    :meth:`poll` costs one ``stat`` while the file's (inode, mtime, size) stay as they were; when
    they change its sha256 is compared with the served model's, and only new bytes are loaded:
    ``load(path)`` gives the model, ``rebuild(model, forecaster)`` the forecaster on it (the old
    one's history replayed into it). A file that is missing, fails to load or does not fit keeps
    the old model; each outcome is reported once to ``report(ok, message)`` (and kept in
    :attr:`events`), and a failed file is tried again only when it changes again.
    """

    def __init__(
        self,
        path,
        load: Callable,
        rebuild: Callable,
        report: Callable[[bool, str], None] | None = None,
    ):
        self.path = pathlib.Path(path)
        self._load, self._rebuild, self._report = load, rebuild, report
        self.signature = file_signature(self.path)
        self.digest = file_digest(self.path)
        self._refused: str | None = None  # the digest of the last file that failed
        self.events: list[tuple[bool, str]] = []
        self.reloads = 0

    def _say(self, ok: bool, message: str) -> None:
        self.events.append((ok, message))
        if self._report is not None:
            self._report(ok, message)

    def poll(self, forecaster, step: int | None = None):
        """``forecaster``, or one on the file's new model if it changed and loads."""
        at = "" if step is None else f"step {step}: "
        try:
            signature = file_signature(self.path)
        except OSError as exc:
            if self.signature is not None:
                self.signature = None
                self._say(False, f"{at}{self.path}: {exc.strerror}; keeping the model served")
            return forecaster
        if signature == self.signature:
            return forecaster
        self.signature = signature
        try:
            digest = file_digest(self.path)
        except OSError as exc:
            self._say(False, f"{at}{self.path}: {exc.strerror}; keeping the model served")
            return forecaster
        if digest in (self.digest, self._refused):
            return forecaster
        old = self.digest
        try:
            fresh = self._rebuild(self._load(self.path), forecaster)
        except Exception as exc:  # noqa: BLE001 — a bad file never stops the forecasts
            self._refused = digest
            self._say(
                False,
                f"{at}{self.path} changed (sha256 {digest[:12]}) but cannot serve: "
                f"{' '.join(str(exc).split())}; keeping the model served (sha256 {old[:12]})",
            )
            return forecaster
        self.digest, self._refused = digest, None
        self.reloads += 1
        self._say(True, f"{at}reloaded {self.path} (sha256 {old[:12]} -> {digest[:12]})")
        return fresh
