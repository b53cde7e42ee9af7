"""Scripted faults: what happens to which process at which simulated time.

From the config (``[[faults]]``) or the command line (``--kill 2@8``). Targets are members:
``agent/<i>``, ``router/<n>``, ``plant/0``, ``topology/0``, ``recorder/0``; a partition is
two faults, one that splits the agents into groups and one that heals it; a cut of a
deployment's host (``host/<name>``) is two, one that takes its link down and one that
brings it back (``restore``); a ``topology``
fault is a runtime command sent to ``topology/0``, as ``hobs topology set|remove|add`` sends
it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from hobs.config import Config, FaultConfig
from hobs.errors import ConfigError, HobsError
from hobs.protocol.control import Command
from hobs.topology.client import describe

if TYPE_CHECKING:
    from hobs.deploy.deployment import Deployment, Host

AGENT_ACTIONS = ("kill", "restart", "stop", "cont")
ROUTER_ACTIONS = {f"{action}_router": action for action in AGENT_ACTIONS}
PROCESS_ACTIONS = {
    "kill_plant": ("kill", "plant/0"),
    "restart_plant": ("restart", "plant/0"),
    "kill_topology": ("kill", "topology/0"),
    "restart_topology": ("restart", "topology/0"),
    "kill_recorder": ("kill", "recorder/0"),
    "restart_recorder": ("restart", "recorder/0"),
}


@dataclass(frozen=True)
class Fault:
    at: float
    action: str
    """``kill``, ``restart``, ``stop`` (SIGSTOP), ``cont`` (SIGCONT), ``partition``, ``heal``,
    ``cut``, ``restore`` (a host's link) or ``topology`` (``command`` to the topology
    controller)."""
    target: str
    groups: tuple[tuple[int, ...], ...] | None = None
    command: Command | None = None
    source: str = field(default="", compare=False)
    """Where it was asked for (``faults[3].kill_router``, ``--kill``): what an error names."""

    def describe(self) -> str:
        if self.action == "topology" and self.command is not None:
            return f"topology {describe(self.command)}"
        if self.action == "partition":
            return "partition " + " | ".join(",".join(map(str, g)) for g in self.groups)
        if self.action == "heal":
            return "heal the partition"
        if self.action in ("cut", "restore"):
            return f"{self.action} the link of {self.target}"
        return f"{self.action} {self.target}"


def member(text: str, m: int | None, field: str) -> str:
    """``"2"`` -> ``agent/2``; ``plant``, ``topology``, ``recorder`` -> ``<role>/0`` (the
    ``role/id`` a ``LauncherRequest`` names); ``router/N`` as it is (the launcher knows
    whether there is one). ``m`` is the number of agents; None when it is not known here
    (the launcher then checks the label). Raises ``ConfigError``."""
    text = text.strip().lower()
    if text in ("plant", "topology", "recorder"):
        return f"{text}/0"
    for role in ("plant", "topology", "recorder"):
        if text == f"{role}/0":
            return text
    number = text[len("router/") :]
    if text.startswith("router/") and number.isascii() and number.isdigit():
        return f"router/{int(text[len('router/') :])}"
    name = text[len("agent/") :] if text.startswith("agent/") else text
    if (
        not (name.isascii() and name.isdigit())
        or (m is not None and not 1 <= int(name) <= m)
        or int(name) < 1
    ):
        agents = f"agents are 1..{m}" if m is not None else "agents are 1, 2, ..."
        raise ConfigError(
            field,
            f"{text!r} is not an agent ({agents}) nor plant, topology, recorder or router/N",
        )
    return f"agent/{int(name)}"


def from_config(config: Config) -> list[Fault]:
    m = len(config.agents)
    out: list[Fault] = []
    for k, f in enumerate(config.faults, start=1):
        out += _expand(f, m, f"faults[{k}]")
    return sorted(out, key=lambda f: f.at)


def _expand(f: FaultConfig, m: int, where: str) -> list[Fault]:
    action = f.action
    source = f"{where}.{action}"
    if action in AGENT_ACTIONS:
        target = member(str(getattr(f, action)), m, source)
        return [Fault(f.at, action, target, source=source)]
    if action in ROUTER_ACTIONS:
        target = f"router/{getattr(f, action)}"
        return [Fault(f.at, ROUTER_ACTIONS[action], target, source=source)]
    if action in PROCESS_ACTIONS:
        what, target = PROCESS_ACTIONS[action]
        return [Fault(f.at, what, target, source=source)]
    if action == "topology":
        for name, labels in (("agent", [f.agent]), ("neighbors", f.neighbors or [])):
            _check_agents(labels, m, f"{where}.{name}")
        command = Command(f.topology, f.agent, f.neighbors, f.effective, f.force)
        return [Fault(f.at, "topology", "topology/0", command=command, source=source)]
    if action == "cut_host":
        host = f"host/{f.cut_host}"
        return [
            Fault(f.at, "cut", host, source=source),
            Fault(f.until, "restore", host, source=source),
        ]
    groups = tuple(tuple(sorted(set(g))) for g in f.partition)
    for g in groups:
        _check_agents(g, m, source)
    return [
        Fault(f.at, "partition", "network", groups, source=source),
        Fault(f.until, "heal", "network", source=source),
    ]


def _check_agents(labels: list[int] | tuple[int, ...], m: int, where: str) -> None:
    for a in labels:
        if not 1 <= a <= m:
            raise ConfigError(where, f"{a} is not an agent (agents are 1..{m})")


def check_routers(faults: list[Fault], routers: int) -> None:
    """Raise ``ConfigError`` naming the first fault on a router a swarm with ``routers``
    routers does not have: said before anything is made, not found out as the fault acts."""
    for f in faults:
        role, _, ident = f.target.partition("/")
        if role != "router" or int(ident) < routers:
            continue
        if routers == 0:
            has = (
                "it has no routers (they come with --links hub, or router = true on a host "
                "of a deployment file)"
            )
        elif routers == 1:
            has = "its only router is router/0"
        else:
            has = f"its routers are router/0..router/{routers - 1}"
        raise ConfigError(
            f.source or f.describe(), f"{f.target} is not a member of this swarm: {has}"
        )


CUT_IN_LOCKSTEP = (
    "lockstep cuts only a host of agents alone (an agent cut off is started again once its "
    "link is back; a plant, controller, recorder or router cut off would hold the run)"
)


def others_on(host: Host) -> list[str]:
    """The members on ``host`` that are not agents."""
    roles = [r for r in ("plant", "topology", "recorder") if getattr(host, r)]
    return [f"{r}/0" for r in roles] + (["its routers"] if host.router else [])


def check_hosts(faults: list[Fault], deployment: Deployment | None, mode: str) -> None:
    """Raise ``ConfigError`` naming the first cut of a host that is not one of the
    deployment's hosts started in a network namespace (the only links the launcher can
    pull), or, in lockstep, one with members other than agents: said before anything is
    made."""
    hosts = {h.name: h for h in deployment.hosts if h.start == "netns"} if deployment else {}
    for f in faults:
        if f.action != "cut":
            continue
        name = f.target.partition("/")[2]
        if name in hosts:
            if mode == "lockstep" and (others := others_on(hosts[name])):
                raise ConfigError(
                    f.source or f.describe(),
                    f"{CUT_IN_LOCKSTEP}: {name!r} has {', '.join(others)}; run it with "
                    "--mode realtime",
                )
            continue
        if deployment is None:
            why = "the swarm runs on this machine alone (cut_host needs --deploy)"
        elif not hosts:
            why = "the deployment has no host with start = 'netns'"
        else:
            why = f"the deployment's namespace hosts are {', '.join(hosts)}"
        raise ConfigError(f.source or f.describe(), f"{name!r} is not a host to cut: {why}")


def not_simulated(faults: list[Fault]) -> list[dict[str, object]]:
    """The summary warning of a simulation of a config with scripted ``faults``: the
    simulator runs none of them (none: no warning)."""
    done = [f for f in faults if f.action != "heal"]
    if not done:
        return []
    said = ", ".join(f"{f.describe()} at t = {f.at:g} s" for f in done)
    message = (
        f"the simulator ran none of the config's scripted faults ({said}): these are the "
        "numbers without them (hobs swarm up runs them)"
    )
    return [{"kind": "faults_not_simulated", "t": None, "message": message}]


CLI_FAULT = re.compile(r"^\s*([A-Za-z0-9/]+)\s*@\s*([0-9.eE+-]+)\s*$")


def from_cli(action: str, text: str, m: int) -> Fault:
    """``--kill 2@8`` -> kill agent 2 at t = 8 s (``--kill plant@8`` for the plant)."""
    match = CLI_FAULT.match(text)
    try:
        at = float(match.group(2)) if match else None
    except ValueError:
        at = None
    if match is None or at is None:
        raise HobsError(
            f"--{action}: {text!r} is not WHO@TIME (for example 2@8: agent 2 at t = 8 s)"
        )
    if not at >= 0:
        raise HobsError(f"--{action}: {text!r}: the time must be seconds >= 0, not {at:g}")
    return Fault(at, action, member(match.group(1), m, f"--{action}"), source=f"--{action}")
