"""The closed loop over three "hosts" (network namespaces on one switch): the same plans and KPIs
as on one host, with every message between hosts crossing the veth links,
none through shared memory."""

import os
import pathlib
import threading
import time

import numpy as np
import pandas as pd
import pytest
from rosbags.rosbag2 import Reader

from ems_bringup import netns

pytestmark = pytest.mark.graph

_WHY_NOT = netns.unavailable()
if _WHY_NOT:
    pytest.skip(f"multi-host tests need network namespaces: {_WHY_NOT}", allow_module_level=True)

HOURS = 72
START = 2000
# node -> host: the community on one, forecaster and optimiser on a second, metrics on a third
PLACEMENT = {
    "community_node": "community",
    "forecaster_node": "planner",
    "optimizer_node": "planner",
    "metrics_node": "metrics",
}


@pytest.fixture(scope="module")
def site():
    netns.remove_stale_sites()
    with netns.create_site(sorted(set(PLACEMENT.values()))) as s:
        yield s
    assert not [ns for ns in netns.list_namespaces() if ns.startswith(s.name)]


def node_pids(params_file: pathlib.Path) -> dict[str, int]:
    """PIDs of the running node processes started with ``params_file``, by executable name."""
    pids = {}
    for entry in pathlib.Path("/proc").iterdir():
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except (OSError, ValueError):
            continue
        if str(params_file) in argv:
            name = next(
                (pathlib.Path(a).name for a in argv if pathlib.Path(a).name in PLACEMENT), None
            )
            if name:
                pids[name] = int(entry.name)
    return pids


def inspect_nodes(params_file: pathlib.Path, done: threading.Event) -> dict:
    """Until ``done``, every 0.1 s: each node's network namespace inode, the /dev/shm/fastrtps_*
    segments it maps, and whether it had sockets open (its DDS participant is up)."""
    seen: dict[str, dict] = {}
    while not done.wait(0.1):
        for name, pid in node_pids(params_file).items():
            try:
                netns_inode = os.stat(f"/proc/{pid}/ns/net").st_ino
                maps = pathlib.Path(f"/proc/{pid}/maps").read_text()
                sockets = sum(
                    os.readlink(fd).startswith("socket:")
                    for fd in pathlib.Path(f"/proc/{pid}/fd").iterdir()
                )
            except OSError:  # it exited meanwhile
                continue
            node = seen.setdefault(name, {"netns": set(), "fastdds_shm": set(), "with_sockets": 0})
            node["netns"].add(netns_inode)
            node["fastdds_shm"].update(
                ln.split()[-1] for ln in maps.splitlines() if "/dev/shm/fastrtps" in ln
            )
            node["with_sockets"] += sockets > 0
    return seen


def run_graph(
    out: pathlib.Path,
    overrides: dict,
    env: dict | None = None,
    wrap: dict | None = None,
    inspect: bool = False,
    node_only: dict | None = None,
) -> dict:
    """What ``ems run --mode graph`` does, with an env and per-node command prefixes of our own
    (``node_only``: node parameters that are not config keys)."""
    from ems_bringup.bag_summary import read_run_bag
    from ems_bringup.config import load_config
    from ems_bringup.graph import graph_env, run_graph_processes, write_node_params
    from ems_bringup.outputs import kpis_from_timeseries

    cfg = load_config(None, overrides)
    out.mkdir(parents=True)
    params = write_node_params(
        out,
        {
            **cfg,
            "bag_path": str(out / "bag"),
            "timeseries_path": str(out / "timeseries.csv"),
            **(node_only or {}),
        },
    )
    done, seen = threading.Event(), {}
    watcher = (
        threading.Thread(target=lambda: seen.update(inspect_nodes(params, done)))
        if inspect
        else None
    )
    if watcher:
        watcher.start()
    try:
        timings = run_graph_processes(
            params,
            out / "logs",
            cfg["hours"],
            cfg["start_step"],
            progress=False,
            env={**graph_env(), **(env or {})},
            wrap=wrap,
        )
    finally:
        done.set()
        if watcher:
            watcher.join()
    ts = pd.read_csv(out / "timeseries.csv")
    return {
        "ts": ts,
        "kpis": kpis_from_timeseries(ts),
        "bag": read_run_bag(out / "bag", cfg["start_step"]),
        "timings": timings,
        "nodes": seen,
        "plans": bag_plans(out / "bag"),
    }


def bag_plans(bag: pathlib.Path) -> dict[int, np.ndarray]:
    from ems_sim.bag import ems_typestore

    store, plans = ems_typestore(), {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == "/ems/plan":
                msg = store.deserialize_cdr(raw, conn.msgtype)
                plans[int(msg.origin_step)] = np.asarray(msg.energy_kwh)
    return plans


def bag_bytes(bag: pathlib.Path) -> dict[str, int]:
    """Serialized bytes per topic in the bag: what the community received (or sent) on each."""
    sizes: dict[str, int] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            sizes[conn.topic] = sizes.get(conn.topic, 0) + len(raw)
    return sizes


def test_three_hosts_equal_one_host(tmp_path, site, small_model):
    cfg = {
        "forecast": "point",
        "model_path": str(small_model),
        "start_step": START,
        "hours": HOURS,
    }
    t0 = time.perf_counter()
    one = run_graph(tmp_path / "one_host", cfg, inspect=True)
    t_one = time.perf_counter() - t0

    before = {h: site.counters(h) for h in site.addresses}
    t0 = time.perf_counter()
    multi = run_graph(
        tmp_path / "three_hosts",
        cfg,
        env=site.ros_env(),
        wrap={node: site.prefix(host) for node, host in PLACEMENT.items()},
        inspect=True,
    )
    t_multi = time.perf_counter() - t0
    moved = {h: {k: v - before[h][k] for k, v in site.counters(h).items()} for h in site.addresses}
    print(f"\none host {t_one:.1f} s, three hosts {t_multi:.1f} s; eth0 traffic: {moved}")

    # the nodes really ran in their hosts' namespaces, and none mapped Fast DDS shared memory
    assert set(multi["nodes"]) == set(PLACEMENT), multi["nodes"]
    for node, host in PLACEMENT.items():
        seen = multi["nodes"][node]
        assert seen["netns"] == {os.stat(f"/run/netns/{site.netns(host)}").st_ino}, (node, seen)
        assert seen["with_sockets"] > 0 and not seen["fastdds_shm"], (node, seen)
    assert all(seen["fastdds_shm"] for seen in one["nodes"].values()), one[
        "nodes"
    ]  # the check sees it

    # the same closed loop, bit for bit
    g, m = one["ts"], multi["ts"]
    assert len(m) == HOURS * 7
    assert (m.plan_status.iloc[7:] == "plan").all(), m.plan_status.value_counts()
    assert sorted(multi["plans"]) == sorted(one["plans"]) == list(range(START + 1, START + HOURS))
    for origin, energy in one["plans"].items():
        np.testing.assert_array_equal(multi["plans"][origin], energy, err_msg=f"plan {origin}")
    for col in ("requested_energy_kwh", "battery_energy_kwh", "soc_kwh", "net_consumption_kwh"):
        np.testing.assert_array_equal(m[col], g[col], err_msg=col)
    assert np.abs(m.battery_energy_kwh).sum() > 1.0
    assert multi["kpis"] == one["kpis"]
    assert multi["bag"]["metrics"] == one["bag"]["metrics"]  # the metrics node's whole last report
    assert multi["bag"]["counts"] == one["bag"]["counts"]

    # every byte the community recorded from the other hosts came in through its eth0, and its
    # observations went out through it to both other hosts; each host received at least what its
    # nodes subscribe to from the others (UDP/RTPS headers only add to these payload bytes)
    sizes = bag_bytes(tmp_path / "three_hosts" / "bag")
    assert (
        moved["community"]["rx_bytes"]
        > sizes["/ems/plan"] + sizes["/ems/forecast"] + sizes["/ems/metrics"]
    )
    assert moved["community"]["tx_bytes"] > 2 * sizes["/ems/observation"]
    assert moved["planner"]["rx_bytes"] > sizes["/ems/observation"]
    assert moved["metrics"]["rx_bytes"] > sizes["/ems/observation"] + sizes["/ems/forecast"]


def test_cut_link_means_no_plan(tmp_path, site):
    """The community's link down: it discovers nobody, every hour falls back to 0 kWh. So nothing
    reaches it but through the link, not even between namespaces of one machine."""
    site.cut("community")
    try:
        res = run_graph(
            tmp_path / "cut",
            {"forecast": "perfect", "start_step": 100, "hours": 4, "plan_timeout_s": 0.5},
            env=site.ros_env(),
            wrap={node: site.prefix(host) for node, host in PLACEMENT.items()},
            node_only={"discovery_timeout_s": 3.0, "metrics_drain_s": 1.0},
        )
    finally:
        site.restore("community")
    ts = res["ts"]
    assert ts[ts.step > 100].plan_status.str.contains("no plan within 0.5 s").all()
    assert (
        res["bag"]["counts"].get("/ems/plan", 0) == 0
        and res["bag"]["counts"].get("/ems/metrics", 0) == 0
    )
    log = (tmp_path / "cut" / "logs" / "community_node.log").read_text()
    assert "starting with 0 of 3 observation subscribers" in log


def test_link_to_the_planner_cut_for_ten_hours_then_restored(tmp_path, site):
    """The planner host (forecaster + optimiser) is cut off for ten simulated hours mid-run: the
    community applies its fallback meanwhile and goes on, every hour stays in the bag, and once the
    link is back the plans resume (reliable delivery hands the planner the hours it missed)."""
    from ems_sim.bag import ems_typestore, read_bag

    cfg = {"forecast": "perfect", "start_step": 700, "hours": 80, "plan_timeout_s": 0.5}
    out = tmp_path / "partition"
    store = ems_typestore()
    steps_seen, marks = [], {}

    def hours_recorded() -> int:
        """Hours in the bag so far; 0 while the reader races the writer
        (asked again 50 ms later)."""
        bag = out / "bag"
        try:
            return sum(1 for _ in read_bag(bag, ["/ems/observation"])) if bag.exists() else 0
        except Exception:  # noqa: BLE001 - a file being written; the assertions below still need the cut
            return 0

    def partition(done: threading.Event) -> None:
        while not done.wait(0.05):
            n = hours_recorded()
            if "cut" not in marks and n >= 25:
                site.cut("planner")
                marks["cut"] = n
            elif "cut" in marks and "restored" not in marks and n >= marks["cut"] + 10:
                site.restore("planner")
                marks["restored"] = n

    done = threading.Event()
    cutter = threading.Thread(target=partition, args=(done,))
    cutter.start()
    try:
        res = run_graph(
            out,
            cfg,
            env=site.ros_env(),
            wrap={node: site.prefix(host) for node, host in PLACEMENT.items()},
            node_only={"rate": 10.0, "bag_flush_s": 0.05},
        )
    finally:
        done.set()
        cutter.join()
        if site.link_up("planner") is False:
            site.restore("planner")
    undisturbed = run_graph(
        tmp_path / "undisturbed",
        cfg,
        env=site.ros_env(),
        wrap={node: site.prefix(host) for node, host in PLACEMENT.items()},
    )
    assert "cut" in marks and "restored" in marks, marks
    obs = [
        store.deserialize_cdr(m.data, m.msgtype)
        for m in read_bag(out / "bag", ["/ems/observation"])
    ]
    steps_seen = [int(o.step) for o in obs]
    assert steps_seen == list(range(701, 781))  # no hour lost from the record
    status = res["ts"].groupby("step").plan_status.first()
    fallback = status[status.str.startswith("fallback")]
    print(
        f"\npartition {marks}: {len(fallback)} hours under fallback; "
        f"score {res['kpis']['score']:.5f} "
        f"vs undisturbed {undisturbed['kpis']['score']:.5f}"
    )
    # the cut's 10 h, plus the hours (0.5 s each) the planner takes to be heard again:
    # 3 idle, up to ~10 loaded
    assert 6 <= len(fallback) <= 22, fallback
    assert (status.iloc[-20:] == "plan").all(), status.iloc[-20:]
    assert abs(res["kpis"]["score"] - undisturbed["kpis"]["score"]) < 0.05
