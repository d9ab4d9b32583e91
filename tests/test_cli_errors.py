"""Every `ems` verb refuses a bad path or grid with one line on stderr and exit code 2.

The line is ``ems: <verb>: <what>: <why>`` (or ``ems: config error: ...``): no traceback, and the
refused call writes nothing (no output folder, no repaired bag, no model).
"""

import os
import re

import pytest
import yaml

from conftest import ems
from ems_bringup.cli import main

HOUR_NS = 3_600_000_000_000
LINE = re.compile(r"ems: ([a-z]+|config error): \S.*: \S.*")


def observation_bag(path, hours=3):
    """A bag of three community observations: enough for a replay to read its hours."""
    from rclpy.serialization import serialize_message

    from ems_sim.bag import BagRecorder
    from ems_sim.bag_data import battery_custom_data
    from ems_sim.community import Community
    from ems_sim.community_node import observation_msg
    from ems_sim.dataset import load_phase

    data = load_phase("3")
    com = Community(data, 100, hours)
    rec = BagRecorder(
        path, custom_data={"ems.phase": "3", "ems.batteries": battery_custom_data(data.batteries)}
    )
    for step in range(101, 101 + hours):
        msg = observation_msg(com.observation(step), step * HOUR_NS)
        rec.write("/ems/observation", step * HOUR_NS, serialize_message(msg))
    rec.close()
    return path


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """Paths of every kind a verb may be handed: missing, empty, a file, unreadable, corrupt."""
    root = tmp_path_factory.mktemp("bad")
    (root / "empty").mkdir()
    (root / "file.txt").write_text("not a folder\n")
    (root / "meta_dir" / "metadata.yaml").mkdir(parents=True)  # a folder where a file belongs
    (root / "corrupt_meta").mkdir()
    (root / "corrupt_meta" / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    (root / "alien_meta").mkdir()
    (root / "alien_meta" / "metadata.yaml").write_text("colour: blue\n")
    (root / "garbage").mkdir()
    (root / "garbage" / "garbage_0.mcap").write_bytes(b"\x00not mcap" + os.urandom(200))
    from ems_sim.bag import BagRecorder

    BagRecorder(root / "no_messages").close()
    observation_bag(root / "observations")
    (root / "bad_run").mkdir()  # a run folder whose files are broken
    (root / "bad_run" / "timeseries.csv").write_bytes(b"\xff\xfe\x00garbage")
    (root / "bad_run" / "kpis.json").write_text("{not json")
    (root / "dir_run" / "timeseries.csv").mkdir(parents=True)
    (root / "dir_run" / "kpis.json").mkdir()
    (root / "bad_sweep").mkdir()
    (root / "bad_sweep" / "results.csv").write_text('a,b\n1\n"unterminated\n')
    (root / "dir_sweep" / "results.csv").mkdir(parents=True)
    (root / "bad.yaml").write_text("/**:\n  ros__parameters: [1, 2\n")
    return root


def snapshot(root):
    return sorted(
        (str(p.relative_to(root)), p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
    )


BAG_CASES = [
    ("missing", "does not exist"),
    ("file.txt", "is not a folder"),
    ("empty", "not a bag folder"),
    ("meta_dir", "metadata.yaml: cannot read"),
    ("corrupt_meta", "metadata.yaml: not valid YAML"),
    ("alien_meta", "metadata.yaml: not rosbag2 metadata"),
    ("garbage", "garbage_0.mcap: not an MCAP file"),
]
REPLAY = "replay {} --feed forecaster --out new"
RUN_FILES = ("bad_run", "timeseries.csv: cannot read"), ("dir_run", "timeseries.csv: cannot read")
SWEEP_FILES = ("bad_sweep", "results.csv: cannot read"), ("dir_sweep", "results.csv: cannot read")

# (command line, with paths relative to the fixture's folder; what the error line says)
CASES = [
    *[(f"metrics {path}", why) for path, why in BAG_CASES],
    ("metrics no_messages", "no /ems/observation message"),
    ("metrics observations --out file.txt", "file.txt: is not a folder"),
    *[(f"repair {path}", why) for path, why in BAG_CASES],
    *[(REPLAY.format(path), why) for path, why in BAG_CASES],
    ("replay no_messages --feed optimizer --out new", "0 observations"),
    ("replay observations --feed forecaster --out file.txt", "file.txt: is not a folder"),
    (REPLAY.format("observations") + " --config missing.yaml", "no such file"),
    (REPLAY.format("observations") + " --config empty", "cannot read"),
    ("report missing", "does not exist"),
    ("report file.txt", "is not a folder"),
    ("report empty", "neither a run"),
    *[(f"report {p}", why) for p, why in BAG_CASES[3:]],
    *[(f"report {p}", why) for p, why in RUN_FILES],
    ("report observations --out file.txt", "file.txt: is not a folder"),
    ("compare a=missing", "does not exist"),
    ("compare a=file.txt", "is not a folder"),
    ("compare a=empty", "timeseries.csv does not exist"),
    *[(f"compare a={p}", why) for p, why in RUN_FILES],
    ("compare a=bad_run --out empty", "empty: is a folder"),
    ("theory missing", "does not exist"),
    ("theory file.txt", "is not a folder"),
    ("theory empty", "results.csv: does not exist"),
    *[(f"theory {p}", why) for p, why in SWEEP_FILES],
    ("run --out new --config missing.yaml", "no such file"),
    ("run --out new --config empty", "cannot read"),
    ("run --out new --config bad.yaml", "not valid YAML"),
    ("run --out file.txt --mode inproc", "file.txt: is not a folder"),
    ("run --out new --extra-readers -1", "--extra-readers: expected 0 or more, got -1"),
    ("run --out file.txt/sub --mode inproc", "file.txt: is not a folder"),
    ("sweep --grid v=1 --out new --config missing.yaml", "no such file"),
    ("sweep --grid v=1 --out new --config bad.yaml", "not valid YAML"),
    ("sweep --grid v=1 --out file.txt", "file.txt: is not a folder"),
    ("train --model empty --trees 1", "empty: is a folder"),
    ("train --model file.txt/m.model.zip --trees 1", "file.txt: is not a folder"),
]


def _argv(line: str, root) -> list[str]:
    """The command line's words, each path (a word naming the fixture's entries) made absolute."""
    names = {p.name for p in root.iterdir()} | {"missing", "missing.yaml", "new"}
    out = []
    for word in line.split():
        label, eq, rest = word.rpartition("=")
        path = rest if eq else word
        if path.split("/")[0] in names:
            word = f"{label}{eq}{root / path}"
        out.append(word)
    return out


@pytest.mark.parametrize("line, why", CASES, ids=[line for line, _ in CASES])
def test_a_bad_path_is_one_line_and_exit_2(bad, capsys, line, why):
    before = snapshot(bad)
    argv = _argv(line, bad)
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and LINE.fullmatch(lines[0]), captured.err
    assert lines[0].startswith((f"ems: {argv[0]}: ", "ems: config error: ")), lines[0]
    assert why in lines[0], lines[0]
    assert snapshot(bad) == before  # nothing written, nothing repaired


@pytest.mark.parametrize("verb", ["metrics", "repair"])
def test_the_command_itself_prints_no_traceback(tmp_path, verb):
    proc = ems(verb, str(tmp_path / "no" / "such" / "bag"), check=False, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr == f"ems: {verb}: {tmp_path}/no/such/bag: does not exist\n"


GRIDS = [
    (["colour=red"], "colour"),
    (["switching_costs=maybe"], "switching_costs"),
    (["v_f="], "v_f"),
    (["v=,"], "v"),
    (["v=5..2"], "v: empty range"),
    (["buildings=11,99"], "buildings"),
    (["v_o=abc"], "v_o"),
    (["v=1", "v=2"], "v"),
    (["v=1..2", "v_f=3"], "v_f"),
    (["v_f=1", "v_o=2"], "v_o"),
]


@pytest.mark.parametrize("grid, key", GRIDS, ids=[" ".join(g) for g, _ in GRIDS])
def test_a_bad_sweep_grid_creates_no_folder(tmp_path, capsys, grid, key):
    out = tmp_path / "sweep"
    argv = [
        "sweep",
        *[x for g in grid for x in ("--grid", g)],
        "--set",
        "hours=48",
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ems: ") and key in err, err
    assert not out.exists()


def test_a_bad_worker_count_creates_no_folder(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "--grid", "v=1", "--workers", "0", "--out", str(out)]) == 2
    assert "--workers" in capsys.readouterr().err and not out.exists()


def test_open_bag_folder_names_what_is_wrong(tmp_path):
    """The one check the readers share: a metadata.yaml of another shape is refused by name."""
    from ems_sim.bag import BagError, open_bag_folder

    (tmp_path / "bag").mkdir()
    doc = {"rosbag2_bagfile_information": 7}
    (tmp_path / "bag" / "metadata.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(BagError, match=r"metadata.yaml: not rosbag2 metadata"):
        open_bag_folder(tmp_path / "bag")
