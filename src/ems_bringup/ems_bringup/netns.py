"""A "site" of Linux network namespaces: several hosts on one switch,
for multi-host tests on one machine.

Each host is a namespace ``<site>-<host>`` with ``lo`` and ``eth0``; ``eth0`` is one end of a veth
pair whose other end, named after the host, is a port of bridge ``br0`` in namespace ``<site>-sw``.
Hosts get consecutive addresses of one /24 and a multicast route on ``eth0`` (SPDP discovery), and
no other route: what a process in a host namespace sends leaves on ``eth0`` or stays on its own
``lo``. The namespaces are isolated from the machine's network and from each other's sites, so
every site can use the same subnet; names carry the creating PID so parallel runs never collide
and :func:`remove_stale_sites` can tell the leftovers of a killed run.

Cutting a host's link sets its switch port down: the host loses carrier and nothing crosses in
either direction, while its own address and routes stay as they were, so a restore is only the
port going up again. Needs root (``CAP_NET_ADMIN``) and iproute2's ``ip``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
import shutil
import subprocess
import time
from dataclasses import dataclass, field

PREFIX = "ems-"
_HOST_NAME = re.compile(
    r"^[a-z][a-z0-9]{0,9}$"
)  # also the switch port's name: <= 15 chars, not "br0"
_SITE_NAME = re.compile(rf"^{PREFIX}(\d+)-[0-9a-f]+-")


class NetnsError(RuntimeError):
    """An ``ip`` command failed, or a site was asked for a host it does not have."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``ip ARGS``; a failure raises NetnsError with ip's own message."""
    proc = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise NetnsError(
            f"ip {' '.join(args)}: {proc.stderr.strip() or f'exit code {proc.returncode}'}"
        )
    return proc


def unavailable() -> str | None:
    """Why sites cannot be created here (not root, no ``ip``, netns refused),
    or None if they can.
    """
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN)"
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    probe = f"{PREFIX}{os.getpid()}-{secrets.token_hex(3)}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def list_namespaces() -> list[str]:
    """The names of the machine's network namespaces."""
    out = ip("-j", "netns", "list").stdout.strip()
    return [entry["name"] for entry in json.loads(out or "[]")]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        pass
    return True


def remove_stale_sites() -> list[str]:
    """Delete the namespaces of sites whose creating process is gone
    (a run killed before teardown).
    """
    stale = [
        ns
        for ns in list_namespaces()
        if (m := _SITE_NAME.match(ns)) and not _pid_alive(int(m.group(1)))
    ]
    for ns in stale:
        ip("netns", "del", ns, check=False)
    return stale


@dataclass
class Site:
    """Hosts (namespace per host) on one bridge. Use as a context manager,
    or call :meth:`close`.
    """

    name: str
    addresses: dict[str, str]  # host -> IPv4 address on its eth0
    prefix_len: int
    _closed: bool = field(default=False, repr=False)

    @property
    def switch(self) -> str:
        """The name of the switch's namespace."""
        return f"{self.name}-sw"

    @property
    def namespaces(self) -> list[str]:
        """Every namespace of the site: one per host, then the switch's."""
        return [self.netns(h) for h in self.addresses] + [self.switch]

    def netns(self, host: str) -> str:
        """The namespace of ``host``; NetnsError if the site has no such host."""
        if host not in self.addresses:
            raise NetnsError(
                f"site {self.name}: no host {host!r} (hosts: {', '.join(self.addresses)})"
            )
        return f"{self.name}-{host}"

    def prefix(self, host: str) -> list[str]:
        """The command prefix that runs a command on ``host``."""
        return ["ip", "netns", "exec", self.netns(host)]

    def run(self, host: str, cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
        """``subprocess.run`` of ``cmd`` on ``host`` (keyword arguments as for subprocess.run)."""
        return subprocess.run([*self.prefix(host), *cmd], **kwargs)

    def ros_env(self) -> dict[str, str]:
        """Environment for ROS 2 nodes on the site's hosts (rmw_fastrtps_cpp, Jazzy).

        Discovery: multicast on the subnet plus every host as a unicast static peer; transport:
        UDPv4 only, so no shared memory carries traffic between hosts of one machine.
        """
        return {
            "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
            "ROS_STATIC_PEERS": ";".join(self.addresses.values()),
            "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
        }

    def cut(self, host: str) -> None:
        """Cut ``host`` off the switch (both directions) until :meth:`restore`."""
        self.netns(host)  # refuses an unknown host by name
        ip("-n", self.switch, "link", "set", "dev", host, "down")

    def restore(self, host: str, timeout_s: float = 5.0) -> None:
        """Reconnect ``host``; return once both ends of its link are up again.

        A host that tried to reach ``host`` while cut may still hold its address unresolved (ARP
        retries once a second), so its first datagrams can take up to about a second more.
        """
        self.netns(host)
        ip("-n", self.switch, "link", "set", "dev", host, "up")
        deadline = time.monotonic() + timeout_s
        while not self.link_up(host):
            if time.monotonic() > deadline:
                raise NetnsError(
                    f"site {self.name}: link of {host} not up {timeout_s} s after restore"
                )
            time.sleep(0.02)

    def link_up(self, host: str) -> bool:
        """Whether ``host``'s link is up (operstate UP) at both ends."""
        ends = (("-n", self.netns(host), "dev", "eth0"), ("-n", self.switch, "dev", host))
        return all(
            json.loads(ip(ns, name, "-j", "link", "show", dev, ifname).stdout)[0]["operstate"]
            == "UP"
            for ns, name, dev, ifname in ends
        )

    def counters(self, host: str) -> dict[str, int]:
        """Packets and bytes through ``host``'s eth0: rx_packets, tx_packets,
        rx_bytes, tx_bytes.
        """
        info = json.loads(
            ip("-n", self.netns(host), "-s", "-j", "link", "show", "dev", "eth0").stdout
        )[0]
        stats = info["stats64"]
        return {f"{d}_{k}": int(stats[d][k]) for d in ("rx", "tx") for k in ("packets", "bytes")}

    def close(self) -> None:
        """Delete every namespace of the site (veths and bridge go with them); safe to call twice.

        Processes still running inside a namespace keep its network alive: stop them first.
        """
        if self._closed:
            return
        existing = set(list_namespaces())
        errors = [
            p.stderr.strip()
            for ns in self.namespaces
            if ns in existing and (p := ip("netns", "del", ns, check=False)).returncode != 0
        ]
        self._closed = True
        if errors:
            raise NetnsError(f"site {self.name}: teardown: {'; '.join(errors)}")

    def __enter__(self) -> Site:
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def create_site(hosts: list[str], subnet: str = "10.77.0.0/24") -> Site:
    """Create a site of ``hosts`` (short lowercase names) on ``subnet``, hosts at .1, .2, ...

    On any failure the namespaces made so far are deleted before the error is raised.
    """
    bad = [h for h in hosts if not _HOST_NAME.match(h) or h == "sw"]
    if bad or len(set(hosts)) != len(hosts) or not hosts:
        raise NetnsError(
            f"hosts must be distinct names matching {_HOST_NAME.pattern} (not 'sw'), got {hosts}"
        )
    net = ipaddress.ip_network(subnet)
    if net.num_addresses - 2 < len(hosts):
        raise NetnsError(f"subnet {subnet} has too few addresses for {len(hosts)} hosts")
    site = Site(
        f"{PREFIX}{os.getpid()}-{secrets.token_hex(3)}",
        {h: str(net.network_address + i + 1) for i, h in enumerate(hosts)},
        net.prefixlen,
    )
    try:
        ip("netns", "add", site.switch)
        ip("-n", site.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", site.switch, "link", "set", "br0", "up")
        for host, address in site.addresses.items():
            ns = site.netns(host)
            ip("netns", "add", ns)
            ip(
                "link",
                "add",
                "eth0",
                "netns",
                ns,
                "type",
                "veth",
                "peer",
                "name",
                host,
                "netns",
                site.switch,
            )
            ip("-n", site.switch, "link", "set", "dev", host, "master", "br0", "up")
            ip("-n", ns, "addr", "add", f"{address}/{net.prefixlen}", "dev", "eth0")
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "link", "set", "eth0", "up")
            ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0")
    except BaseException:
        site.close()
        raise
    return site
