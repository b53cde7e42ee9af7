"""Security: credentials, the access policy made from the key space, and what a live swarm
does with intruders, the observer and the operator."""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from hypothesis import given, settings
from hypothesis import strategies as st

from hobs.deploy import creds
from hobs.errors import HobsError
from hobs.protocol import access
from hobs.recorder.store import Recording
from tests.conftest import EXAMPLES, ROOT
from tests.swarm import swarm_up
from tests.test_swarm import recorded_vs_simulated

# -- the policy ------------------------------------------------------------------------------
chunks = st.lists(st.sampled_from(["a", "b", "*", "**"]), min_size=1, max_size=4)


def _canonical(parts: list[str]) -> str | None:
    expr = "/".join(parts)
    try:
        return expr if str(zenoh.KeyExpr(expr)) == expr else None
    except Exception:
        return None


@settings(max_examples=400, deadline=None)
@given(chunks, chunks)
def test_key_expression_inclusion_and_intersection_agree_with_zenoh(a, b) -> None:
    one, other = _canonical(a), _canonical(b)
    if one is None or other is None:
        return
    ka, kb = zenoh.KeyExpr(one), zenoh.KeyExpr(other)
    assert access.includes(one, other) == ka.includes(kb), (one, other)
    assert access.intersects(one, other) == ka.intersects(kb), (one, other)


@settings(max_examples=300, deadline=None)
@given(chunks, st.lists(st.sampled_from(["a", "b", "*"]), min_size=1, max_size=4))
def test_the_intersection_covers_exactly_the_keys_both_match(a, b) -> None:
    expr, pattern = _canonical(a), "/".join(b)
    if expr is None:
        return
    parts = access.intersection(expr, pattern)
    for part in parts:
        assert access.includes(expr, part) and access.includes(pattern, part)
    for n in range(1, 5):
        for key in _keys(n):
            both = access.includes(expr, key) and access.includes(pattern, key)
            assert both == any(access.includes(p, key) for p in parts), (expr, pattern, key)


def _keys(n: int) -> list[str]:
    out = [""]
    for _ in range(n):
        out = [f"{k}/{c}" if k else c for k in out for c in ("a", "b", "c")]
    return out


def _allowed(m: int, subject: str, flow: str, message: str) -> set[str]:
    return access.allowances("s", m).get((subject, flow, message), set())


def test_each_agent_writes_only_its_own_subtree_and_reads_only_its_own_samples() -> None:
    for i in range(1, 5):
        agent = f"agent.{i}"
        assert _allowed(4, agent, "ingress", "put") == {
            f"hobs/s/agent/{i}/z/*/*",
            f"hobs/s/agent/{i}/estimate",
            f"hobs/s/agent/{i}/joined",
        }
        assert _allowed(4, agent, "ingress", "declare_queryable") == {
            f"hobs/s/agent/{i}/z/*/*",
            f"hobs/s/agent/{i}/estimate",
            f"hobs/s/status/agent/{i}",
        }
        assert _allowed(4, agent, "ingress", "liveliness_token") == {f"hobs/s/alive/agent/{i}"}
        reads = _allowed(4, agent, "ingress", "declare_subscriber")
        assert f"hobs/s/plant/y/{i}" in reads
        assert not {f"hobs/s/plant/y/{j}" for j in range(1, 5) if j != i} & reads
        assert "hobs/s/plant/truth" not in reads and "hobs/s/plant/truth" not in _allowed(
            4, agent, "egress", "put"
        )
        assert {
            "hobs/s/agent/*/z/*/*",
            "hobs/s/agent/*/estimate",
            "hobs/s/agent/*/joined",
            "hobs/s/topology/graph",
        } <= reads
        assert "hobs/s/plant/clock" in reads
        assert not _allowed(4, agent, "ingress", "query") & {
            "hobs/s/control/launcher",
            "hobs/s/topology/command",
        }


def test_only_the_plant_the_topology_and_the_launcher_write_their_keys() -> None:
    subjects = access.subjects(4)
    writers: dict[str, set[str]] = {}
    for s in subjects:
        for message in ("put", "declare_queryable"):
            for key in _allowed(4, s, "ingress", message):
                writers.setdefault(key, set()).add(s)
    assert writers["hobs/s/plant/y/*"] == writers["hobs/s/plant/truth"] == {"plant.0"}
    assert writers["hobs/s/plant/clock"] == {"plant.0"}
    assert writers["hobs/s/topology/graph"] == writers["hobs/s/topology/command"] == {"topology.0"}
    for key in ("control/launcher", "control/network", "control/plant", "fault"):
        assert writers[f"hobs/s/{key}"] == {"launcher.0"}
    for human in access.HUMANS:
        for message in ("put", "declare_queryable", "reply", "liveliness_token"):
            assert not _allowed(4, human, "ingress", message), (human, message)


def test_only_the_operator_gives_orders_and_the_observer_never_sees_the_truth() -> None:
    askers = {
        key: {s for s in access.subjects(4) if key in _allowed(4, s, "ingress", "query")}
        for key in ("hobs/s/control/launcher", "hobs/s/topology/command")
    }
    # the launcher sends the scripted topology commands, as the operator's hobs topology does
    assert askers == {
        "hobs/s/control/launcher": {"operator"},
        "hobs/s/topology/command": {"operator", "launcher.0"},
    }
    observer = _allowed(4, "observer", "ingress", "declare_subscriber")
    assert "hobs/s/plant/truth" not in observer and not any("plant/y" in k for k in observer)
    assert {"hobs/s/agent/*/estimate", "hobs/s/agent/*/z/*/*", "hobs/s/topology/graph"} <= observer
    assert "hobs/s/status/*/*" in _allowed(4, "observer", "ingress", "query")
    for reader in ("recorder.0", "launcher.0"):  # they read everything (but their own)
        reads = _allowed(4, reader, "ingress", "declare_subscriber")
        own = _allowed(4, reader, "ingress", "put")
        assert set(access.patterns("s", access.PUT)) - own <= reads, reader


def test_the_policy_names_every_subject_by_its_certificate_and_denies_by_default() -> None:
    policy = access.policy("s", 3)
    assert policy["enabled"] and policy["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in policy["subjects"]} == {
        s: [f"hobs.s.{s}"] for s in access.subjects(3)
    }
    rules = {r["id"] for r in policy["rules"]}
    assert all(r["permission"] == "allow" for r in policy["rules"])
    assert all(set(p["rules"]) <= rules for p in policy["policies"])
    by_user = access.policy("s", 3, by="usernames")
    assert by_user["subjects"][0] == {"id": "plant.0", "usernames": ["plant.0"]}


def test_the_readme_key_space_table_is_the_policy_table() -> None:
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### Key space") :]
    shown = []
    for line in section.splitlines()[1:]:
        if line.startswith("| `hobs/"):
            shown.append(tuple(c.strip() for c in line.strip("|").split("|"))[:4])
        elif shown and not line.startswith("|"):
            break
    assert shown == access.table_rows()


# -- credentials -----------------------------------------------------------------------------
def test_creds_init_makes_a_ca_and_a_private_identity_per_subject(tmp_path) -> None:
    root = creds.init(tmp_path, "demo", 2, ("127.0.0.1", "localhost", "10.0.0.7"))
    assert stat.S_IMODE(root.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((root / "ca" / "cert.pem").read_bytes())
    for subject in access.subjects(2):
        place = root / subject
        assert stat.S_IMODE(place.stat().st_mode) == 0o700
        assert stat.S_IMODE((place / "key.pem").stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate((place / "cert.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN=hobs.demo.{subject}"
        cert.verify_directly_issued_by(ca)
        assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == [
            "127.0.0.1",
            "10.0.0.7",
        ]
        found = creds.identity(place, "demo")
        assert (found.subject, found.swarm, found.agents) == (subject, "demo", 2)
    assert creds.usable(tmp_path, "demo", 2) and not creds.usable(tmp_path, "demo", 3)
    assert not creds.usable(tmp_path, "other", 2)
    assert creds.about(tmp_path) == ("demo", 2, 0)
    with pytest.raises(HobsError, match=r"credentials are already there \(--force"):
        creds.init(tmp_path, "demo", 2)


@settings(max_examples=40, deadline=None)
@given(
    cn=st.text(
        st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=64
    ).filter(lambda cn: len(cn.encode()) <= 64)  # X.509's upper bound, in UTF-8 bytes
)
def test_the_common_name_is_read_as_cryptography_reads_it(tmp_path_factory, cn: str) -> None:
    """Members read their certificate's name without ``cryptography`` (10 MB each)."""
    import datetime

    from hobs.deploy import certificates

    now = datetime.datetime.now(datetime.UTC)
    ca_key, ca_cert = certificates.make_ca("demo", now)
    _, cert = certificates.issue(ca_key, ca_cert, cn, ("127.0.0.1",), now)
    path = tmp_path_factory.mktemp("cn") / "cert.pem"
    path.write_bytes(certificates.pem(cert))
    assert (
        creds.common_name_of(path)
        == cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
    )


@pytest.mark.parametrize(
    "text",
    [
        "",
        "hello",
        "-----BEGIN CERTIFICATE-----\n!!!\n-----END CERTIFICATE-----\n",
        "-----BEGIN CERTIFICATE-----\nMAMCAQE=\n-----END CERTIFICATE-----\n",
    ],
)
def test_what_is_not_a_certificate_is_a_value_error(tmp_path, text: str) -> None:
    path = tmp_path / "cert.pem"
    path.write_text(text)
    with pytest.raises(ValueError):
        creds.common_name_of(path)


@pytest.mark.untimed
def test_a_member_reading_its_identity_does_not_load_cryptography(tmp_path) -> None:
    root = creds.init(tmp_path, "demo", 2)
    code = (
        "import sys; from hobs.deploy import creds; from pathlib import Path; "
        f"c = creds.identity(Path({str(root / 'agent.1')!r}), 'demo'); "
        "print(c.subject, 'cryptography' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["agent.1", "False"]


def test_a_bad_identity_is_one_line_naming_it(tmp_path) -> None:
    root = creds.init(tmp_path, "demo", 2)
    place = root / "agent.1"
    with pytest.raises(HobsError) as exc:
        creds.identity(place, "other")
    assert str(exc.value) == f"identity {place}: belongs to swarm 'demo', not 'other'"
    os.chmod(place / "key.pem", 0o644)
    with pytest.raises(HobsError) as exc:
        creds.identity(place)
    assert str(exc.value) == (
        f"identity {place}: key.pem may be read by others (mode 644); chmod 600 {place / 'key.pem'}"
    )
    (root / "agent.2" / "ca.pem").unlink()
    with pytest.raises(HobsError) as exc:
        creds.identity(root / "agent.2")
    assert str(exc.value) == f"identity {root / 'agent.2'}: ca.pem is missing"


def test_a_member_with_another_members_identity_does_not_start(tmp_path) -> None:
    from hobs.cli import main

    run = tmp_path / "run"
    assert main(["creds", "init", str(run), "--config", str(EXAMPLES / "paper.toml")]) == 0
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hobs",
            "agent",
            str(EXAMPLES / "paper.toml"),
            "--id",
            "2",
            "--identity",
            str(run / "creds" / "agent.3"),
            "--connect",
            "tls/127.0.0.1:9",
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 2
    assert result.stderr == (
        f"hobs: error: --identity: {run / 'creds' / 'agent.3'} is agent.3's identity, not agent.2's\n"
    )


# -- a live swarm ----------------------------------------------------------------------------
STRANGERS = ("anonymous", "stranger agent.3", "stranger operator")
"""The intruders without a key of the swarm's."""


def start_intruders(
    tmp_path: Path,
    run,
    seconds: float,
    who: tuple[str, ...] = (*STRANGERS, "agent.3"),
    prefix: tuple[str, ...] = (),
    entry: dict | None = None,
) -> dict[str, subprocess.Popen]:
    """The intruders ``who`` of ``tests/intruder.py`` against ``run``, started now (their
    command line after ``prefix``: ``ip netns exec NS`` runs them on another host); they
    find the swarm in the registry, or in ``entry`` (the registry's entry, read already)."""
    other = creds.init(tmp_path / "elsewhere", run.name, 3)
    mine = run.out / "creds"
    specs = {
        "anonymous": {"kind": "anonymous"},
        "stranger agent.3": {"kind": "tls", **_files(other / "agent.3")},
        "stranger operator": {"kind": "tls", **_files(other / "operator")},
        "agent.3": {"kind": "tls", **_files(mine / "agent.3")},
    }
    specs = {name: specs[name] for name in who}
    started = {}
    for name, spec in specs.items():
        path = tmp_path / f"{name.replace(' ', '-')}.json"
        spec |= {
            "registry": run.env["HOBS_RUNTIME_DIR"],
            "swarm": run.name,
            "agents": 3,
            "seconds": seconds,
            "entry": entry,
            "out": str(path.with_suffix(".out.json")),
        }
        path.write_text(json.dumps(spec))
        started[name] = subprocess.Popen(
            [*prefix, sys.executable, "-m", "tests.intruder", str(path)], cwd=ROOT, env=run.env
        )
    return started


def intruders_during(tmp_path: Path, run, intruders: dict[str, subprocess.Popen]) -> dict:
    """Wait for the run and the intruders (killing those still running if anything
    failed); their reports, by name."""
    try:
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
        for p in intruders.values():
            p.wait(timeout=20)
    finally:
        for p in intruders.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    return {
        name: json.loads((tmp_path / f"{name.replace(' ', '-')}.out.json").read_text())
        for name in intruders
    }


def assert_strangers_got_nothing(reports: dict) -> None:
    """No peer, no message, no reply for any intruder without a key of the swarm's, though
    each sent its forgeries."""
    for name in STRANGERS:
        assert reports[name]["peers"] == 0 and reports[name]["received"] == {}, (name, reports)
        assert reports[name]["kill_replies"] == 0 and reports[name]["sent"] > 0


def _files(place: Path) -> dict[str, str]:
    return {n: str(place / f"{n}.pem") for n in ("cert", "key", "ca")}


@pytest.mark.exact
def test_intruders_change_nothing_in_a_lockstep_run(tmp_path) -> None:
    """A peer without credentials, one with another CA's certificates (as agent 3 and as
    the operator), and one with agent 3's stolen key and no policy of its own forge z, y,
    the graph, a partition, a member's token and a kill, all through a lockstep run: it
    still equals the simulator, no member turned a message away (none reached them), and
    only the stolen key got anything, and only what agent 3 may read."""
    # the intruders' secret files must exist before the run directory does
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "60"
    ) as run:
        intruders = start_intruders(tmp_path, run, seconds=40)
        reports = intruders_during(tmp_path, run, intruders)
    assert_strangers_got_nothing(reports)
    stolen = reports["agent.3"]
    assert stolen["peers"] >= 5 and stolen["sent"] > 0
    p = f"hobs/{run.name}"
    assert stolen["received"].get(f"{p}/agent/2/z/*/*", 0) > 0  # what agent 3 may read reaches it
    may_read = access.readable(run.name, 3, "agent.3", "subscribe")
    for key in stolen["received"]:
        assert any(access.includes(k, key) for k in may_read), (key, stolen["received"])
    assert stolen["kill_replies"] == 0
    assert recorded_vs_simulated(run.out) < 1e-9
    for member in ("plant/0", "topology/0", "recorder/0", "agent/1", "agent/2", "agent/3"):
        status = run.final_status(member)
        assert sum(status.rejected.values()) == 0, (member, status.rejected)
    recording = Recording(run.out)
    assert not [r for r in recording.membership if (r[2], r[3]) == ("agent", 9)]
    assert recording.faults == []


def test_every_key_the_swarm_uses_has_its_row_in_the_policy_table() -> None:
    from hobs.protocol.keys import Keys

    keys = Keys("s")
    used = [keys.y(2), keys.truth, keys.clock, keys.z(1, 2, 3), keys.z_of(3), keys.estimate(1)]
    used += [keys.estimates, keys.graph, keys.command, keys.alive("agent", 1)]
    used += [keys.status("plant", 0), keys.all_status, keys.all_alive, keys.fault, keys.network]
    used += [keys.launcher, keys.hold]
    rows = {
        p
        for served in (access.PUT, access.QUERYABLE, access.TOKEN)
        for p in access.patterns("s", served)
    }
    for key in used:
        assert [p for p in rows if access.includes(p, key)], key


class HalfOpen:
    """``n`` TCP connections to ``port`` on 127.0.0.1 that never start a handshake, dropped
    and opened again every ``every`` seconds for as long as it runs: an attacker holding
    its connections. Over TLS, every one that Zenoh drops holds the member's accept loop
    for 100 ms (Zenoh's own rule), so the member accepts no new link meanwhile; links
    already open are not affected. Every socket is closed on the way out."""

    def __init__(self, port: int, n: int = 150, every: float = 1.0) -> None:
        self.port, self.n, self.every = port, n, every
        self.sockets: list[socket.socket] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> HalfOpen:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)
        self._close()

    def _close(self) -> None:
        for s in self.sockets:
            s.close()
        self.sockets.clear()

    def _run(self) -> None:
        while True:
            self._close()
            for _ in range(self.n):
                if self._stop.is_set():
                    return
                try:  # the listener's backlog may be full: that connection is not needed
                    self.sockets.append(socket.create_connection(("127.0.0.1", self.port), 1.0))
                except OSError:
                    pass
            if self._stop.wait(self.every):
                return


@pytest.mark.untimed
def test_half_open_connections_on_a_members_port_keep_no_command_out(tmp_path) -> None:
    """150 connections that never start TLS, held on agent 1's port (dropped by Zenoh and
    opened again), kept ``hobs get 1`` and ``hobs ls`` from reaching agent 1 for as long as
    they lasted: its accept loop was held. A command now listens too, and agent 1 links to
    it from its side. What is asserted is that they answer, not how fast (that is
    ``bench/bench_dos.py --part accept``)."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        members = run.entry()["members"]
        port = int(members["agent/1"].rsplit(":", 1)[1])
        observer = str(run.out / "creds" / "observer")
        with HalfOpen(port) as flood:
            while not flood.sockets:
                threading.Event().wait(0.1)
            threading.Event().wait(2.0)  # dropped and opened again at least once
            got = run.hobs("get", "1", "--json", "--timeout", "30", timeout=120)
            listed = run.hobs(
                "ls",
                "--swarm",
                run.name,
                "--connect",
                members["plant/0"],
                "--identity",
                observer,
                "--json",
                "--timeout",
                "30",
                timeout=120,
            )
    assert got.returncode == 0, got.stderr
    assert json.loads(got.stdout)["id"] == 1
    assert listed.returncode == 0, listed.stderr
    assert {(r["role"], r["id"]) for r in json.loads(listed.stdout)} >= {("agent", 1)}
