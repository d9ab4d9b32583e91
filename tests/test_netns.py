"""Sites of network namespaces (ems_bringup.netns): addresses, isolation, cut/restore, teardown."""

import json
import os
import subprocess
import sys
import time

import pytest

from ems_bringup import netns

_WHY_NOT = netns.unavailable()
if _WHY_NOT:
    pytest.skip(f"network namespaces unavailable: {_WHY_NOT}", allow_module_level=True)

RECEIVE = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 5555))
s.settimeout(float(sys.argv[2]))
try:
    print(s.recvfrom(100)[0].decode())
except socket.timeout:
    print("timeout")
"""
SEND = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    s.sendto(b"hello", (sys.argv[1], 5555))
    time.sleep(0.1)
"""


@pytest.fixture
def site():
    with netns.create_site(["a", "b", "c"]) as s:
        yield s


def udp_arrives(site, src: str, dst: str, timeout_s: float = 1.0) -> bool:
    """Datagrams from host ``src`` to host ``dst``,
    one every 0.1 s for ``timeout_s``: did one arrive?"""
    rx = subprocess.Popen(
        [
            *site.prefix(dst),
            sys.executable,
            "-c",
            RECEIVE,
            site.addresses[dst],
            str(timeout_s + 0.5),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.3)  # bound
    tx = subprocess.Popen(
        [*site.prefix(src), sys.executable, "-c", SEND, site.addresses[dst], str(timeout_s)]
    )
    try:
        return rx.communicate(timeout=timeout_s + 5)[0].strip() == "hello"
    finally:
        tx.kill()
        tx.wait()


def test_hosts_have_their_addresses_and_reach_each_other(site):
    assert site.addresses == {"a": "10.77.0.1", "b": "10.77.0.2", "c": "10.77.0.3"}
    assert set(site.namespaces) <= set(netns.list_namespaces())
    shown = json.loads(
        site.run(
            "b",
            ["ip", "-j", "-4", "addr", "show", "dev", "eth0"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert shown[0]["addr_info"][0]["local"] == "10.77.0.2"
    before = site.counters("b")
    assert udp_arrives(site, "a", "b") and udp_arrives(site, "c", "b")
    after = site.counters("b")
    assert after["rx_packets"] >= before["rx_packets"] + 2
    assert all(site.link_up(h) for h in site.addresses)


def test_hosts_see_only_their_own_links(site):
    links = json.loads(
        site.run(
            "a", ["ip", "-j", "link", "show"], capture_output=True, text=True, check=True
        ).stdout
    )
    assert sorted(link["ifname"] for link in links) == ["eth0", "lo"]
    routes = site.run(
        "a", ["ip", "route", "show"], capture_output=True, text=True, check=True
    ).stdout
    assert "default" not in routes


def test_cut_stops_both_directions_of_one_link_until_restored(site):
    site.cut("b")
    assert not site.link_up("b") and site.link_up("a")
    assert not udp_arrives(site, "a", "b")
    assert not udp_arrives(site, "b", "a")
    assert udp_arrives(site, "a", "c")  # the rest of the site goes on
    site.restore("b")
    assert site.link_up("b")
    # a and b may still be resolving each other's address (ARP retries once a second): allow that
    assert udp_arrives(site, "a", "b", timeout_s=3.0) and udp_arrives(
        site, "b", "a", timeout_s=3.0
    )


TALK = """
import sys, time, rclpy
from std_msgs.msg import String
mode, secs = sys.argv[1], float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("talk_" + mode)
got = []
if mode == "pub":
    pub = node.create_publisher(String, "/netns_probe", 10)
    node.create_timer(0.05, lambda: pub.publish(String(data="x" * 200)))
else:
    node.create_subscription(String, "/netns_probe", lambda m: got.append(time.monotonic()), 10)
end = time.monotonic() + secs
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.02)
print(" ".join(map(repr, got)))
"""


def test_dds_between_hosts_stops_while_cut_and_resumes(site):
    env = {**os.environ, **site.ros_env(), "ROS_DOMAIN_ID": str(1 + os.getpid() % 100)}
    sub = subprocess.Popen(
        [*site.prefix("b"), sys.executable, "-c", TALK, "sub", "11"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pub = subprocess.Popen(
        [*site.prefix("a"), sys.executable, "-c", TALK, "pub", "11"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(4.0)
        t_cut = time.monotonic()
        site.cut("b")
        time.sleep(3.0)
        t_restore = time.monotonic()
        site.restore("b")
        out, err = sub.communicate(timeout=30)
    finally:
        for p in (sub, pub):
            p.kill() if p.poll() is None else None
            p.wait()
    got = [float(t) for t in out.split()]
    assert sum(t < t_cut for t in got) > 20, err
    assert sum(t_cut + 0.3 < t < t_restore for t in got) == 0
    assert sum(t > t_restore for t in got) > 20


def test_close_removes_every_namespace_even_when_the_block_fails():
    with pytest.raises(ZeroDivisionError):
        with netns.create_site(["x", "y"]) as s:
            assert len(s.namespaces) == 3
            1 / 0
    assert not set(s.namespaces) & set(netns.list_namespaces())
    s.close()  # twice is fine


def test_stale_sites_of_dead_processes_are_removed():
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    stale = f"{netns.PREFIX}{dead.stdout.strip()}-abc123-sw"
    netns.ip("netns", "add", stale)
    with netns.create_site(["live"]) as live:
        assert stale in netns.remove_stale_sites()
        names = netns.list_namespaces()
        assert stale not in names and set(live.namespaces) <= set(names)


@pytest.mark.parametrize(
    "hosts, subnet, needle",
    [
        (["Bad"], "10.77.0.0/24", "hosts must be"),
        (["sw"], "10.77.0.0/24", "hosts must be"),
        (["a", "a"], "10.77.0.0/24", "hosts must be"),
        (["a", "b", "c"], "10.77.0.0/30", "too few addresses"),
    ],
)
def test_bad_sites_are_refused_by_name(hosts, subnet, needle):
    with pytest.raises(netns.NetnsError, match=needle):
        netns.create_site(hosts, subnet)


def test_unknown_host_is_named(site):
    with pytest.raises(netns.NetnsError, match="no host 'z'"):
        site.cut("z")
