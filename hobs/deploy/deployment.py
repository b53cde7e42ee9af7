"""A deployment file: which hosts a swarm spans, and which members run on each.

```toml
launcher = "10.77.0.254"      # the address the launcher (and the command line) listens on

[[hosts]]
name = "sensors"
address = "10.77.0.1"         # the address hobs listens on there
start = "netns"               # local | netns | ssh
netns = "hobs-sensors"        # start = "netns": the namespace (``ip netns exec``)
plant = true
recorder = true

[[hosts]]
name = "robot1"
address = "10.77.0.2"
start = "ssh"                 # ssh robot1 'exec hobs agent ...' (``hobs.deploy.remote``)
ssh = "pi@robot1.local"
ssh_options = ["-i", "~/.ssh/hobs"]
hobs = "/home/pi/venv/bin/hobs"
agents = [1, 2]
topology = true
```

Every agent of the config, the plant, the topology controller and the recorder run on
exactly one host. Members listen on ``tls/<address>:<port>`` (``port``, 7447 by default,
is the first of the host's ports, one per member there); a ``local`` host picks free ports
of this machine instead. Errors name the field, like the config's.
"""

from __future__ import annotations

import ipaddress
import shlex
import tomllib
from pathlib import Path, PurePosixPath
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hobs.config import _MESSAGES, format_location
from hobs.deploy.remote import Ssh
from hobs.errors import ConfigError

SINGLE_ROLES = ("plant", "topology", "recorder")
NAME = r"^[A-Za-z0-9_-]{1,32}$"


class Host(BaseModel):
    """One host of the deployment."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=NAME)
    address: str
    start: Literal["local", "netns", "ssh"] = "local"
    netns: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    ssh: str | None = None
    """``start = "ssh"``: ``user@host`` (or a name from ``~/.ssh/config``)."""
    ssh_options: list[str] = []
    """More arguments for ssh (``["-p", "2222", "-i", "KEY"]``)."""
    hobs: str = "hobs"
    """``start = "ssh"``: the command that runs hobs there (a virtualenv's ``bin/hobs``)."""
    workdir: str = "hobs-runs"
    """``start = "ssh"``: where runs go there (relative: to the login directory); this
    host's is ``WORKDIR/<swarm>/<host name>``."""
    port: int = Field(default=7447, ge=1024, le=65000)
    also: list[str] = []
    """More addresses of the host (its legs on other subnets)."""
    router: bool = False
    """Run Zenoh routers there (``hobs router``), one on each of its addresses, linked to
    each other and to every other host's, and to nothing else: members reach each other
    through them where they cannot directly. (Zenoh routes between peers through routers
    linked to each other; one router between two peers that cannot reach each other does
    not relay.)"""
    agents: list[int] = []
    plant: bool = False
    topology: bool = False
    recorder: bool = False

    @model_validator(mode="after")
    def _how_to_start(self) -> Host:
        try:
            ipaddress.ip_address(self.address)
        except ValueError:
            if not self.address or " " in self.address:
                raise ValueError(
                    f"address {self.address!r} is not an address or host name"
                ) from None
        if self.start == "netns" and not self.netns:
            raise ValueError("start = 'netns' needs netns = NAME (the namespace)")
        if self.start == "ssh" and not self.ssh:
            raise ValueError("start = 'ssh' needs ssh = 'user@host'")
        if self.start == "ssh" and not shlex.split(self.hobs):
            raise ValueError("hobs: the command that runs hobs there is empty")
        return self

    @property
    def roles(self) -> list[tuple[str, int]]:
        """``(role, id)`` of every member this host runs but its router."""
        single = [(role, 0) for role in SINGLE_ROLES if getattr(self, role)]
        return single + [("agent", a) for a in self.agents]

    @property
    def addresses(self) -> list[str]:
        return [self.address, *self.also]

    def prefix(self) -> list[str]:
        """The command prefix that starts a program on this host (``ssh`` hosts: see
        ``remote``)."""
        if self.start == "netns":
            return ["ip", "netns", "exec", str(self.netns)]
        return []

    def remote(self, swarm: str) -> Ssh | None:
        """How to reach an ``ssh`` host, and its run directory for ``swarm``."""
        if self.start != "ssh":
            return None
        return Ssh(
            str(self.ssh),
            tuple(self.ssh_options),
            tuple(shlex.split(self.hobs)),
            str(PurePosixPath(self.workdir, swarm, self.name)),
        )


class Deployment(BaseModel):
    """The whole file."""

    model_config = ConfigDict(extra="forbid")

    launcher: str = "127.0.0.1"
    hosts: list[Host] = Field(min_length=1)

    def where(self) -> dict[str, tuple[Host, str]]:
        """``role/id`` -> the host that runs it and the address it listens on (routers too:
        ``router/<n>``, one per address of a host with ``router = true``, in file order)."""
        sites = [(h, a) for h in self.hosts if h.router for a in h.addresses]
        placed = {f"router/{n}": site for n, site in enumerate(sites)}
        for h in self.hosts:
            placed |= {f"{role}/{ident}": (h, h.address) for role, ident in h.roles}
        return placed

    @property
    def routers(self) -> int:
        return sum(len(h.addresses) for h in self.hosts if h.router)

    def check(self, m: int) -> None:
        """Every member of a swarm of ``m`` agents on exactly one host (``ConfigError``)."""
        seen: dict[str, int] = {}
        for n, host in enumerate(self.hosts, start=1):
            for a in host.agents:
                if not 1 <= a <= m:
                    raise ConfigError(
                        f"hosts[{n}].agents", f"{a} is not an agent (agents are 1..{m})"
                    )
            for role, ident in host.roles:
                name = f"{role}/{ident}"
                if name in seen:
                    what = f"agent {ident}" if role == "agent" else role
                    field = "agents" if role == "agent" else role
                    raise ConfigError(
                        f"hosts[{n}].{field}", f"{what} already runs on hosts[{seen[name]}]"
                    )
                seen[name] = n
        names = [h.name for h in self.hosts]
        for n, name in enumerate(names, start=1):
            if names.index(name) != n - 1:
                raise ConfigError(f"hosts[{n}].name", f"{name!r} names two hosts")
        wanted = [f"{r}/0" for r in SINGLE_ROLES] + [f"agent/{a}" for a in range(1, m + 1)]
        missing = [w for w in wanted if w not in seen]
        if missing:
            raise ConfigError("hosts", f"no host runs {', '.join(missing)}")

    @property
    def addresses(self) -> list[str]:
        """Every address the swarm's certificates must name."""
        return sorted({self.launcher, *(a for h in self.hosts for a in h.addresses)})


def check_here(deployment: Deployment, path: str | Path) -> None:
    """Raise ``ConfigError`` if an address this machine must listen on (the launcher's,
    a ``local`` host's) is not one of its own: nothing could listen there, and the run
    would fail half laid out. A file with namespace hosts is most likely missing its lab."""
    import errno
    import socket

    here = [("launcher", deployment.launcher)]
    here += [
        (f"hosts[{n}].address", address)
        for n, host in enumerate(deployment.hosts, start=1)
        if host.start == "local"
        for address in host.addresses
    ]
    for field, address in here:
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((address, 0))
        except OSError as exc:
            if exc.errno not in (errno.EADDRNOTAVAIL, errno.EINVAL):
                raise ConfigError(field, f"cannot listen on {address}: {exc.strerror}") from None
            lab = any(h.start == "netns" for h in deployment.hosts)
            hint = f": is the lab running? hobs lab {path}" if lab else ""
            raise ConfigError(field, f"{address} is not an address of this machine{hint}") from None


def load(path: str | Path, m: int | None) -> Deployment:
    """Read, validate and check a deployment file for a swarm of ``m`` agents (None: the
    hosts only, not which members run where)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(str(path), "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    if isinstance(data, dict) and {"system", "agents"} <= data.keys() and "hosts" not in data:
        raise ConfigError(
            str(path),
            "is a hobs config (it has [system] and [[agents]]), not a deployment file (hosts "
            "and where each member runs: see the README's 'Several hosts')",
        )
    try:
        deployment = Deployment.model_validate(data)
    except ValidationError as exc:
        err = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
        reason = _MESSAGES.get(err["type"], err["msg"]).removeprefix("Value error, ")
        raise ConfigError(format_location(err["loc"]) or "deployment", reason) from None
    if m is not None:
        deployment.check(m)
    return deployment
