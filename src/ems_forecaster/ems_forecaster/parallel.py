"""Training work on every core: tasks in worker processes that each hold the data once.

A model's leads are fitted independently of each other (`NetLoadForecaster.fit_leads`), so a
training is one task per lead, and a fit on 2 cores is the fit on one, bit for bit: every task
is single-threaded with a fixed seed.
"""

from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing
import os

import numpy as np

_SHARED: list = []  # a worker's copy of the arrays its tasks read, set once per process


def shared() -> list:
    """The arrays the running :class:`Workers` gave every worker (read-only by convention)."""
    return _SHARED


def _hold(*arrays) -> None:
    _SHARED[:] = arrays


class Workers:
    """Runs tasks in ``workers`` processes that each hold ``arrays`` once (spawned: no fork of a
    process with threads), or here one after the other where processes are not allowed (in a
    daemonic process, such as a Dask worker) or one would do. Default: one per core.
    """

    def __init__(self, workers: int | None, n_tasks: int, arrays: tuple):
        self.n = min(max(n_tasks, 1), workers or os.cpu_count() or 1)
        if multiprocessing.current_process().daemon:
            self.n = 1
        self.arrays, self.pool = arrays, None

    def __enter__(self) -> "Workers":
        if self.n > 1:
            self.pool = concurrent.futures.ProcessPoolExecutor(
                self.n,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_hold,
                initargs=self.arrays,
            )
        else:
            _hold(*self.arrays)
        return self

    def run(self, tasks, then) -> None:
        """Run every (fn, args) task, one per worker at a time; ``then(task, result)``, called
        here as each ends, returns new tasks, which go before those still waiting.
        """
        waiting = collections.deque(tasks)
        if self.pool is None:
            while waiting:
                task = waiting.popleft()
                waiting.extendleft(reversed(then(task, task[0](*task[1]))))
            return
        running = {}
        while waiting or running:
            while waiting and len(running) < self.n:
                task = waiting.popleft()
                running[self.pool.submit(task[0], *task[1])] = task
            done, _ = concurrent.futures.wait(running, return_when="FIRST_COMPLETED")
            for future in done:
                waiting.extendleft(reversed(then(running.pop(future), future.result())))

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
        _SHARED.clear()


def fit_lead(settings: dict, buildings, lead: int):
    """One lead of a model with ``settings``, fitted on the shared (load, solar, exogenous,
    exogenous names) of ``buildings`` (column indices; None: all): its booster as text and its
    least squares (a worker's task).
    """
    from .model import NetLoadForecaster

    load, solar, exogenous, names = _SHARED
    if buildings is not None:
        load, solar = load[:, buildings], solar[:, buildings]
    model = NetLoadForecaster.from_settings(settings)
    [(booster, linear)] = model.fit_leads(load, solar, exogenous, names, [lead])
    return booster.model_to_string(), linear


def joined(settings: dict, names, parts, training: dict):
    """The fitted model of ``parts`` [(booster text, least squares)] of leads 1..n in order."""
    import lightgbm as lgb

    from .model import NetLoadForecaster

    boosters = [lgb.Booster(model_str=text) for text, _ in parts]
    return NetLoadForecaster.from_parts(
        settings, names, boosters, [linear for _, linear in parts], training
    )


def fit(model, load, solar, exogenous, names, training=None, progress=True, workers=None):
    """A fitted copy of ``model``: ``model.fit(...)`` on every core, one task per lead, the same
    model bit for bit.
    """
    from tqdm.auto import tqdm

    settings, leads = model.settings(), range(1, model.n_leads + 1)
    arrays = (np.asarray(load, float), np.asarray(solar, float), np.asarray(exogenous, float))
    parts = {}

    def then(task, result):
        parts[task[1][2]] = result
        bar.update()
        return []

    with tqdm(total=len(leads), desc="forecaster leads", disable=not progress) as bar:
        with Workers(workers, len(leads), (*arrays, tuple(names))) as pool:
            pool.run([(fit_lead, (settings, None, lead)) for lead in leads], then)
    counts = {"hours": arrays[0].shape[0], "n_buildings": arrays[0].shape[1]}
    return joined(settings, names, [parts[lead] for lead in leads], training or counts)
