"""Hosts on one Linux machine: network namespaces joined by virtual Ethernet (needs root).

A ``Lab`` makes namespaces that behave as separate hosts, each with its own network stack
and one interface ``eth0``, and always removes what it made (``close``, or leaving the
``with`` block, whatever happened). ``bridge`` puts hosts on one subnet: each host's veth
pair ends on a bridge in the root namespace, which has the subnet's ``.254`` address (so
that the launcher and the command line, which stay in the root namespace, reach every
host). ``two_subnets`` puts two groups of hosts on two bridges with no IP route between
them, and a router host with a leg on each: only a Zenoh router there joins the two.
``cut`` and ``restore`` bring a host's link down and up (from the root side, as a pulled
cable); ``limit`` caps its rate with ``tc tbf``. Delay and loss are not made here (this
kernel has no ``netem``): hobs's own network-fault layer makes them.

Interface and namespace names carry a short random tag, so that two labs never collide
and a lab's leftovers can be found (``ip netns list | grep hb``).
"""

from __future__ import annotations

import contextlib
import fcntl
import ipaddress
import json
import os
import re
import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hobs.errors import HobsError

if TYPE_CHECKING:
    from hobs.deploy.deployment import Deployment


def available() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    return None


def _ip(*args: str, netns: str | None = None) -> None:
    command = ["ip", *(("-n", netns) if netns else ()), *args]
    done = subprocess.run(command, capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        raise HobsError(f"{' '.join(command)}: {done.stderr.strip()}")


def root_end(netns: str, device: str = "eth0") -> str:
    """The name, in the root namespace, of the other end of the veth pair that is
    ``device`` in ``netns``: where a host's cable is pulled (``set_link``)."""
    command = ["ip", "-n", netns, "-o", "link", "show", device]
    done = subprocess.run(command, capture_output=True, text=True, timeout=10)
    found = re.match(rf"\d+: {re.escape(device)}@if(\d+):", done.stdout)
    if done.returncode != 0 or found is None:
        why = done.stderr.strip() or f"{device} is not one end of a veth pair"
        raise HobsError(f"namespace {netns}: {why}")
    for entry in Path("/sys/class/net").iterdir():
        with contextlib.suppress(OSError):
            if (entry / "ifindex").read_text().strip() == found.group(1):
                return entry.name
    raise HobsError(f"namespace {netns}: the other end of its {device} is not in this namespace")


def set_link(name: str, up: bool) -> None:
    """Bring the root namespace's interface ``name`` up or down."""
    _ip("link", "set", name, "up" if up else "down")


@dataclass
class Host:
    """One namespace host: its name, namespace, address, and its link's root-side end."""

    name: str
    netns: str
    address: str
    link: str
    subnet: str


@dataclass
class Lab:
    """Namespaces, veth pairs and bridges made for a test or a demo (see the module)."""

    tag: str = field(default_factory=lambda: "hb" + uuid.uuid4().hex[:4])
    hosts: dict[str, Host] = field(default_factory=dict)
    bridges: list[str] = field(default_factory=list)
    gateways: dict[str, str] = field(default_factory=dict)
    """Subnet -> the root namespace's address on it."""
    right_of_router: str = ""
    """``two_subnets``: the router's address on the right subnet."""
    servers: list[subprocess.Popen[bytes]] = field(default_factory=list)
    """Processes the lab started (``sshd``), ended by ``close``."""

    def __enter__(self) -> Lab:
        why = available()
        if why is not None:
            raise HobsError(why)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- making ----------------------------------------------------------------------------
    def _bridge(self, subnet: str, root: bool = True, gateway: str | None = None) -> str:
        """A bridge for ``subnet``; with ``root``, the root namespace is on it (at
        ``gateway``, default ``.254``)."""
        net = ipaddress.ip_network(subnet)
        name = f"{self.tag}br{len(self.bridges)}"
        _ip("link", "add", name, "type", "bridge")
        self.bridges.append(name)
        if root:
            gateway = gateway or str(net.network_address + 254)
            _ip("addr", "add", f"{gateway}/{net.prefixlen}", "dev", name)
            self.gateways[subnet] = gateway
        _ip("link", "set", name, "up")
        return name

    def _netns(self, name: str, netns: str | None = None) -> str:
        netns = netns or f"{self.tag}-{name}"
        _ip("netns", "add", netns)
        self.hosts[name] = Host(name, netns, "", "", "")
        _ip("link", "set", "lo", "up", netns=netns)
        return netns

    def _leg(
        self,
        host: str,
        bridge: str,
        subnet: str,
        index: int,
        device: str = "eth0",
        address: str | None = None,
    ) -> str:
        """A veth pair from ``host``'s namespace (``device``) to ``bridge``; returns the
        host's address on ``subnet`` (``address``, or ``.index``)."""
        netns = self.hosts[host].netns
        net = ipaddress.ip_network(subnet)
        outer = f"{self.tag}v{len(self.hosts)}{device[-1]}{index % 100}"[:15]
        _ip("link", "add", outer, "type", "veth", "peer", "name", f"{outer}i")
        _ip("link", "set", f"{outer}i", "netns", netns)
        _ip("link", "set", f"{outer}i", "name", device, netns=netns)
        address = address or str(net.network_address + index)
        _ip("addr", "add", f"{address}/{net.prefixlen}", "dev", device, netns=netns)
        _ip("link", "set", device, "up", netns=netns)
        _ip("link", "set", outer, "master", bridge)
        _ip("link", "set", outer, "up")
        if not self.hosts[host].link:
            self.hosts[host].link, self.hosts[host].address = outer, address
            self.hosts[host].subnet = subnet
        return address

    def bridge(self, names: Sequence[str], subnet: str | None = None) -> dict[str, Host]:
        """One namespace per name, all on one bridge of ``subnet`` (addresses .1, .2, ...;
        default: a ``10.77.N.0/24`` no interface of this machine is on)."""
        with _allocating():
            subnet = subnet or str(_free_subnet())
            bridge = self._bridge(subnet)
        for n, name in enumerate(names, start=1):
            self._netns(name)
            self._leg(name, bridge, subnet, n)
        return {name: self.hosts[name] for name in names}

    def deployment(self, deployment: Deployment) -> dict[str, Host]:
        """The namespaces a deployment file names (``start = "netns"`` hosts), with the
        names and addresses it gives them, on one bridge of the launcher's /24, the root
        namespace at the launcher's address (raises ``HobsError``)."""
        net = ipaddress.ip_network(f"{deployment.launcher}/24", strict=False)
        hosts = [h for h in deployment.hosts if h.start == "netns"]
        for h in hosts:
            if h.also or ipaddress.ip_address(h.address) not in net:
                raise HobsError(
                    f"hosts[{deployment.hosts.index(h) + 1}].address: {h.address} is not on "
                    f"the launcher's subnet {net} (the namespaces share one bridge)"
                )
            if Path("/run/netns", str(h.netns)).exists():
                raise HobsError(
                    f"hosts[{deployment.hosts.index(h) + 1}].netns: {h.netns!r} exists already "
                    f"(another lab? 'ip netns del {h.netns}' removes it)"
                )
        with _allocating():
            if _free_subnet(str(net)) is None:
                raise HobsError(
                    f"launcher: this machine already has an address on {net} (another lab?)"
                )
            bridge = self._bridge(str(net), gateway=deployment.launcher)
        for n, h in enumerate(hosts, start=1):
            self._netns(h.name, h.netns)
            self._leg(h.name, bridge, str(net), n, address=h.address)
        return {h.name: self.hosts[h.name] for h in hosts}

    def two_subnets(
        self,
        left: Sequence[str],
        right: Sequence[str],
        router: str = "router",
        subnets: tuple[str, str] | None = None,
    ) -> dict[str, Host]:
        """``left`` on one subnet, ``right`` on another, and ``router`` on both (``eth0``
        on the left, ``eth1`` on the right; forwarding off, as in any new namespace). The
        root namespace is on the left subnet only, as a launcher on one of the two would be:
        it reaches the right through the router like everyone there. (Default subnets: a
        free ``10.77.N.0/24`` on the left, ``10.78.0.0/24`` on the right, which only this
        lab's namespaces see.)"""
        with _allocating():
            subnets = subnets or (str(_free_subnet()), "10.78.0.0/24")
            bridges = [self._bridge(subnets[0]), self._bridge(subnets[1], root=False)]
        for side, names in enumerate((left, right)):
            for n, name in enumerate(names, start=1):
                self._netns(name)
                self._leg(name, bridges[side], subnets[side], n)
        self._netns(router)
        self._leg(router, bridges[0], subnets[0], 253, "eth0")
        self.right_of_router = self._leg(router, bridges[1], subnets[1], 253, "eth1")
        return {name: self.hosts[name] for name in [*left, *right, router]}

    # -- faults ----------------------------------------------------------------------------
    def cut(self, name: str) -> None:
        """Bring ``name``'s link down (every packet to or from it is lost)."""
        set_link(self.hosts[name].link, False)

    def restore(self, name: str) -> None:
        set_link(self.hosts[name].link, True)

    def limit(self, name: str, kbit: int) -> None:
        """Cap the rate towards ``name`` at ``kbit`` kbit/s (a token bucket, ``tc tbf``)."""
        command = ["tc", "qdisc", "replace", "dev", self.hosts[name].link, "root", "tbf"]
        command += ["rate", f"{kbit}kbit", "burst", "16kbit", "latency", "50ms"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=10)
        if done.returncode != 0:
            raise HobsError(f"{' '.join(command)}: {done.stderr.strip()}")

    def deploy_file(
        self, path: Path, placement: dict[str, dict[str, Any]], launcher: str | None = None
    ) -> Path:
        """Write a deployment file (``hobs.deploy.deployment``) putting ``placement[name]``
        (such as ``{"agents": [1, 2], "plant": True}``) on this lab's host ``name``, started
        with ``ip netns exec`` (unless ``placement[name]`` says how: ``start = "ssh"``, with
        ``ssh`` and ``ssh_options``, for a host running ``sshd``); the launcher listens on ``launcher`` (default: the root
        namespace's address on the first subnet)."""
        launcher = launcher or next(iter(self.gateways.values()))
        lines = [f'launcher = "{launcher}"']
        for name, members in placement.items():
            host = self.hosts[name]
            lines += ["[[hosts]]", f'name = "{name}"', f'address = "{host.address}"']
            if "start" not in members:
                lines += ['start = "netns"', f'netns = "{host.netns}"']
            lines += [f"{key} = {json.dumps(value)}" for key, value in members.items()]
        path.write_text("\n".join(lines) + "\n")
        return path

    def sshd(self, name: str, directory: Path, port: int = 2222) -> list[str]:
        """An OpenSSH server on host ``name`` (port ``port``), with keys of its own made in
        ``directory``: returns the ssh options that log in there as this user, with the
        host's key known in advance (nothing is asked, nothing is trusted blindly)."""
        sshd = shutil.which("sshd") or "/usr/sbin/sshd"
        if not Path(sshd).exists():
            raise HobsError("sshd is not installed (Debian: apt-get install openssh-server)")
        directory.mkdir(parents=True, exist_ok=True)
        host, user = directory / "host_key", directory / "user_key"
        for key in (host, user):
            key.unlink(missing_ok=True)
            subprocess.run(
                ["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(key)],
                check=True,
                capture_output=True,
                timeout=10,
            )
        (directory / "authorized_keys").write_text((directory / "user_key.pub").read_text())
        address = self.hosts[name].address
        public = (directory / "host_key.pub").read_text().split()
        (directory / "known_hosts").write_text(f"[{address}]:{port} {public[0]} {public[1]}\n")
        config = directory / "sshd_config"
        config.write_text(
            "\n".join(
                [
                    f"ListenAddress {address}:{port}",
                    f"HostKey {host}",
                    f"AuthorizedKeysFile {directory / 'authorized_keys'}",
                    f"PidFile {directory / 'sshd.pid'}",
                    "PasswordAuthentication no",
                    "KbdInteractiveAuthentication no",
                    "PermitRootLogin prohibit-password",
                    "StrictModes no",
                    "UsePAM no",
                ]
            )
            + "\n"
        )
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)  # its privilege separation
        server = subprocess.Popen(
            [*self.run_in(name), sshd, "-D", "-e", "-f", str(config)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(directory / "sshd.log", "wb"),
        )
        self.servers.append(server)
        options = ["-p", str(port), "-i", str(user), "-o", "IdentitiesOnly=yes"]
        options += ["-o", f"UserKnownHostsFile={directory / 'known_hosts'}"]
        options += ["-o", "StrictHostKeyChecking=yes"]
        probe = ["ssh", "-o", "BatchMode=yes", *options, address, "true"]
        for _ in range(50):  # until it accepts logins (at most 5 s)
            if server.poll() is not None:
                raise HobsError(f"sshd on {name} exited: see {directory / 'sshd.log'}")
            if subprocess.run(probe, capture_output=True, timeout=10).returncode == 0:
                return options
            time.sleep(0.1)
        raise HobsError(f"sshd on {name} does not accept logins: see {directory / 'sshd.log'}")

    def run_in(self, name: str) -> list[str]:
        """The command prefix that runs a program on host ``name``."""
        return ["ip", "netns", "exec", self.hosts[name].netns]

    # -- removing --------------------------------------------------------------------------
    def close(self) -> None:
        """Remove every namespace (and with it its veth ends) and bridge this lab made;
        what is already gone is skipped."""
        for server in self.servers:
            if server.poll() is None:
                server.terminate()
                try:
                    server.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    server.kill()
                    server.wait()
        self.servers.clear()
        for host in list(self.hosts.values()):
            subprocess.run(["ip", "netns", "del", host.netns], capture_output=True, timeout=10)
        for bridge in self.bridges:
            subprocess.run(["ip", "link", "del", bridge], capture_output=True, timeout=10)
        self.hosts.clear()
        self.bridges.clear()


LOCK = Path("/run/hobs-netns.lock")
"""Held while a lab picks a subnet and puts the root namespace on it (two labs at once)."""


@contextlib.contextmanager
def _allocating() -> Iterator[None]:
    with open(LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _free_subnet(wanted: str | None = None) -> str | None:
    """A ``10.77.N.0/24`` (N >= 10: below is the examples') that no interface of the root
    namespace has an address on (two bridges of one subnet there would take each other's
    routes); with ``wanted``: it, if it is free (None if not)."""
    done = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True, timeout=10)
    used = [
        ipaddress.ip_interface(w).network
        for w in done.stdout.split()
        if "/" in w and w[0].isdigit()
    ]
    choices = [wanted] if wanted else [f"10.77.{n}.0/24" for n in range(10, 250)]
    for subnet in choices:
        if not any(ipaddress.ip_network(subnet).overlaps(u) for u in used):
            return subnet
    if wanted:
        return None
    raise HobsError("no free 10.77.N.0/24 subnet left (old labs? 'ip netns list')")


def leftovers(tag_prefix: str = "hb") -> list[str]:
    """Namespaces whose name starts with a lab tag (what a killed test could leave)."""
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return [line.split()[0] for line in done.stdout.splitlines() if line.startswith(tag_prefix)]
