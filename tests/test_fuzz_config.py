"""Bad input at the edges (issue 7, item 3): config and data loading, fuzzed.

Config: random ``--set key=value`` overrides and randomly broken params YAML files give a
ConfigError naming the key (or the file), or a config that passes ``validate``.
Data: broken copies of a CityLearn phase folder (missing column or file, empty or non-numeric
cells, negative loads/PV/tariffs, fewer rows in one file, a schema without a battery attribute) and
broken bags (missing hours, NaN fields, wrong lengths) give a DatasetError naming the file (or the
observation's step) and the column (or field), never a silently wrong array.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import tempfile

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_bringup.config import KEYS, ConfigError, load_config, validate
from ems_sim.dataset import (
    CARBON_COLUMN,
    CSV_WEATHER_COLUMNS,
    LOAD_COLUMN,
    PRICE_COLUMN,
    SIM_CALENDAR_COLUMNS,
    SOLAR_COLUMN,
    DatasetError,
    load_phase,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
PARAMS = (
    ROOT / "src" / "ems_bringup" / "config" / "params.yaml"
)  # the source tree's, as KEYS in config.py


def fuzz(examples: int):
    """No example database in the tree;
    no wall-clock deadline (a valid config loads phase data)."""
    return settings(max_examples=examples, deadline=None, database=None)


# -- config: --set overrides ---------------------------------------------------------------------
JUNK = [
    "",
    "0",
    "-1",
    "1",
    "2",
    "3",
    "24",
    "1.5",
    "-0.5",
    "0.999",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e999",
    "true",
    "false",
    "yes",
    "on",
    "None",
    "null",
    "~",
    "[1, 2]",
    "{a: 1}",
    "all",
    "11,12",
    "99",
    "1,1",
    "piqp",
    "ipopt",
    "highs",
    "perfect",
    "point",
    "scenarios",
    "replay",
    "0x10",
    "1_000",
    "1e3",
    " 5 ",
    "8760",
    "100000",
    "\x00",
    "é",
    "٣",
    "Building_11",
    "gaussian_proportional",
    "=",
    "a=b",
    "'3'",
    '"3"',
    "- 1",
    "*a",
    "!!int 3",
]
values = st.one_of(
    st.sampled_from(JUNK),
    st.text(max_size=6),
    st.integers(-5, 10**6).map(str),
    st.floats(allow_nan=True).map(repr),
)
keys = st.one_of(
    st.sampled_from(sorted(KEYS)),
    st.sampled_from(["", " ", "v-f", "V_F", "horizon ", "ünï", "a.b"]),
    st.text(max_size=5),
)


def config_error_names(exc: ConfigError, names) -> bool:
    return any(str(exc).startswith(f"{n}:") for n in names)


@given(
    settings_=st.lists(
        st.one_of(
            st.tuples(keys, values).map(lambda kv: f"{kv[0]}={kv[1]}"),
            st.sampled_from(["", "=", "v_f", "novalue", "=3"]),
        ),
        max_size=4,
    )
)
@fuzz(150)
def test_set_overrides_give_a_named_config_error_or_a_valid_config(settings_):
    try:
        cfg = load_config(PARAMS, settings_)
    except ConfigError as exc:
        named = {s.partition("=")[0].strip() for s in settings_} | set(KEYS) | {"--set"}
        assert config_error_names(exc, named), exc
        return
    # accepted: every key of its type, floats finite, and it passes validate as it is
    assert set(cfg) == set(KEYS)
    for key, kind in KEYS.items():
        assert type(cfg[key]) is kind, (key, cfg[key])
        if kind is float:
            assert math.isfinite(cfg[key]), key
    validate(cfg)


@pytest.mark.parametrize(
    "setting, key",
    [
        ("plan_timeout_s=nan", "plan_timeout_s"),
        ("solve_budget_s=nan", "solve_budget_s"),
        ("bag_split_mb=inf", "bag_split_mb"),
        ("model_efficiency=5", "model_efficiency"),
        ("model_efficiency=nan", "model_efficiency"),
        ("revision_blend=nan", "revision_blend"),
        ("plan_timeout_s=1e999", "plan_timeout_s"),
        ("v_o=30", "v_o"),  # v_o <= v_f, but > horizon 24
    ],
)
def test_set_values_that_used_to_pass(setting, key):
    extra = ["v_f=30"] if key == "v_o" else []
    with pytest.raises(ConfigError, match=f"^{key}:"):
        load_config(PARAMS, [setting, *extra])


# -- config: broken YAML files -------------------------------------------------------------------
YAML_JUNK = [
    "",
    "~",
    "[1, 2]",
    "{a: 1}",
    "!!binary xyz",
    "*anchor",
    "&a 1",
    '"unterminated',
    ": :",
    "\t1",
    "- x",
    "true",
    "yes",
    "1e999",
    ".nan",
    ".inf",
    "-.inf",
    "0o17",
    "2001-12-14",
    "null",
    "[",
    "}",
    "'a'",
    "1:2",
    "!!python/object:os.system ls",
]


@st.composite
def broken_yaml(draw):
    lines = PARAMS.read_text().splitlines()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(
            st.sampled_from(
                ["value", "delete", "insert", "truncate", "duplicate", "indent", "key"]
            )
        )
        i = draw(st.integers(0, max(0, len(lines) - 1)))
        if not lines:
            lines = [""]
        line = lines[i]
        if op == "value" and ":" in line:
            lines[i] = line.split(":", 1)[0] + ": " + draw(st.sampled_from(YAML_JUNK))
        elif op == "delete":
            del lines[i]
        elif op == "insert":
            lines.insert(
                i,
                "    "
                + draw(
                    st.sampled_from(
                        [
                            "extra_key: 1",
                            "1: 2",
                            "null: 3",
                            "? [1, 2]\n    : 3",
                            "v_f: 2",
                            *YAML_JUNK,
                        ]
                    )
                ),
            )
        elif op == "truncate":
            lines = lines[:i] + [line[: draw(st.integers(0, len(line)))]]
        elif op == "duplicate":
            lines.insert(i, line)
        elif op == "indent":
            lines[i] = draw(st.sampled_from(["", "  ", "\t", "      "])) + line.lstrip()
        elif op == "key" and ":" in line:
            lines[i] = "    " + draw(st.text(max_size=4)) + ":" + line.split(":", 1)[1]
    return "\n".join(lines)


@given(text=st.one_of(broken_yaml(), st.text(max_size=40), st.sampled_from(YAML_JUNK)))
@fuzz(150)
def test_broken_params_files_give_a_named_config_error_or_a_valid_config(text):
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "params.yaml"
        path.write_text(text)
        try:
            cfg = load_config(path)
        except ConfigError as exc:
            prefix = str(exc).split(":", 1)[0]
            assert ":" in str(exc) and (
                prefix == "config" or prefix in KEYS or prefix in _keys_as_read(text)
            ), exc
            return
    assert set(cfg) == set(KEYS)
    validate(cfg)


def _keys_as_read(text: str) -> set[str]:
    """The parameter keys of a params file as YAML reads them (null -> 'None'),
    for an unknown key's error."""
    import yaml

    try:
        return {str(k) for k in yaml.safe_load(text)["/**"]["ros__parameters"]}
    except Exception:  # not a params mapping at all: then only "config" may be named
        return set()


@pytest.mark.parametrize(
    "content",
    [
        b"\xff\xfe\x00garbage",
        b"/**:\n  ros__parameters: [1, 2]\n",
        b"/**:\n  ros__parameters: abc\n",
        b"/**:\n  ros__parameters:\n    1: 2\n    v_f: 1\n",
        b"- 1\n- 2\n",
        b"/**: 3\n",
    ],
)
def test_unreadable_or_misshapen_params_files(tmp_path, content):
    path = tmp_path / "params.yaml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=r"^(config|1):"):
        load_config(path)
    with pytest.raises(ConfigError, match="^config:"):
        load_config(tmp_path)  # a folder, not a file


@pytest.mark.parametrize(
    "line, key",
    [
        ("    v_f: true", "v_f"),
        ("    plan_timeout_s: false", "plan_timeout_s"),
        ("    model_path:", "model_path"),
        ("    phase: {a: 1}", "phase"),
        ("    buildings: [[1], 2]", "buildings"),
        ("    seed: [1]", "seed"),
    ],
)
def test_yaml_values_of_the_wrong_type(tmp_path, line, key):
    """YAML's own types: true for a number, an empty value
    (None, once read as the string 'None'), a mapping."""
    lines = [
        line if x.strip().startswith(f"{key}:") else x for x in PARAMS.read_text().splitlines()
    ]
    path = tmp_path / "params.yaml"
    path.write_text("\n".join(lines))
    with pytest.raises(ConfigError, match=f"^{key}:"):
        load_config(path)


# -- data: broken copies of a CityLearn phase folder ---------------------------------------------
FILES = ("schema.json", "Building_1.csv", "weather.csv", "pricing.csv", "carbon_intensity.csv")


@pytest.fixture(scope="module")
def phase_copy(tmp_path_factory):
    """Phase 1's files that building 1 needs, copied byte for byte from the citylearn package."""
    import importlib.resources

    source = importlib.resources.files("citylearn") / "data" / "citylearn_challenge_2022_phase_1"
    root = tmp_path_factory.mktemp("data")
    folder = root / "citylearn_challenge_2022_phase_1"
    folder.mkdir()
    for name in FILES:
        (folder / name).write_bytes((source / name).read_bytes())
    return root


def broken_copy(phase_copy, tmp: pathlib.Path) -> pathlib.Path:
    shutil.copytree(phase_copy, tmp, dirs_exist_ok=True)
    return tmp / "citylearn_challenge_2022_phase_1"


def test_a_byte_copy_loads_exactly_as_the_package(phase_copy):
    a, b = load_phase("1", ["1"], root=phase_copy), load_phase("1", ["1"])
    for field in (
        "non_shiftable_load_kwh",
        "solar_generation_kwh",
        "price_per_kwh",
        "carbon_kg_per_kwh",
        "exogenous",
    ):
        assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), field
    assert a.batteries == b.batteries and a.building_ids == b.building_ids


# (file, column, whether a negative value is wrong): every column load_phase reads
CELLS = [
    ("Building_1.csv", LOAD_COLUMN, True),
    ("Building_1.csv", SOLAR_COLUMN, True),
    *[("Building_1.csv", c, False) for c in SIM_CALENDAR_COLUMNS],
    *[("weather.csv", c, False) for c in CSV_WEATHER_COLUMNS],
    ("pricing.csv", PRICE_COLUMN, True),
    ("carbon_intensity.csv", CARBON_COLUMN, True),
]


@given(
    cell=st.sampled_from(CELLS),
    row=st.integers(0, 8759),
    kind=st.sampled_from(["empty", "text", "inf", "negative", "drop_column", "drop_rows"]),
    n_rows=st.integers(1, 30),
)
@fuzz(40)
def test_a_broken_csv_gives_a_dataset_error_naming_file_and_column(
    phase_copy, cell, row, kind, n_rows
):
    file, column, negative_is_wrong = cell
    if kind == "negative" and not negative_is_wrong:
        kind = "text"  # a negative temperature is data
    with tempfile.TemporaryDirectory() as tmp:
        folder = broken_copy(phase_copy, pathlib.Path(tmp))
        frame = pd.read_csv(folder / file, dtype=str)
        name = column
        if kind == "drop_column":
            frame = frame.drop(columns=[name])
        elif kind == "drop_rows":
            frame = frame.drop(index=range(row, min(len(frame), row + n_rows)))
        else:
            frame.loc[row, name] = {
                "empty": None,
                "text": "12,5 kWh",
                "inf": "inf",
                "negative": str(-abs(float(frame.loc[row, name])) - 0.5),
            }[kind]
        frame.to_csv(folder / file, index=False)
        with pytest.raises(DatasetError) as err:
            load_phase("1", ["1"], root=folder.parent)
    message = str(err.value)
    assert file in message, message
    if kind == "drop_rows":
        assert "rows" in message
    elif kind == "drop_column":  # (a file without its only column is no CSV at all)
        assert f"column {name!r} is missing" in message or "cannot read it as CSV" in message, (
            message
        )
    else:
        assert f"column {name!r}, row {row + 1}" in message, message


SCHEMA_CASES = [
    (
        lambda b: b["electrical_storage"]["attributes"].pop("capacity"),
        "electrical_storage.attributes.capacity",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].pop("nominal_power"),
        "electrical_storage.attributes.nominal_power",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(capacity="abc"),
        "electrical_storage.attributes.capacity",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(capacity=-6.4),
        "electrical_storage.attributes.capacity",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(capacity=None),
        "electrical_storage.attributes.capacity",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(efficiency=1.5),
        "electrical_storage.attributes.efficiency",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(efficiency=0),
        "electrical_storage.attributes.efficiency",
    ),
    (
        lambda b: b["electrical_storage"]["attributes"].update(loss_coefficient=float("nan")),
        "loss_coefficient",
    ),
    (lambda b: b.pop("electrical_storage"), "electrical_storage.attributes"),
    (lambda b: b["pv"]["attributes"].pop("nominal_power"), "pv.attributes.nominal_power"),
    (lambda b: b["pv"]["attributes"].update(nominal_power=-4), "pv.attributes.nominal_power"),
    (lambda b: b.pop("weather"), "weather"),
    (lambda b: b.update(energy_simulation="Building_404.csv"), "Building_404.csv"),
    (lambda b: b.update(energy_simulation=None), "schema.json"),
]


@pytest.mark.parametrize("edit, needle", SCHEMA_CASES)
def test_a_broken_schema_gives_a_dataset_error_naming_the_attribute(
    phase_copy, tmp_path, edit, needle
):
    folder = broken_copy(phase_copy, tmp_path)
    schema = json.loads((folder / "schema.json").read_text())
    edit(schema["buildings"]["Building_1"])
    (folder / "schema.json").write_text(json.dumps(schema))
    with pytest.raises(DatasetError, match=needle.replace(".", r"\.")):
        load_phase("1", ["1"], root=tmp_path)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda f: (f / "schema.json").unlink(), "schema.json"),
        (lambda f: (f / "schema.json").write_text("{not json"), "schema.json"),
        (lambda f: (f / "schema.json").write_text("[]"), "schema.json"),
        (lambda f: (f / "pricing.csv").unlink(), "pricing.csv"),
        (lambda f: (f / "pricing.csv").write_text(""), "pricing.csv"),
        (
            lambda f: (f / "carbon_intensity.csv").write_bytes(b"\xff\xfe\x00\x01"),
            "carbon_intensity.csv",
        ),
        (lambda f: (f / "weather.csv").write_text("a,b\n1,2\n"), "weather.csv"),
    ],
)
def test_missing_or_unreadable_files_are_named(phase_copy, tmp_path, damage, needle):
    folder = broken_copy(phase_copy, tmp_path)
    damage(folder)
    with pytest.raises(DatasetError, match=needle):
        load_phase("1", ["1"], root=tmp_path)


# -- data: a community read back from a bag (bag_data.recorded_run) ------------------------------
OBS_FIELDS = (
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "exogenous_values",
    "price_per_kwh",
    "carbon_kg_per_kwh",
    "previous_price_per_kwh",
    "previous_carbon_kg_per_kwh",
)


@pytest.fixture(scope="module")
def observations():
    """Hours 101..106 of two phase-1 buildings, as the community publishes them."""
    from ems_sim.community import Community
    from ems_sim.community_node import observation_msg

    data = load_phase("1", ["1", "2"])
    com = Community(data, start=100, hours=6, price_horizon=4)
    out = []
    for step in range(101, 107):
        out.append(observation_msg(com.observation(step), step * 3_600_000_000_000))
    return data, out


def write_bag(path, msgs):
    from rclpy.serialization import serialize_message

    from ems_sim.bag import BagRecorder

    rec = BagRecorder(path, topics=["/ems/observation"])
    for i, m in enumerate(msgs):
        rec.write("/ems/observation", int(m.step) * 3_600_000_000_000 + i, serialize_message(m))
    rec.close()
    return path


def test_a_whole_bag_reads_back_the_community_data(observations, tmp_path):
    from ems_sim.bag_data import recorded_run

    data, msgs = observations
    run = recorded_run(write_bag(tmp_path / "bag", msgs))
    assert run.start_step == 100 and run.hours == 6
    hours = slice(100, 106)
    np.testing.assert_array_equal(
        run.data.non_shiftable_load_kwh[hours], data.non_shiftable_load_kwh[hours]
    )
    np.testing.assert_array_equal(run.data.exogenous[hours], data.exogenous[hours])
    np.testing.assert_array_equal(run.data.price_per_kwh[100:110], data.price_per_kwh[100:110])
    assert np.all(
        np.isfinite(run.data.non_shiftable_load_kwh[:106])
    )  # (past the run only tariffs are known)
    assert np.all(np.isfinite(run.data.price_per_kwh)) and np.all(
        np.isfinite(run.data.carbon_kg_per_kwh)
    )


@given(data=st.data())
@fuzz(30)
def test_a_broken_bag_gives_a_dataset_error_naming_step_and_field(observations, data):
    import copy

    from ems_sim.bag_data import recorded_run

    _, msgs = observations
    msgs = [copy.deepcopy(m) for m in msgs]
    i = data.draw(st.integers(0, len(msgs) - 1))
    kind = data.draw(
        st.sampled_from(
            [
                "missing_hour",
                "duplicate",
                "nan",
                "inf",
                "negative",
                "short",
                "long",
                "empty",
                "ids",
                "price_horizon",
            ]
        )
    )
    field = data.draw(st.sampled_from(OBS_FIELDS))
    expect = field
    if kind == "missing_hour":
        if i in (0, len(msgs) - 1):
            i = 2  # dropping the first or last hour leaves a shorter, whole run
        del msgs[i]
        expect = "step"
    elif kind == "duplicate":
        msgs.insert(i, copy.deepcopy(msgs[i]))
        expect = "step"
    elif kind == "ids":
        msgs[i].building_ids = ["Building_1", "Building_9"] if i else ["Building_1"]
        # later ones must match the first; the first sets them, and then its arrays are too long
        expect = "building_ids" if i else "non_shiftable_load_kwh"
    elif kind == "price_horizon":
        msgs[i].price_horizon = 7
        expect = "price_horizon"
    elif field.startswith("previous_"):
        setattr(
            msgs[i],
            field,
            {"nan": math.nan, "inf": math.inf, "negative": -1.0}.get(kind, math.nan),
        )
    else:
        values = list(getattr(msgs[i], field))
        if kind in ("nan", "inf", "negative"):
            values[0] = {"nan": math.nan, "inf": math.inf, "negative": -1.0}[kind]
            if kind == "negative" and field == "exogenous_values":
                values[0] = math.nan  # a negative temperature is data
        else:
            values = {"short": values[:-1], "long": values + [1.0], "empty": []}[kind]
            if field in ("price_per_kwh", "carbon_kg_per_kwh"):
                expect = "price_horizon"  # its length is the declared horizon's
        setattr(msgs[i], field, values)
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_bag(pathlib.Path(tmp) / "bag", msgs)
        with pytest.raises(DatasetError) as err:
            recorded_run(bag)
    if kind == "empty" and "cannot be decoded" in str(err.value):
        # rosbags cannot decode some empty float64[] fields that rclpy writes: named as undecodable
        return
    assert expect in str(err.value), err.value
    if expect != "step":
        assert f"step {int(msgs[i].step)}" in str(err.value), err.value
