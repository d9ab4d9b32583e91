"""``ems tune``: choose settings on a validation phase, never on the test phase.

The search space is a YAML file of config keys, each with its candidate values. The search is
coordinate descent from the config's own values: for each key in the file's order, every
candidate (the others at the best so far) runs as an in-process closed loop, the cells of a key
together on Dask (:func:`ems_bringup.sweep.run_cells`); the key takes the candidate of the lowest
study score, the incumbent on a tie. Passes repeat until one changes nothing (``passes`` at most).

Every trial is stored at once (``trials/<id>.json``, its id made of the tuned values), so a
killed search run again reruns nothing it has. The output folder gets ``trials.csv`` (every
trial in the order run, with the step of the search that ran it), ``search.md`` (the same as a
table), ``search.json``, ``search.png`` and ``params.yaml``: the config with the chosen values,
ready for ``ems run --config``.

Phase 3 is the test set: the search refuses it, and ``final_phases`` runs the chosen settings
once per phase (``final/phase_<p>.json``; run again, the stored result is read, not rerun while
the chosen settings are the same).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pandas as pd
import yaml

from .config import KEYS, ConfigError, load_config
from .sweep import cell_id, collect, dask_client, run_cells

TEST_PHASE = "3"
VALIDATION_PHASES = ("1", "2")
# the keys that say what the search runs on; the space cannot move them
FIXED_KEYS = ("site", "phase", "buildings", "district", "start_step", "hours")
# of those, the ones the search itself sets (--phase; all of the phase's buildings)
SEARCH_SETS = ("phase", "buildings")
# the challenge's weighting of its three phases (buildings 1-5, 6-10, 11-17)
CHALLENGE_WEIGHTS = {"1": 0.2, "2": 0.3, "3": 0.5}


def read_space(path) -> dict[str, list]:
    """The search space of the YAML file at ``path``: config key -> candidate values (in order).

    ConfigError names the file and the key: an unknown key, a data key, no candidates, or a
    candidate the key's rules refuse.
    """
    path = pathlib.Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"space: no such file {path}") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"space: cannot read {path} ({exc})") from None
    if not isinstance(doc, dict) or not doc:
        raise ConfigError(f"space: {path} needs a mapping of config keys to lists of values")
    space = {}
    for key, values in doc.items():
        key = str(key)
        if key not in KEYS:
            raise ConfigError(f"{key}: unknown key in {path} (known: {', '.join(KEYS)})")
        if key in FIXED_KEYS:
            raise ConfigError(f"{key}: {path} cannot tune the data a search runs on")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{key}: {path} needs a non-empty list of values")
        space[key] = list(dict.fromkeys(values))
    return space


def check_phase(phase: str) -> str:
    """The validation phase a search runs on; phase 3 (the test set) is refused."""
    phase = str(phase)
    if phase == TEST_PHASE:
        raise ConfigError(
            "phase: 3 is the test set; choose settings on phase 1 or 2 and run phase 3 once "
            "with --final-phases 3"
        )
    if phase not in VALIDATION_PHASES:
        raise ConfigError(f"phase: {phase!r}, expected one of {', '.join(VALIDATION_PHASES)}")
    return phase


def trial_id(values: dict) -> str:
    """A stable name of a trial from its tuned values."""
    return cell_id(values)


def better(candidate: float, incumbent: float) -> bool:
    """Whether a candidate's score beats the incumbent's (lower; a tie keeps the incumbent)."""
    return candidate < incumbent - 1e-12


class Search:
    """One coordinate-descent search of a space on a validation phase, stored in ``out``."""

    def __init__(
        self,
        space: dict[str, list],
        out,
        config=None,
        sets: dict | None = None,
        phase: str = "2",
        passes: int = 2,
    ):
        if passes < 1:
            raise ConfigError(f"--passes: must be >= 1, got {passes}")
        sets = dict(sets or {})
        for key in SEARCH_SETS:
            if key in sets:
                raise ConfigError(f"{key}: set by the search (--phase), not with --set")
        self.phase, self.passes = check_phase(phase), int(passes)
        self.config, self.sets = config, sets
        self.base = load_config(config, {**sets, "phase": self.phase, "buildings": ""})
        if self.base["site"]:
            raise ConfigError(
                f"site: {self.base['site']} has no validation phases; ems tune chooses on a "
                "CityLearn phase (compare settings on a site's own window with ems sweep)"
            )
        self.space = {  # each candidate coerced and checked beside the base (a copy)
            key: list(dict.fromkeys(self.config_of({key: v})[key] for v in values))
            for key, values in space.items()
        }
        self._scores: dict[str, float] = {}
        self.out = pathlib.Path(out)
        self.store = self.out / "trials"
        self.log: list[dict] = []  # every trial asked for, in order: id, pass, key, values

    def config_of(self, values: dict, phase: str | None = None) -> dict:
        """The full, validated config of a trial (on ``phase``, default the search's)."""
        return load_config(
            self.config,
            {**self.sets, **values, "phase": phase or self.phase, "buildings": ""},
        )

    def score(self, tid: str) -> float:
        """The stored study score of a trial (read once)."""
        if tid not in self._scores:
            self._scores[tid] = float(collect(self.store, [tid], []).iloc[0]["study_score"])
        return self._scores[tid]

    def run(self, scheduler=None, workers=None, progress: bool = True) -> dict:
        """Search; the chosen values (also written to the folder's files)."""
        self.store.mkdir(parents=True, exist_ok=True)
        current = {k: self.base[k] for k in self.space}
        start = [(0, "start", current)]  # run beside the first key's candidates
        with dask_client(scheduler, workers) as client:
            for n in range(1, self.passes + 1):
                moved = False
                for key, values in self.space.items():
                    candidates = [{**current, key: v} for v in values]
                    self._ensure(client, start + [(n, key, c) for c in candidates], progress)
                    start = []
                    best = current
                    for c in candidates:
                        if better(self.score(trial_id(c)), self.score(trial_id(best))):
                            best = c
                    if best != current:
                        moved, current = True, best
                    self.write(current)  # the state so far, should the search be stopped
                    if progress:
                        print(
                            f"ems tune: pass {n}, {key} = {current[key]!r} "
                            f"(phase {self.phase} score {self.score(trial_id(current)):.5f})"
                        )
                if not moved:
                    break
        self.write(current)
        return current

    def _ensure(self, client, asks, progress: bool) -> None:
        pending = []
        for n, key, values in asks:
            tid = trial_id(values)
            self.log.append({"id": tid, "pass": n, "key": key, **values})
            if not (self.store / f"{tid}.json").exists() and tid not in [p[0] for p in pending]:
                pending.append((tid, values, self.config_of(values)))
        if pending:
            failed = run_cells(client, pending, self.store, progress, "ems tune")
            if failed:
                raise RuntimeError(
                    f"{len(failed)} trial(s) failed (see {self.store}/*.error.txt): "
                    f"{', '.join(failed)}"
                )

    # ------------------------------------------------------------------ outputs
    def trials(self) -> pd.DataFrame:
        """Every trial once, in the order first run, with its step of the search and results."""
        log = pd.DataFrame(self.log).drop_duplicates("id")
        table = collect(self.store, list(log["id"]), list(self.space))
        table.insert(0, "id", list(log["id"]))
        table.insert(1, "pass", list(log["pass"]))
        table.insert(2, "step", list(log["key"]))
        return table

    def write(self, chosen: dict) -> None:
        """trials.csv, search.json, search.png and params.yaml of the search's state."""
        table = self.trials()
        table.to_csv(self.out / "trials.csv", index=False)
        best = self.score(trial_id(chosen))
        doc = {
            "phase": self.phase,
            "space": self.space,
            "sets": self.sets,
            "passes": self.passes,
            "trials": len(table),
            "chosen": chosen,
            "chosen_id": trial_id(chosen),
            "score": best,
            "start": {k: self.base[k] for k in self.space},
            "start_score": self.score(trial_id({k: self.base[k] for k in self.space})),
        }
        (self.out / "search.json").write_text(json.dumps(doc, indent=2, default=str))
        params = {**load_config(self.config, self.sets), **chosen}
        header = (
            f"chosen by `ems tune` on phase {self.phase} (score {best:.5f}, {len(table)} "
            "trials: trials.csv beside this file); phase 3 was not run in the search"
        )
        (self.out / "params.yaml").write_text(params_text(params, header))
        plot_search(table, list(self.space), chosen, self.phase, self.out / "search.png")
        (self.out / "search.md").write_text(
            search_markdown(table, list(self.space), chosen, self.phase)
        )

    def final(self, chosen: dict, phases, scheduler=None, workers=None, progress=True) -> dict:
        """Run the chosen settings once on each of ``phases``; {phase: result row}.

        A phase already run with these settings is read from ``final/``, not run again.
        """
        store = self.out / "final"
        store.mkdir(parents=True, exist_ok=True)
        ids = {str(p): f"phase_{p}" for p in phases if str(p) != self.phase}
        pending = []
        for phase, fid in ids.items():
            path = store / f"{fid}.json"
            if path.exists() and json.loads(path.read_text())["grid"] == chosen:
                continue
            path.unlink(missing_ok=True)
            pending.append((fid, chosen, self.config_of(chosen, phase)))
        if pending:
            with dask_client(scheduler, workers) as client:
                failed = run_cells(client, pending, store, progress, "ems tune: final")
            if failed:
                raise RuntimeError(f"final run(s) failed (see {store}/*.error.txt)")
        scores = {self.phase: self.score(trial_id(chosen))}
        for path in sorted(store.glob("phase_*.json")):  # every phase run with these settings
            if json.loads(path.read_text())["grid"] == chosen:
                scores[path.stem[6:]] = float(
                    collect(store, [path.stem], []).iloc[0]["study_score"]
                )
        doc = {"chosen": chosen, "scores": scores}
        if set(CHALLENGE_WEIGHTS) <= set(scores):
            doc["challenge_score"] = challenge_score(scores)
        (self.out / "final.json").write_text(json.dumps(doc, indent=2, default=str))
        return doc


def search_markdown(table: pd.DataFrame, keys: list[str], chosen: dict, phase: str) -> str:
    """Every trial as a Markdown table, in the order run; the chosen one in bold."""
    head = ["pass", "step", *keys, f"phase {phase} score", "cost", "carbon", "grid", "MAE"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, row in table.iterrows():
        mark = "**" if all(row[k] == chosen[k] for k in keys) else ""
        cells = [str(row["pass"]), str(row["step"]), *(f"{row[k]:g}" for k in keys)]
        cells.append(f"{mark}{row['study_score']:.5f}{mark}")
        cells += [f"{row[k]:.4f}" for k in ("cost", "carbon", "grid", "mae")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def challenge_score(scores: dict) -> float:
    """The challenge's weighting: 0.2 S(phase 1) + 0.3 S(phase 2) + 0.5 S(phase 3)."""
    return float(sum(w * float(scores[p]) for p, w in CHALLENGE_WEIGHTS.items()))


def params_text(values: dict, header: str) -> str:
    """A params file (``/**: ros__parameters:``) of ``values`` under a comment ``header``."""
    doc = {"/**": {"ros__parameters": {k: _plain(v) for k, v in values.items()}}}
    return f"# {header}\n" + yaml.safe_dump(doc, sort_keys=False)


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value


def plot_search(table: pd.DataFrame, keys: list[str], chosen: dict, phase: str, path) -> None:
    """One panel per tuned key (score against its candidates, the others held where the search
    held them, one line per pass; the chosen values ringed) and the best score so far against
    the trial number.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys) + 1, figsize=(3.2 * (len(keys) + 1), 3.2), dpi=110)
    for ax, key in zip(axes, keys):
        others = [k for k in keys if k != key]
        labels = []  # the panel's text values, in order of appearance
        for n, step in table[table["step"] == key].groupby("pass"):
            held = step.iloc[0][others]
            line = table[(table[others] == held).all(axis=1)].sort_values(key)
            hit = line[(line[keys] == pd.Series(chosen)[keys]).all(axis=1)]
            ax.plot(_axis(line[key], ax, labels), line["study_score"], "o-", label=f"pass {n}")
            ax.plot(_axis(hit[key], ax, labels), hit["study_score"], "o", ms=12, mfc="none", c="r")
        ax.set_xlabel(key, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"phase {phase} score (lower is better)")
    best = np.minimum.accumulate(table["study_score"].to_numpy())
    axes[-1].plot(np.arange(1, len(best) + 1), best, "k-", drawstyle="steps-post")
    axes[-1].set_xlabel("trial")
    axes[-1].set_title("best so far", fontsize=9)
    axes[-1].grid(alpha=0.3)
    fig.suptitle(f"ems tune on phase {phase}: every trial (chosen: red ring)", fontsize=10)
    if table["pass"].max() > 1:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _axis(values: pd.Series, ax, labels: list) -> np.ndarray:
    """The x positions of a key's values: the numbers themselves, else (text, booleans) their
    rank among the panel's ``labels`` (extended in place), which label the ticks.
    """
    if pd.api.types.is_numeric_dtype(values) and not pd.api.types.is_bool_dtype(values):
        return values.to_numpy(dtype=float)
    for value in map(str, values):
        if value not in labels:
            labels.append(value)
    ax.set_xticks(range(len(labels)), labels, fontsize=7)
    return np.array([labels.index(str(v)) for v in values], dtype=float)
