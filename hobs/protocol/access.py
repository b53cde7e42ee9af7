"""Who may write and who may read each key of a swarm, and the Zenoh access policy made from it.

``TABLE`` is the one source of truth: the README's key-space table shows its columns (a test
keeps them equal) and ``policy`` turns it into the ``access_control`` section every member
puts in its Zenoh config. Subjects are the swarm's members (``plant``, ``agent.<i>``,
``topology``, ``recorder``, ``launcher``) and two identities for people at the command
line: ``operator`` (may also kill, restart and change the graph) and ``observer``
(read-only, and never the truth). Every other subject and every unauthenticated peer is
denied, since the default is deny.

Zenoh checks a message against the policy of the process it enters (``ingress``, the
subject being the peer it comes from) and of the process it leaves (``egress``, the subject
being the peer it goes to). So a row becomes, for each writer, the right to bring its own
data in, and for each reader, the right to be sent the data and to ask for it. Asking
(subscriptions, queries, liveliness interest) may be sent to anyone: the peer that
receives the request decides. A subscription is allowed only if the whole key expression
lies inside what the subject may read (``hobs/<swarm>/**`` is refused to the observer as a
whole, since it covers the truth): ``narrow`` splits an expression into the parts a subject
may read.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any

from hobs.protocol.keys import ROOT

HUMANS = ("operator", "observer")
"""The command line's identities."""
EVERYONE = "everyone"
"""Every member and both command-line identities."""
OWN_AGENT = "agent i"
"""The agent whose label the key carries (``{i}``)."""
AGENTS = "agents"
"""Every agent."""
OWN_MEMBER = "member"
"""The member whose role and id the key carries (``{member}``)."""
SINGLE = ("plant", "topology", "recorder", "launcher")
"""The members there is one of."""

PUT, QUERYABLE, TOKEN = "put", "queryable", "token"
_ALL_READ = ("recorder", "launcher")


@dataclass(frozen=True)
class Row:
    """One key of the key space: how it is served, who writes it (answers it, for a
    queryable; declares it, for a token) and who reads it (queries it)."""

    key: str
    served: tuple[str, ...]
    writer: str
    readers: tuple[str, ...]


TABLE: tuple[Row, ...] = (
    Row("plant/y/{i}", (PUT,), "plant", (OWN_AGENT, *_ALL_READ)),
    Row("plant/truth", (PUT,), "plant", (*_ALL_READ, "operator")),
    Row("plant/clock", (PUT,), "plant", (AGENTS, "topology", *_ALL_READ, *HUMANS)),
    Row("agent/{i}/z/*/*", (PUT, QUERYABLE), OWN_AGENT, (AGENTS, *_ALL_READ, *HUMANS)),
    Row("agent/{i}/estimate", (PUT, QUERYABLE), OWN_AGENT, (AGENTS, "plant", *_ALL_READ, *HUMANS)),
    Row("agent/{i}/joined", (PUT,), OWN_AGENT, (AGENTS, *_ALL_READ, *HUMANS)),
    Row("topology/graph", (PUT, QUERYABLE), "topology", (AGENTS, *_ALL_READ, *HUMANS)),
    Row("topology/command", (QUERYABLE,), "topology", ("operator", "launcher")),
    Row("alive/{member}", (TOKEN,), OWN_MEMBER, (EVERYONE,)),
    Row("status/{member}", (QUERYABLE,), OWN_MEMBER, (EVERYONE,)),
    Row("fault", (PUT, QUERYABLE), "launcher", ("recorder", *HUMANS)),
    Row("control/network", (PUT,), "launcher", (AGENTS, "recorder", *HUMANS)),
    Row("control/launcher", (QUERYABLE,), "launcher", ("operator",)),
    Row("control/plant", (PUT,), "launcher", ("plant", "recorder", *HUMANS)),
)

# what a reader may ask for and be sent, and what a writer may bring in, per way of serving
_READ = {
    PUT: (("ingress", "declare_subscriber"), ("egress", "put")),
    QUERYABLE: (("ingress", "query"), ("egress", "declare_queryable"), ("egress", "reply")),
    TOKEN: (
        ("ingress", "declare_liveliness_subscriber"),
        ("ingress", "liveliness_query"),
        ("egress", "liveliness_token"),
    ),
}
_WRITE = {
    PUT: ("put",),
    QUERYABLE: ("declare_queryable", "reply"),
    TOKEN: ("liveliness_token",),
}
_ASK = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
_OPERATION = {"subscribe": "declare_subscriber", "query": "query", "put": "put"}


def members(m: int) -> list[str]:
    """The subject names of a swarm of ``m`` agents' members, as ``role.id``."""
    return [f"{role}.0" for role in SINGLE] + [f"agent.{i}" for i in range(1, m + 1)]


def subjects(m: int, routers: int = 0) -> list[str]:
    """Every subject of a swarm of ``m`` agents and ``routers`` Zenoh routers."""
    return [*members(m), *(f"router.{r}" for r in range(routers)), *HUMANS]


def subject_of(role: str, ident: int = 0) -> str:
    """The subject name of member ``role/ident``, or of a command-line identity."""
    return role if role in HUMANS else f"{role}.{ident}"


def common_name(swarm: str, subject: str) -> str:
    """The certificate's common name of ``subject`` in ``swarm``: ``hobs.<swarm>.<subject>``."""
    return f"{ROOT}.{swarm}.{subject}"


def _instances(who: str, key: str, m: int) -> list[tuple[str, str]]:
    """``(subject, key expression)`` for every subject ``who`` names on ``key``."""
    if who == OWN_AGENT:
        return [(f"agent.{i}", key.replace("{i}", str(i))) for i in range(1, m + 1)]
    if who == OWN_MEMBER:
        return [(s, key.replace("{member}", s.replace(".", "/"))) for s in members(m)]
    pattern = key.replace("{i}", "*").replace("{member}", "*/*")
    if who == AGENTS:
        return [(f"agent.{i}", pattern) for i in range(1, m + 1)]
    if who == EVERYONE:
        return [(s, pattern) for s in subjects(m)]
    return [(subject_of(who), pattern)]


def allowances(swarm: str, m: int, routers: int = 0) -> dict[tuple[str, str, str], set[str]]:
    """``(subject, flow, message) -> key expressions`` the policy allows. A router relays
    for everyone, so everything may come from it and go to it; what it relays was held to
    its sender's row when it entered the router."""
    prefix = f"{ROOT}/{swarm}/"
    allowed: dict[tuple[str, str, str], set[str]] = defaultdict(set)
    for row in TABLE:
        for served in row.served:
            for subject, key in _instances(row.writer, row.key, m):
                for message in _WRITE[served]:
                    allowed[subject, "ingress", message].add(prefix + key)
            for reader in row.readers:
                for subject, key in _instances(reader, row.key, m):
                    for flow, message in _READ[served]:
                        allowed[subject, flow, message].add(prefix + key)
    for subject in subjects(m):
        for message in _ASK:
            allowed[subject, "egress", message].add(f"{ROOT}/{swarm}/**")
    everything = {m for pairs in _READ.values() for _, m in pairs} | set(_ASK)
    everything |= {m for ms in _WRITE.values() for m in ms}
    for r in range(routers):
        for flow in ("ingress", "egress"):
            for message in everything:
                allowed[f"router.{r}", flow, message].add(f"{ROOT}/{swarm}/**")
    return allowed


def policy(swarm: str, m: int, by: str = "cert_common_names", routers: int = 0) -> dict[str, Any]:
    """The ``access_control`` section of a member's Zenoh config (a swarm of ``m`` agents
    and ``routers`` routers). ``by`` is how a subject is recognised: ``cert_common_names``
    (mutual TLS) or ``usernames`` (user/password)."""
    groups: dict[tuple[str, tuple[str, ...], tuple[str, ...]], list[str]] = defaultdict(list)
    by_rule: dict[tuple[str, str, tuple[str, ...]], list[str]] = defaultdict(list)
    for (subject, flow, message), keys in allowances(swarm, m, routers).items():
        by_rule[flow, message, tuple(sorted(keys))].append(subject)
    for (flow, message, keys), who in by_rule.items():
        groups[flow, keys, tuple(sorted(who))].append(message)
    rules, policies = [], []
    for n, ((flow, keys, who), messages) in enumerate(sorted(groups.items())):
        rule = f"r{n}"
        rules.append(
            {
                "id": rule,
                "permission": "allow",
                "flows": [flow],
                "messages": sorted(messages),
                "key_exprs": list(keys),
            }
        )
        policies.append({"rules": [rule], "subjects": list(who)})
    if by == "cert_common_names":
        named = [{"id": s, by: [common_name(swarm, s)]} for s in subjects(m, routers)]
    else:
        named = [{"id": s, by: [s]} for s in subjects(m, routers)]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": named,
        "policies": policies,
    }


def includes(outer: str, inner: str) -> bool:
    """Whether key expression ``outer`` covers every key ``inner`` covers (``*`` is one
    chunk, ``**`` any number), as Zenoh decides whether a subscription is allowed."""
    a, b = outer.split("/"), inner.split("/")

    def go(i: int, j: int) -> bool:
        if i == len(a):
            return j == len(b)
        if a[i] == "**":
            return any(go(i + 1, k) for k in range(j, len(b) + 1))
        if j == len(b) or b[j] == "**":
            return False
        return (a[i] == "*" or a[i] == b[j]) and go(i + 1, j + 1)

    return go(0, 0)


def intersects(one: str, other: str) -> bool:
    """Whether some key matches both key expressions."""
    a, b = one.split("/"), other.split("/")

    def go(i: int, j: int) -> bool:
        if i == len(a) and j == len(b):
            return True
        if i < len(a) and a[i] == "**":
            return go(i + 1, j) or (j < len(b) and go(i, j + 1))
        if j < len(b) and b[j] == "**":
            return go(i, j + 1) or (i < len(a) and go(i + 1, j))
        if i == len(a) or j == len(b):
            return False
        return (a[i] == b[j] or "*" in (a[i], b[j])) and go(i + 1, j + 1)

    return go(0, 0)


def intersection(expr: str, pattern: str) -> set[str]:
    """The keys both ``expr`` and ``pattern`` match, as key expressions (``pattern`` without
    ``**``: then every alignment of ``expr`` on its chunks gives one)."""
    a, b = expr.split("/"), pattern.split("/")
    found: set[str] = set()

    def go(i: int, j: int, out: tuple[str, ...]) -> None:
        if i == len(a) and j == len(b):
            found.add("/".join(out))
            return
        if i < len(a) and a[i] == "**":
            go(i + 1, j, out)
            if j < len(b):
                go(i, j + 1, (*out, b[j]))
            return
        if i == len(a) or j == len(b):
            return
        if a[i] == b[j] or b[j] == "*":
            go(i + 1, j + 1, (*out, a[i]))
        elif a[i] == "*":
            go(i + 1, j + 1, (*out, b[j]))

    if "**" in b:
        return (
            {expr} if includes(pattern, expr) else ({pattern} if includes(expr, pattern) else set())
        )
    go(0, 0, ())
    return found


def readable(swarm: str, m: int, subject: str, operation: str) -> list[str]:
    """The key expressions ``subject`` may ``subscribe`` to or ``query`` (or ``put``)."""
    flow = "egress" if operation == "put" else "ingress"
    message = _OPERATION[operation]
    return sorted(allowances(swarm, m).get((subject, flow, message), set()))


def narrow(
    swarm: str, m: int, subject: str, operation: str, expr: str
) -> tuple[list[str], list[str]]:
    """``(allowed, refused)``: the key expressions to use instead of ``expr`` (itself when
    the policy allows it whole; else the allowed ones inside it), and the ones of the
    policy ``expr`` reaches that ``subject`` may not ``operation``."""
    allowed = readable(swarm, m, subject, operation)
    if any(includes(a, expr) for a in allowed):
        return [expr], []
    inside = sorted({k for a in allowed for k in intersection(expr, a)})
    refused = [
        k
        for k in patterns(swarm, QUERYABLE if operation == "query" else PUT)
        if intersects(expr, k) and not any(includes(a, k) or includes(k, a) for a in inside)
    ]
    return inside, refused


def patterns(swarm: str, served: str) -> list[str]:
    """Every key of the table served as ``served``, as a key expression of ``swarm``."""
    return [
        f"{ROOT}/{swarm}/" + row.key.replace("{i}", "*").replace("{member}", "*/*")
        for row in TABLE
        if served in row.served
    ]


def table_rows(m_label: str = "i") -> list[tuple[str, str, str, str]]:
    """The table as the README shows it: ``(key, served, written by, read by)``."""

    def who(name: str) -> str:
        return {
            OWN_AGENT: f"agent `{m_label}`",
            OWN_MEMBER: "that member",
            AGENTS: "every agent",
            EVERYONE: "everyone",
        }.get(name, name)

    rows = []
    for row in TABLE:
        key = row.key.replace("{i}", f"<{m_label}>").replace("{member}", "<role>/<id>")
        if key.startswith("agent/") and key.endswith("z/*/*"):
            key = key.replace("z/*/*", "z/<j>/<k>")
        rows.append(
            (
                f"`hobs/<swarm>/{key}`",
                ", ".join(row.served),
                who(row.writer),
                ", ".join(who(r) for r in row.readers),
            )
        )
    return rows
