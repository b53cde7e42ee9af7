"""A swarm across hosts: network namespaces on this machine as the hosts (needs root)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hobs.deploy import netns
from hobs.deploy.deployment import load
from hobs.errors import ConfigError
from tests.conftest import EXAMPLES, UNTIMED_NICE
from tests.swarm import swarm_up
from tests.test_security import (
    STRANGERS,
    assert_strangers_got_nothing,
    intruders_during,
    start_intruders,
)
from tests.test_swarm import recorded_vs_simulated

needs_namespaces = pytest.mark.skipif(netns.available() is not None, reason=str(netns.available()))


def in_namespace(pid: int, netns: str) -> bool:
    """Whether process ``pid`` runs in the named namespace (its network namespace is the one
    ``/run/netns/<netns>`` holds; no scan of every namespace, which other tests' labs may
    be changing meanwhile)."""
    return os.stat(f"/proc/{pid}/ns/net").st_ino == os.stat(f"/run/netns/{netns}").st_ino


PAPER = {
    "plant": {"plant": True, "topology": True},
    "rec": {"recorder": True},
    "a1": {"agents": [1]},
    "a2": {"agents": [2]},
    "a3": {"agents": [3]},
}


@needs_namespaces
@pytest.mark.parametrize("mode", [pytest.param("lockstep", marks=pytest.mark.exact), "realtime"])
def test_the_paper_with_every_member_in_its_own_namespace_and_a_rogue_one(tmp_path, mode) -> None:
    """The plant (with the topology controller), the recorder and each agent on a host of
    their own, one bridge between them, over TLS: lockstep equals the simulator (and every
    member is seen running in its namespace: 60 s of lockstep leave the time to look),
    realtime converges below 1e-9. A sixth namespace on the same bridge, without the
    swarm's keys (no credentials, another CA's), gets no peer and no message."""
    with netns.Lab() as lab:
        lab.bridge([*PAPER, "rogue"])
        deploy = lab.deploy_file(tmp_path / "deploy.toml", PAPER)
        args = ["--deploy", str(deploy), "--mode", mode]
        args += ["--duration", "60"] if mode == "lockstep" else ["--speed", "4", "--duration", "20"]
        with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
            run.wait_ready()
            rogue = tuple(lab.run_in("rogue"))
            intruders = start_intruders(
                tmp_path, run, seconds=3, who=STRANGERS, prefix=rogue, entry=run.entry()
            )
            if mode == "lockstep":
                pids = run.pids()
                hosts = {"plant/0": "plant", "topology/0": "plant", "recorder/0": "rec"}
                hosts |= {f"agent/{i}": f"a{i}" for i in (1, 2, 3)}
                placed = {n: in_namespace(pids[n], f"{lab.tag}-{h}") for n, h in hosts.items()}
                assert all(placed.values()), placed
            reports = intruders_during(tmp_path, run, intruders)
    assert_strangers_got_nothing(reports)
    summary = json.loads((run.out / "summary.json").read_text())
    if mode == "lockstep":
        assert recorded_vs_simulated(run.out) < 1e-9
    else:
        assert summary["final_relative_error"] < 1e-9, summary["final_relative_error"]
    assert netns.leftovers(lab.tag) == []


def test_a_deployment_file_with_a_member_twice_or_missing_is_one_line(tmp_path) -> None:
    path = tmp_path / "d.toml"
    cases = {
        'hosts = [{name = "a", address = "10.0.0.1", agents = [1, 2, 3], plant = true, '
        'topology = true, recorder = true}, {name = "b", address = "10.0.0.2", agents = [2]}]': "hosts[2].agents: agent 2 already runs on hosts[1]",
        'hosts = [{name = "a", address = "10.0.0.1", agents = [1, 2], plant = true, '
        "topology = true}]": "hosts: no host runs recorder/0, agent/3",
        'hosts = [{name = "a", address = "10.0.0.1", agents = [4]}]': "hosts[1].agents: 4 is not an agent (agents are 1..3)",
        'hosts = [{name = "a", address = "10.0.0.1", start = "netns"}]': "hosts[1]: start = 'netns' needs netns = NAME (the namespace)",
        'hosts = [{name = "a", address = "10.0.0.1", agent = [1]}]': "hosts[1].agent: unknown field (check its spelling against the README's config format)",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load(path, 3)
        assert str(exc.value) == message


def test_a_deployment_whose_launcher_is_not_here_is_one_line_and_makes_nothing(
    tmp_path, monkeypatch, capsys
) -> None:
    """``--deploy`` with the namespace lab not running: the launcher's address is named,
    with the way to make it (it said "--out: cannot write the run directory ...: Cannot
    assign requested address" and left a run directory with credentials behind)."""
    from hobs.cli import main

    deploy = tmp_path / "deploy.toml"
    deploy.write_text(
        'launcher = "192.0.2.254"\n'  # TEST-NET-1: never an address of this machine
        '[[hosts]]\nname = "a"\naddress = "192.0.2.1"\nstart = "netns"\nnetns = "hobs-t-a"\n'
        "agents = [1, 2, 3]\nplant = true\ntopology = true\nrecorder = true\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))
    config = str(EXAMPLES / "paper.toml")
    assert main(["swarm", "up", config, "--deploy", str(deploy), "--no-figures"]) == 2
    assert capsys.readouterr().err == (
        f"hobs: error: --deploy {deploy}: launcher: 192.0.2.254 is not an address of this "
        f"machine: is the lab running? hobs lab {deploy}\n"
    )
    assert not (tmp_path / "runs").exists()


def two_subnets(lab: netns.Lab, tmp_path) -> Path:
    """The plant's host (plant, topology controller, recorder) and agent 1 on one subnet,
    agents 2 and 3 on another, a router host with a leg on each: its deployment file."""
    left = {"plant": {"plant": True, "topology": True, "recorder": True}, "a1": {"agents": [1]}}
    right = {"a2": {"agents": [2]}, "a3": {"agents": [3]}}
    lab.two_subnets(list(left), list(right))
    placement = {**left, **right, "router": {"router": True, "also": [lab.right_of_router]}}
    return lab.deploy_file(tmp_path / "deploy.toml", placement)


@needs_namespaces
@pytest.mark.exact
def test_two_subnets_joined_only_by_a_router(tmp_path) -> None:
    """The plant, the recorder, the topology controller and agent 1 on one subnet, agents
    2 and 3 on another; no IP route between them, and the launcher on the first: only
    ``hobs router`` on a host with a leg on each joins them (agent 1's and 2's z cross
    it, and so do agent 2's and 3's samples). Over TLS, lockstep equals the simulator.
    (Realtime across the router: the router restart test below.)"""
    with netns.Lab() as lab:
        deploy = two_subnets(lab, tmp_path)
        args = ["--deploy", str(deploy), "--mode", "lockstep"]
        with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
            run.wait_ready(timeout=60)
            router = in_namespace(run.pids()["router/0"], f"{lab.tag}-router")
            assert run.wait(timeout=90) == 0, "".join(run.stderr)
    assert router
    assert recorded_vs_simulated(run.out) < 1e-9


@needs_namespaces
def test_a_member_hears_the_others_while_its_links_to_cut_hosts_close() -> None:
    """A peer on hobs's session config, linked to a talker and to two sinks it sends 64 kB
    to every 10 ms, both sinks' hosts cut at once: Zenoh closes each dead link with 10 s of
    ``SO_LINGER``, blocking a receiving thread for each (with Zenoh's two, the peer heard
    nobody from the lease's end for 9.9 s). It still hears the talker all along: in turns
    300 to 900 of a 10 ms ticker of its own after the cut (3 s to 9 s on a quiet machine, later on
    a loaded one, which slows the hearer too), the talker's messages reach it."""
    from tests.conftest import ROOT

    with netns.Lab() as lab:
        hosts = lab.bridge(["hearer", "talker", "s1", "s2"])
        listen = {name: f"tcp/{h.address}:7447" for name, h in hosts.items()}
        procs: list[subprocess.Popen[str]] = []

        def start(name: str, role: str, connect: str, seconds: float) -> subprocess.Popen[str]:
            argv = [sys.executable, "-m", "tests.linger_peer", role, listen[name], connect]
            procs.append(
                subprocess.Popen(
                    [*lab.run_in(name), *argv, str(seconds)],
                    cwd=ROOT,
                    stdout=subprocess.PIPE,
                    text=True,
                )
            )
            return procs[-1]

        try:
            hearer = start("hearer", "hearer", "-", 12.0)
            for name, role in (("talker", "talker"), ("s1", "sink"), ("s2", "sink")):
                start(name, role, listen["hearer"], 90.0)
            assert hearer.stdout is not None
            assert hearer.stdout.readline() == "linked\n"
            lab.cut("s1")
            lab.cut("s2")
            cut = time.time()
            out, _ = hearer.communicate(timeout=60)
        finally:
            for p in procs:
                p.kill()
                p.wait()
    seen = json.loads(out)
    at_cut = next(n for n, wall in enumerate(seen["turns"]) if wall >= cut)
    heard = [n - at_cut for n in seen["heard"] if n >= at_cut]
    ends = [0, *heard, len(seen["turns"]) - at_cut]
    silence, since = max((b - a, a) for a, b in itertools.pairwise(ends))
    assert any(300 <= n <= 900 for n in heard), (
        f"heard nothing in turns 300 to 900 after the cut: silent {silence} turns from {since}"
    )


@needs_namespaces
def test_a_host_cut_off_is_dead_within_the_lease_and_rejoins_when_its_link_is_back(tmp_path):
    """resilient4 over five namespace hosts (the plant's, and one per agent), realtime at
    speed 4: agent 2's link is cut when the run reaches t = 8 s and restored at t = 15 s
    (the run's own clock, the recorded truth). Agent 2 is seen gone after the cut, within
    the lease if the recorder that saw it never paused, and back after the link is; the
    others, once they have seen it go, stay below 1e-6 relative (from t = 11 s: the
    simulator is only at 4.6e-7 at t = 10 s), and at the end everyone is, agent 2 too;
    unless the run did not keep up (its misses, the cut arcs aside, above the summary's
    1%), which the summary then says and where what is recorded must still be finite."""

    from hobs.node.runtime import FREEZE_NOTICE
    from hobs.node.session import LEASE_MS
    from hobs.recorder.store import Recording
    from hobs.report.warnings import MISSES_FRACTION
    from tests.swarm import assert_misses_said, statuses_of, wait_simulated, worst_miss
    from tests.test_resilience import relative

    placement = {"plant": {"plant": True, "topology": True, "recorder": True}}
    placement |= {f"a{i}": {"agents": [i]} for i in (1, 2, 3, 4)}
    with netns.Lab() as lab:
        lab.bridge(list(placement))
        deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
        args = ("--deploy", str(deploy), "--speed", "4")
        with swarm_up(EXAMPLES / "resilient4.toml", tmp_path, *args) as run:
            run.wait_ready()
            cut_t = wait_simulated(run, 8.0, within=60)
            lab.cut("a2")
            cut = time.time()
            restored_t = wait_simulated(run, 15.0, within=60)
            lab.restore("a2")
            restored = time.time()
            assert run.wait(timeout=60) == 0, "".join(run.stderr)
    changes = [
        (w, t, alive)
        for w, t, role, ident, alive in Recording(run.out).membership
        if (role, ident) == ("agent", 2)
    ]
    gone = [(w, t) for w, t, alive in changes if not alive and cut <= w < restored]
    back = [w for w, _t, alive in changes if alive and w >= restored]
    assert gone and back, (changes, cut, restored)
    if not sum(s.pauses for s in statuses_of(run.out, "recorder", 0)):
        assert gone[0][0] - cut < LEASE_MS / 1000 + FREEZE_NOTICE, (changes, cut)
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)
    t, rel = relative(run.out)
    survivors = rel[:, [0, 2, 3]]
    during = (t > max(11.0, gone[0][1] or cut_t)) & (t < restored_t)
    assert during.any(), (t, gone, restored_t)
    if worst_miss(run, cut=(2,), skip=(2,)) <= MISSES_FRACTION:
        assert np.all(survivors[during] < 1e-6), rel[during]
    else:
        assert np.all(np.isfinite(survivors[during])), rel[during]
    if worst_miss(run, cut=(2,)) <= MISSES_FRACTION:
        assert np.all(rel[-1] < 1e-6), rel[-1]
    else:
        assert np.all(np.isfinite(rel[-1])), rel[-1]


@needs_namespaces
def test_a_scripted_cut_of_a_host_is_recorded_and_its_agent_comes_back(tmp_path) -> None:
    """resilient4 over five namespace hosts, realtime at speed 2, ``[[faults]]`` cutting
    agent 2's host's link from t = 6 s to t = 10 s (``cut_host``): the launcher pulls the
    cable and puts it back, both are in the recording's faults naming the host and the
    agent on it, agent 2 is seen gone and back, and at the end every agent is below 1e-6
    relative if the run kept up (its misses, the cut arcs aside, at most the summary's 1%:
    what the summary then says), and finite otherwise."""
    from hobs.recorder.store import Recording
    from hobs.report.warnings import MISSES_FRACTION
    from tests.swarm import worst_miss
    from tests.test_resilience import relative

    placement = {"plant": {"plant": True, "topology": True, "recorder": True}}
    placement |= {f"a{i}": {"agents": [i]} for i in (1, 2, 3, 4)}
    cut = '\n[[faults]]\nat = 6.0\ncut_host = "a2"\nuntil = 10.0\n'
    config = tmp_path / "cut.toml"
    config.write_text((EXAMPLES / "resilient4.toml").read_text() + cut)
    with netns.Lab() as lab:
        lab.bridge(list(placement))
        deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
        args = ["--deploy", str(deploy), "--speed", "2", "--duration", "24"]
        with swarm_up(config, tmp_path, *args) as run:
            run.wait_ready(timeout=60)
            assert run.wait(timeout=150) == 0, "".join(run.stderr)
    recording = Recording(run.out)
    acted = [(k, detail) for _w, _t, k, detail in recording.faults if k in ("cut", "restore")]
    assert [kind for kind, _ in acted] == ["cut", "restore"], recording.faults
    assert all("host/a2" in detail and "agent/2" in detail for _, detail in acted), acted
    seen = [up for _w, _t, role, i, up in recording.membership if (role, i) == ("agent", 2)]
    assert seen[:3] == [1, 0, 1], seen  # up, cut off, back (and gone at the end)
    _t, rel = relative(run.out)
    if worst_miss(run, cut=(2,)) <= MISSES_FRACTION:
        assert np.all(rel[-1] < 1e-6), rel[-1]
    else:
        assert np.all(np.isfinite(rel[-1])), rel[-1]


@needs_namespaces
@pytest.mark.exact
def test_lockstep_a_cut_host_s_agent_comes_back_as_a_newcomer_the_same_in_every_run(
    tmp_path,
) -> None:
    """resilient4 over five namespace hosts in lockstep, agent 2's host cut from t = 6 s to
    t = 9 s: the others go on without it once they see it dead; at the restore, the old
    process (which the others dropped, and which would wait for samples long gone) is ended
    and a new one started as a newcomer, the stream held for it. The run ends (before, it
    stalled at t = 13 s), it is recorded as one cut and one restore, agent 2 is seen up,
    gone and back, every agent ends below 1e-9 relative, and a second run records the same
    estimates bit for bit."""
    from hobs.recorder.store import Recording
    from tests.test_resilience import relative

    placement = {"plant": {"plant": True, "topology": True, "recorder": True}}
    placement |= {f"a{i}": {"agents": [i]} for i in (1, 2, 3, 4)}
    cut = '\n[[faults]]\nat = 6.0\ncut_host = "a2"\nuntil = 9.0\n'
    config = tmp_path / "cut.toml"
    config.write_text((EXAMPLES / "resilient4.toml").read_text() + cut)
    outs = []
    with netns.Lab() as lab:
        lab.bridge(list(placement))
        deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
        for n in (1, 2):
            args = ["--deploy", str(deploy), "--mode", "lockstep", "--duration", "24"]
            with swarm_up(config, tmp_path / f"r{n}", *args) as run:
                assert run.wait(timeout=150) == 0, "".join(run.stderr)
            outs.append(run.out)
    recording = Recording(outs[0])
    acted = [(k, detail) for _w, _t, k, detail in recording.faults if k in ("cut", "restore")]
    assert [kind for kind, _ in acted] == ["cut", "restore"], recording.faults
    assert "agent/2 started again as a newcomer" in acted[1][1], acted
    seen = [up for _w, _t, role, i, up in recording.membership if (role, i) == ("agent", 2)]
    assert seen[:3] == [1, 0, 1], seen
    _t, rel = relative(outs[0])
    assert np.all(rel[-1] < 1e-9), rel[-1]
    first, second = ({(e, a): x for e, a, _t, x in Recording(o).estimates} for o in outs)
    assert first.keys() == second.keys()
    assert [key for key in first if first[key] != second[key]] == []


@needs_namespaces
def test_a_router_killed_and_restarted_joins_the_two_subnets_again(tmp_path) -> None:
    """Two subnets as above, realtime at speed 2: the right subnet's router is SIGKILLed at t = 4 s
    and started again at t = 7 s. Agents 2 and 3 (behind it) are seen gone, come back
    after the restart (Zenoh's peers redial their configured router; the restarted router
    dials the other one), and every agent converges below 1e-6 if the run kept up (finite
    if not, as its summary then says)."""
    from hobs.recorder.store import Recording
    from hobs.report.warnings import MISSES_FRACTION
    from tests.swarm import worst_miss
    from tests.test_resilience import relative

    with netns.Lab() as lab:
        deploy = two_subnets(lab, tmp_path)
        args = ["--deploy", str(deploy), "--speed", "2", "--duration", "16", "--insecure"]
        args += ["--kill", "router/1@4", "--restart", "router/1@7"]
        with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
            run.wait_ready(timeout=60)
            assert run.wait(timeout=60) == 0, "".join(run.stderr)
    recording = Recording(run.out)
    acted = {action: wall for wall, _t, action, *_ in recording.faults}
    for agent in (2, 3):
        seen = [
            (w, up) for w, _t, role, i, up in recording.membership if (role, i) == ("agent", agent)
        ]
        assert [up for _w, up in seen] == [1, 0, 1, 0], (agent, seen)
        # gone after the kill, back after the restart (how soon is the load's: 4.1 s once)
        assert seen[1][0] >= acted["kill"] and seen[2][0] >= acted["restart"], (seen, acted)
    _t, rel = relative(run.out)
    if worst_miss(run, cut=(2, 3)) <= MISSES_FRACTION:  # the run kept up: converged
        assert np.all(rel[-1] < 1e-6), rel[-1]
    else:
        assert np.all(np.isfinite(rel[-1])), rel[-1]


needs_sshd = pytest.mark.skipif(
    not os.path.exists("/usr/sbin/sshd"), reason="sshd is not installed (openssh-server)"
)


def ssh_lab(lab: netns.Lab, tmp_path) -> dict:
    """The plant, the topology controller and agent 1 on host ``near`` (a namespace);
    agents 2 and 3 and the recorder on host ``far``, reached over ssh (an OpenSSH server
    in its namespace, keys made here, hobs's run directory there in ``tmp_path/far``)."""
    lab.bridge(["near", "far"])
    options = lab.sshd("far", tmp_path / "ssh")
    far = {
        "start": "ssh",
        "ssh": lab.hosts["far"].address,
        "ssh_options": options,
        "hobs": f"{sys.executable} -m hobs",
        "workdir": str(tmp_path / "far"),
        "agents": [2, 3],
        "recorder": True,
    }
    return {"near": {"plant": True, "topology": True, "agents": [1]}, "far": far}


@needs_namespaces
@needs_sshd
@pytest.mark.exact
def test_members_started_over_ssh_run_there_and_their_recording_comes_back(tmp_path) -> None:
    """Agents 2 and 3 and the recorder started through sshd on host ``far``: each runs in
    far's namespace, from its own run directory there (with only its own identity), and
    the recording it wrote there comes back: lockstep equals the simulator to 1e-9."""
    with netns.Lab() as lab:
        placement = ssh_lab(lab, tmp_path)
        deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
        args = ("--deploy", str(deploy), "--mode", "lockstep")
        with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
            run.wait_ready()
            there = tmp_path / "far" / run.name / "far"
            for member in ("agent-2", "agent-3", "recorder-0"):
                pid = int((there / "logs" / f"{member}.pid").read_text())
                assert in_namespace(pid, f"{lab.tag}-far"), member
            assert sorted(p.name for p in (there / "creds").iterdir()) == [
                "agent.2",
                "agent.3",
                "recorder.0",
            ]
            assert run.wait(timeout=90) == 0, "".join(run.stderr)
    assert (run.out / "recording.db").exists()
    assert recorded_vs_simulated(run.out) < 1e-9
    assert "agent 2 finished 30 events" in run.log("agent/2")  # its log is here


@needs_namespaces
@needs_sshd
def test_ctrl_c_on_the_launcher_stops_the_members_it_started_over_ssh(tmp_path) -> None:
    """Ctrl-C (SIGINT) on the launcher of a realtime run: the members on the ssh host are
    gone within 2 s there too, and what the recorder wrote there up to then comes back."""
    import signal

    from hobs.recorder.store import Recording
    from tests.swarm import wait_gone

    with netns.Lab() as lab:
        placement = ssh_lab(lab, tmp_path)
        deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
        args = ("--deploy", str(deploy), "--mode", "realtime", "--speed", "4")
        with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
            run.wait_ready()
            there = tmp_path / "far" / run.name / "far" / "logs"
            pids = {
                m: int((there / f"{m}.pid").read_text())
                for m in ("agent-2", "agent-3", "recorder-0")
            }
            time.sleep(1.5)
            run.process.send_signal(signal.SIGINT)
            assert wait_gone(pids, within=2.0) == []
            assert run.wait(timeout=10) == 130
    recording = Recording(run.out)
    assert len(recording.estimates) > 0 and len(recording.truth_t) > 0


@needs_namespaces
@pytest.mark.exact
def test_hobs_lab_makes_the_examples_hosts_and_the_swarm_runs_over_them(tmp_path) -> None:
    """The README's demo: ``hobs lab examples/deploy-netns.toml`` makes its three
    namespaces; ``swarm up --deploy`` over them equals the simulator; Ctrl-C on the lab
    removes every namespace it made."""
    import signal

    deploy = EXAMPLES / "deploy-netns.toml"
    lab = subprocess.Popen(
        [sys.executable, "-m", "hobs", "lab", str(deploy)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        while not (lines and lines[-1].startswith("ready")):
            line = lab.stdout.readline()
            assert line, lab.stderr.read()
            lines.append(line)
        assert lines[0].split() == ["sensors", "namespace", "hobs-sensors", "address", "10.77.0.1"]
        with swarm_up(
            EXAMPLES / "paper.toml", tmp_path, "--deploy", str(deploy), "--mode", "lockstep"
        ) as run:
            run.wait_ready()
            assert in_namespace(run.pids()["agent/3"], "hobs-robot2")
            assert run.wait(timeout=60) == 0, "".join(run.stderr)
        assert recorded_vs_simulated(run.out) < 1e-9
        lab.send_signal(signal.SIGINT)
        assert lab.wait(timeout=10) == 0
        assert lab.stdout.read() == "removed\n"
    finally:
        if lab.poll() is None:
            lab.kill()
            lab.wait()
            for name in ("hobs-sensors", "hobs-robot1", "hobs-robot2"):
                subprocess.run(["ip", "netns", "del", name], capture_output=True)
    ours = ("hobs-sensors", "hobs-robot1", "hobs-robot2")  # another lab may be up meanwhile
    assert not [n for n in netns.leftovers("hobs-") if n in ours]


def up_with(deploy, tmp_path) -> subprocess.CompletedProcess:
    """``hobs swarm up examples/paper.toml --deploy DEPLOY`` that is expected to fail."""
    command = ["nice", "-n", str(UNTIMED_NICE), sys.executable, "-m", "hobs", "swarm", "up"]
    command += [str(EXAMPLES / "paper.toml")]
    command += ["--deploy", str(deploy), "--out", str(tmp_path / "run"), "--quiet"]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


@needs_namespaces
@needs_sshd
@pytest.mark.untimed
def test_an_ssh_host_without_hobs_or_with_another_version_is_one_line(tmp_path) -> None:
    """Found before any member starts: the command that should run hobs there does not
    exist, or it is another version of hobs."""
    with netns.Lab() as lab:
        placement = ssh_lab(lab, tmp_path)
        far = placement["far"]
        cases = {
            "/opt/nowhere/hobs": "hobs = /opt/nowhere/hobs: no such command there",
            "/bin/echo hobs 0.0.1": "--version says 'hobs 0.0.1 --version', but this is hobs",
        }
        for command, message in cases.items():
            placement["far"] = {**far, "hobs": command}
            deploy = lab.deploy_file(tmp_path / "deploy.toml", placement)
            done = up_with(deploy, tmp_path)
            assert done.returncode == 2 and message in done.stderr, done.stderr
            assert done.stderr.count("\n") == 1, done.stderr


@pytest.mark.untimed
def test_an_ssh_host_that_cannot_be_reached_is_one_line_and_starts_nothing(tmp_path) -> None:
    """No ssh server where the file says: ``swarm up`` says which host and why, exit 2,
    before any member starts."""

    deploy = tmp_path / "deploy.toml"
    deploy.write_text(
        'launcher = "127.0.0.1"\n'
        '[[hosts]]\nname = "base"\naddress = "127.0.0.1"\nplant = true\ntopology = true\n'
        "recorder = true\n"
        '[[hosts]]\nname = "robot"\naddress = "127.0.0.1"\nstart = "ssh"\n'
        'ssh = "nobody@127.0.0.1"\nssh_options = ["-p", "9"]\nagents = [1, 2, 3]\n'
    )
    done = up_with(deploy, tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(
        "hobs: error: nobody@127.0.0.1: copying the run's files there failed: "
    )
    assert "Connection refused" in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert not list((tmp_path / "run" / "logs").glob("*.log"))
