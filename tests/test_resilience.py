"""Resilience: agents die, freeze and come back; the plant, the controller and the recorder
die; bad traffic floods the agents; the swarm survives and converges."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from hobs.cli import main
from hobs.node.runtime import FREEZE_NOTICE
from hobs.node.session import LEASE_MS
from hobs.recorder.store import Recording
from hobs.report.runs import from_recording, load_run_design
from hobs.report.warnings import MISSES_FRACTION
from hobs.sim.simulator import simulate
from tests.conftest import EXAMPLES
from tests.swarm import assert_misses_said, faults_done, statuses_of, swarm_up, worst_miss
from tests.test_swarm import recorded_vs_simulated

pytestmark = pytest.mark.timeout(120)


def relative(run) -> tuple[np.ndarray, np.ndarray]:
    """Event times and each agent's relative error (E, m); NaN where an agent did not report."""
    design = load_run_design(run)
    traj = from_recording(design, Recording(run))
    err = np.linalg.norm(traj.event_xhat - traj.event_x[:, None, :], axis=2)
    return traj.event_t, err / np.linalg.norm(traj.event_x, axis=1)[:, None]


def write_config(tmp_path, base: str, extra: str, duration: float):
    text = (EXAMPLES / f"{base}.toml").read_text()
    text = text.replace("duration = 30.0", f"duration = {duration}")
    path = tmp_path / f"{base}-faults.toml"
    path.write_text(text + "\n" + extra)
    return path


KILLS = [(1, 10.0, 16.0), (2, 24.0, 30.0), (3, 38.0, 44.0), (4, 52.0, 58.0)]
"""Each agent in turn: dead for 6 s, then 8 s for everyone to converge again after it rejoins
(a restarted agent starts from its initial estimates, and its fresh local observer error
reaches the others through the parameter estimator until it has decayed)."""


def kill_faults(kills: list[tuple[int, float, float]]) -> str:
    """``[[faults]]`` tables that kill agent i at ``at`` and start it again at ``back``."""
    return "".join(
        f"[[faults]]\nat = {at}\nkill = {i}\n\n[[faults]]\nat = {back}\nrestart = {i}\n\n"
        for i, at, back in kills
    )


def assert_survivors_and_rejoined(run, kills: list[tuple[int, float, float]]) -> None:
    """While agent i is dead (from ``at`` to ``back``) the others are below 1e-6 relative just
    before it returns; at the end everyone, the restarted ones too, is below 1e-6."""
    t, rel = relative(run)
    for agent, _at, back in kills:
        before = np.flatnonzero(t < back)[-1]
        others = [a for a in range(rel.shape[1]) if a != agent - 1]
        assert np.all(rel[before, others] < 1e-6), (agent, t[before], rel[before])
    assert np.all(rel[-1] < 1e-6), rel[-1]


def assert_came_back(run, kills: list[tuple[int, float, float]]) -> None:
    """What a run that did not keep up still shows: each agent killed at ``at`` and started
    again at ``back`` is seen alive again after ``back`` and has estimates recorded after
    it, and what is recorded is finite."""
    rec = Recording(run)
    for agent, _at, back in kills:
        assert any(
            role == "agent" and i == agent and up and t is not None and t >= back
            for _w, t, role, i, up in rec.membership
        ), (agent, rec.membership)
        assert any(a == agent and j * 1.0 > back for j, a, _, _ in rec.estimates), agent
    _t, rel = relative(run)
    assert np.all(np.isfinite(rel[~np.isnan(rel)]))


REALTIME_KILLS = [(2, 8.0, 12.0), (3, 20.0, 26.0)]
"""Agent 2 is back at 12 s, so that it has converged (13 s at rate 2) when agent 3's
return is checked at 25 s even if its restart comes late: back at 14 s, it was once at
1.2e-6 there in CI under load."""


def test_realtime_survives_two_agents_killed_and_restarted_in_turn(tmp_path) -> None:
    """Realtime, real processes: two agents killed in turn and started again (every agent
    in turn, in lockstep, is ``test_memory_swarm``'s). A run that kept up (what the killed
    agents' arcs cost aside) converges as ``assert_survivors_and_rejoined`` says; one that
    did not says so, and its killed agents still came back and estimated again."""
    # 42 s: agent 3, restarted at t = 26, listens for 11 events; under CI load it joined at
    # t = 28.4 (event 29) and ended at 1.01e-6 in a 38 s run
    config = write_config(tmp_path, "resilient4", kill_faults(REALTIME_KILLS), 42.0)
    with swarm_up(config, tmp_path, "--speed", "4") as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert {"kill agent/2", "restart agent/2", "kill agent/3", "restart agent/3"} <= set(
        faults_done(summary)
    )
    assert_misses_said(run, summary)
    if worst_miss(run, cut=(2, 3)) <= MISSES_FRACTION:
        assert_survivors_and_rejoined(run.out, REALTIME_KILLS)
    else:
        assert_came_back(run.out, REALTIME_KILLS)


def test_a_frozen_agent_is_dropped_within_a_second_and_rejoins(tmp_path) -> None:
    with swarm_up(
        EXAMPLES / "resilient4.toml",
        tmp_path,
        "--duration",
        "40",  # under load the restarted agent took 1.1 s of wall time (3.3 s here) to join,
        # and once (load 13) more than the 3 s of wall time a 22 s run left it
        "--speed",
        "3",
        "--stop",
        "2@9",
        "--cont",
        "2@13",  # 1.33 s of wall time: past the lease
    ) as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    rec = Recording(run.out)
    stopped = next(wall for wall, _, kind, _ in rec.faults if kind == "stop")
    dropped = next(
        wall
        for wall, _, role, ident, alive in rec.membership
        if role == "agent" and ident == 2 and not alive and wall > stopped
    )
    # the lease (1 s, keep-alive every 250 ms) noticed it, not the socket: not before half
    # of it; and within it and the time a process may lag without counting as paused, if
    # the recorder, which saw it go, never paused
    lease = LEASE_MS / 1000
    assert dropped - stopped > lease / 2, (stopped, dropped)
    if not sum(s.pauses for s in statuses_of(run.out, "recorder", 0)):
        assert dropped - stopped < lease + FREEZE_NOTICE, (stopped, dropped)
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)
    t, rel = relative(run.out)
    if worst_miss(run, cut=(2,), skip=(2,)) <= MISSES_FRACTION:  # agent 2's absence aside
        assert np.all(rel[(t >= 11) & (t <= 13)][:, [0, 2, 3]] < 1e-6)  # the others go on
        assert np.all(rel[-1] < 1e-6)  # and after SIGCONT agent 2 converges again too
    else:
        assert_came_back(run.out, [(2, 9.0, 13.0)])


def test_plant_topology_and_recorder_can_die(tmp_path) -> None:
    faults = """
[[faults]]
at = 4.0
kill_plant = true
[[faults]]
at = 7.0
restart_plant = true
[[faults]]
at = 9.0
kill_topology = true
[[faults]]
at = 11.0
kill_recorder = true
[[faults]]
at = 13.0
restart_recorder = true
"""
    config = write_config(tmp_path, "resilient4", faults, 24.0)
    # speed 2: at 4 the agents, starved under load, were cut off and came back after the end
    with swarm_up(config, tmp_path, "--speed", "2") as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    # nobody crashed or stalled: an agent finished the run, or was starved past the lease,
    # cut off and started again, which the summary says
    cut_off = {i for i in (1, 2, 3, 4) if len(statuses_of(run.out, "agent", i)) > 1}
    for i in cut_off:
        assert any(
            f"start agent/{i} again: it was cut off" in f for f in summary["faults_injected"]
        )
    for i in {1, 2, 3, 4} - cut_off:
        last = statuses_of(run.out, "agent", i)[-1]
        assert last.finished and last.event == 24, (i, last.event)
    rec = Recording(run.out)
    # the restarted plant resumed where the true system is, not from x0: the truth it
    # streamed after its restart is the simulator's there
    design = load_run_design(run.out)
    sim = simulate(design)
    at = dict(zip(np.round(sim.t / design.h).astype(int).tolist(), sim.x, strict=True))
    scale = np.max(np.abs(sim.x))
    after = [(k, x) for k, x in zip(rec.truth_k, rec.truth_x.reshape(-1, design.n), strict=True)
             if k * design.h > 8.0 and int(k) in at]  # fmt: skip
    assert after and max(np.max(np.abs(x - at[int(k)])) for k, x in after) < 1e-9 * scale
    recorded = {(j, agent) for j, agent, _, _ in rec.estimates}
    # Every estimate before the recorder's kill at t = 11 is recorded, and every one after the
    # restarted recorder was up (under CI load its restart took up to 2.3 s wall, 9 s simulated).
    back = [w for w, _, role, _, alive in rec.membership if role == "recorder" and alive][1]
    with contextlib.closing(sqlite3.connect(rec.path)) as db:
        first = db.execute("SELECT min(j) FROM estimates WHERE wall > ?", (back,)).fetchone()[0]
    assert first is not None and first < 24, f"the restarted recorder recorded from event {first}"
    # the event whose estimates were on their way while the restarted recorder's subscription
    # reached the agents may be partly missing (in CI: agent 1's of event 14, first = 14)
    assert {
        (j, a) for j in (*range(1, 11), *range(first + 1, 25)) for a in {1, 2, 3, 4} - cut_off
    } <= recorded
    assert {kind for _, _, kind, _ in rec.faults} >= {"kill", "restart"}
    assert len([f for f in summary["faults_injected"] if "it was cut off" not in f]) == 5
    assert_misses_said(run, summary)
    _t, rel = relative(run.out)
    if worst_miss(run, samples=False) <= MISSES_FRACTION:  # the plant's absence took samples
        assert np.all(rel[-1] < 1e-6)  # the plant came back and the agents caught up
    else:
        assert np.all(np.isfinite(rel[-1]))


@pytest.mark.exact
def test_lockstep_waits_out_a_dead_plant(tmp_path) -> None:
    faults = (
        "[[faults]]\nat = 6.0\nkill_plant = true\n\n[[faults]]\nat = 9.0\nrestart_plant = true\n"
    )
    config = write_config(tmp_path, "paper", faults, 20.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep") as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    assert "resumed the running swarm" in run.log("plant/0")
    # nothing was lost: the plant resumed where the agents were, so the run is exact
    assert recorded_vs_simulated(run.out) < 1e-9


@pytest.mark.exact
@pytest.mark.parametrize("fault", ["--kill", "--stop", "--restart"])
def test_a_fault_on_an_agent_that_has_finished_changes_nothing_and_stalls_nothing(
    tmp_path, fault: str
) -> None:
    """Lockstep, 3 s: every agent's last window opens at t = 2.5 s, so an agent is done
    before a fault at 2.5 s finds it, and has exited unless it still lingers for the
    others. The run ends as the fault-free one (the simulator's), and says what the fault
    did: a kill nothing more, a stop that the agent was left stopped, a restart that the
    new agent had nothing left to join; a kill or stop that found the agent gone, that it
    was not carried out. Before, the topology controller ignored a death after its last
    window, the launcher waited 5 s to see it and cut the run off as stalled (exit 1); a
    stopped agent, which cannot exit, made the run stalled too; the restarted one redid
    event 3 alone from w_i(0), its estimate replacing the first one in the recording
    (final error 1.72 instead of 0.0171, no warning); and a fault not carried out was not
    said at all."""
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "3", fault, "2@2.5"
    ) as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    done = faults_done(summary)
    said = [(w["kind"], w["message"]) for w in summary["warnings"]]
    action = fault[2:]
    left_stopped = (
        "agent/2 was still stopped by a fault when the stream ended (no cont came after the "
        "stop): stopped"
    )
    if done:
        assert done == [f"{action} agent/2"]
        assert said == ([("member_stopped", left_stopped)] if action == "stop" else [])
    else:
        assert action != "restart"  # a restart starts the agent whether or not it ran
        assert said == [
            (
                "fault_not_done",
                f"{action} agent/2 at t = 2.5 s was not carried out: agent/2 had done its "
                "work and exited",
            )
        ]
    assert recorded_vs_simulated(run.out) < 1e-9


@pytest.mark.exact
@pytest.mark.parametrize("at", ["1.2", "2.5"])
def test_a_recorder_restarted_in_lockstep_misses_nothing(tmp_path, at: str) -> None:
    """The plant holds its stream until the new recorder is there, as for a restarted
    agent. Before, it streamed on while the recorder was starting (a lockstep run goes as
    fast as the agents): at 2.5 s of 3 the rest of the truth was lost, the recording cut
    short and the launcher waited 5 s for a recorder that could not catch up."""
    with swarm_up(
        EXAMPLES / "paper.toml",
        tmp_path,
        "--mode",
        "lockstep",
        "--duration",
        "3",
        "--restart",
        f"recorder@{at}",
    ) as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    done = faults_done(summary)
    assert done == ["restart recorder/0"]
    assert summary["warnings"] == []
    assert summary["recorded"]["truth"] == 3001  # every sample, 0 .. 3000
    assert summary["recorded"]["faults"] == 1  # the restart itself, recorded by the new one
    assert recorded_vs_simulated(run.out) < 1e-9


def test_hobs_swarm_kill_and_restart_act_on_a_running_swarm(tmp_path) -> None:
    """``hobs swarm kill 3`` and ``restart 3`` on a running swarm: agent 3 is killed, started
    again, joins and converges. The run lasts until the restarted agent has estimated for
    ``REJOINED`` events (under load three commands took 10 s of simulated time, and then a
    40 s run had ended before it was back), then Ctrl-C ends it."""
    with swarm_up(
        EXAMPLES / "resilient4.toml", tmp_path, "--duration", "600", "--speed", "4"
    ) as run:
        run.wait_ready()
        killed = run.hobs("swarm", "kill", "3", "--swarm", run.name, timeout=60)
        assert killed.returncode == 0, killed.stderr
        assert killed.stdout.startswith("kill agent/3")
        bad = run.hobs("swarm", "kill", "9", "--swarm", run.name, timeout=60)
        assert bad.returncode == 2 and "9" in bad.stderr
        again = run.hobs("swarm", "restart", "3", "--json", "--swarm", run.name, timeout=60)
        assert again.returncode == 0, again.stderr
        answer = json.loads(again.stdout)
        assert answer == answer | {"ok": True, "action": "restart", "who": "agent/3"}
        assert answer["message"].startswith("restart agent/3")
        restarted = time.time()
        wait_for_estimates(run.out, 3, restarted, REJOINED, within=90)
        run.process.send_signal(signal.SIGINT)
        assert run.wait(timeout=30) == 130
    assert "joined_at_sample" in statuses_of(run.out, "agent", 3)[-1].counts  # it joined
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)
    _t, rel = relative(run.out)
    last = rel[~np.isnan(rel).any(axis=1)][-1]  # the last event whole before the Ctrl-C
    if worst_miss(run, cut=(3,)) <= MISSES_FRACTION:
        assert np.all(last < 1e-6), last
    else:
        assert np.all(np.isfinite(last)), last


REJOINED = 20
"""Events a restarted agent of ``resilient4.toml`` estimates before it is judged: it
listens for ``ln(1e9) / 2`` = 10.4 s, then converges with the others (at rate 2/s from
the 1e-9 its own observer reached, below 1e-6 in the events it listened)."""


def wait_for_estimates(run, agent: int, since: float, events: int, within: float) -> None:
    """Until the recording holds ``events`` estimates of ``agent`` made after the wall time
    ``since``; fails after ``within`` seconds."""
    deadline = time.monotonic() + within
    db = run / "recording.db"
    while time.monotonic() < deadline:
        try:
            with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
                (n,) = conn.execute(
                    "SELECT count(*) FROM estimates WHERE agent = ? AND wall > ?", (agent, since)
                ).fetchone()
        except sqlite3.Error:
            n = 0
        if n >= events:
            return
        time.sleep(0.2)
    raise AssertionError(f"agent {agent} estimated {n} events of {events} within {within} s")


@pytest.mark.timeout(400)
def test_a_plain_kill_9_is_handled_like_a_fault_and_hobs_agent_brings_it_back(tmp_path) -> None:
    """kill -9 from outside, then ``hobs agent CONFIG --id 1`` by hand: the new process takes
    the running swarm's mode, speed and duration, joins and converges."""
    with swarm_up(  # 40 s of wall time: under load the agent started by hand took 10 s to
        # join, and once (load 20) the kill came 20 s in, after the run's end at 40 s
        EXAMPLES / "resilient4.toml",
        tmp_path,
        "--duration",
        "80",
        "--speed",
        "2",
    ) as run:
        run.wait_ready()
        # until the plant streams (the recording has a whole event): then agent 1 has to
        # join a running swarm (polled through `hobs get`, each a second of CPU, it once
        # took the run's length)
        wait_for_estimates(run.out, 2, 0.0, 1, within=60)
        os.kill(run.entry()["pids"]["agent/1"], signal.SIGKILL)
        wait_for_departure(run.out, "agent", 1, within=30)
        command = ["agent", str(EXAMPLES / "resilient4.toml"), "--id", "1", "--swarm", run.name]
        by_hand = subprocess.Popen(
            [sys.executable, "-m", "hobs", *command],
            env=run.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            _, log = by_hand.communicate(timeout=150)
        finally:
            by_hand.kill()
        assert run.wait(timeout=100) == 0
    assert by_hand.returncode == 0, log
    assert "the running swarm's run lasts 80 s, not the config's 30 s" in log
    rec = Recording(run.out)
    back = [t for _w, t, role, i, up in rec.membership if (role, i, up) == ("agent", 1, 1)]
    assert len(back) == 2, rec.membership  # it joined the running swarm...
    ones = [j for j, agent, _, _ in rec.estimates if agent == 1]
    assert max(ones) == 80 and len(ones) > 80 - back[1] - 1  # ...and estimated to its end
    reasons = [g["reason"] for g in Recording(run.out).graph]
    assert "remove agent 1" in reasons and "add agent 1" in reasons
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)
    _t, rel = relative(run.out)
    if worst_miss(run, cut=(1,)) <= MISSES_FRACTION:
        assert np.all(rel[-1] < 1e-6), rel[-1]
    else:
        assert_came_back(run.out, [(1, 2.0, 4.0)])


def wait_for_departure(run, role: str, ident: int, within: float) -> None:
    """Until the recording has ``role/ident`` leaving; fails after ``within`` seconds."""
    deadline = time.monotonic() + within
    db = run / "recording.db"
    while time.monotonic() < deadline:
        with contextlib.suppress(sqlite3.Error):
            with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
                if conn.execute(
                    "SELECT 1 FROM membership WHERE role = ? AND id = ? AND alive = 0",
                    (role, ident),
                ).fetchone():
                    return
        time.sleep(0.1)
    raise AssertionError(f"{role}/{ident} was not seen leaving within {within} s")


def test_check_names_what_the_swarm_can_lose(capsys) -> None:
    assert main(["check", str(EXAMPLES / "resilient4.toml"), "--json", "--pairs"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["any_one_agent_can_be_lost"] is True and report["critical_agents"] == []
    assert sorted(map(tuple, report["critical_pairs"])) == [(1, 2), (2, 3)]
    single = [l for l in report["losses"] if len(l["lost"]) == 1]
    assert all(l["contraction"] < 1 and l["certified_rate"] > 0 for l in single)

    assert main(["check", str(EXAMPLES / "paper.toml"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["critical_agents"] == [1, 2, 3]
    why = {l["lost"][0]: l["reason"] for l in report["losses"]}
    assert "no agent sees [1, 0, 0, 0]" in why[1]
    assert "information from agent 1 never reaches agent 3" in why[2]


def test_check_finds_the_critical_agent_of_a_config_built_to_fail(tmp_path) -> None:
    """Agent 4 alone sees the third oscillator: losing it leaves that mode unseen."""
    text = (EXAMPLES / "resilient4.toml").read_text()
    text = text.replace("C = [[1, 0, 0, 0, 1, 0]]", "C = [[1, 0, 1, 0, 0, 0]]")  # agent 3: a + b
    text = text.replace("C = [[0, 0, 1, 0, 1, 0]]", "C = [[0, 0, 1, 0, 0, 0]]")  # agent 2: b only
    path = tmp_path / "fragile.toml"
    path.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "hobs", "check", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0
    assert "Critical agent: 4" in out.stdout


@pytest.mark.exact
def test_a_rogue_peer_flooding_every_key_changes_no_estimate(tmp_path, monkeypatch) -> None:
    """Random bytes, truncated and re-shaped messages, NaN and Inf, other swarms, senders that
    are not the key's, replays, far-future indices and duplicates, on every key an agent
    reads, thousands a second through a lockstep run: the agents' estimates are those of an
    undisturbed run, and each agent counts what it turned away by reason. The swarm is open
    (``--insecure``): what is tested is the decoding, which a secure swarm lets none of this
    reach (``tests/test_security.py``)."""
    import asyncio

    from hobs.cli.client import joined, resolve, wait_for
    from tests.rogue import Rogue

    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "60", "--insecure"
    ) as run:
        run.wait_ready()
        monkeypatch.setenv("HOBS_RUNTIME_DIR", run.env["HOBS_RUNTIME_DIR"])

        async def attack() -> Rogue:
            swarm, endpoints, _ = resolve(run.name, [])
            async with joined(swarm, endpoints) as port:
                await wait_for(port, {"agent/1", "agent/2", "agent/3"}, 5.0)
                rogue = Rogue(port.transport, port.keys, 3)
                await rogue.flood(lambda: run.process.poll() is not None, seconds=60.0)
                return rogue

        rogue = asyncio.run(attack())
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
    assert sum(rogue.sent.values()) > 5000, rogue.sent
    assert recorded_vs_simulated(run.out) < 1e-9  # the estimates are those of an undisturbed run
    for agent in (1, 2, 3):
        status = run.final_status(f"agent/{agent}")
        assert status.finished and status.event == 60
        # every agent reads y, z, graph and clock: each attack reached it, and was turned away
        assert {r for r, n in status.rejected.items() if n} >= set(rogue.sent), (
            agent,
            rogue.sent,
            status.rejected,
        )
        assert status.counts.get("samples_missing", 0) == 0  # an overtaken block waited


@pytest.mark.exact
def test_lockstep_a_fault_due_while_the_plant_is_down_waits_for_the_plants_restart(
    tmp_path,
) -> None:
    """``hobs soak`` seed 3 (resilient4, lockstep): the plant killed at 4.81 s, the recorder
    killed at 6.44 s and the plant started again at 6.49 s. Time stands still while the
    plant is down, so the recorder's kill waited for a time that never came and the run
    ended stalled; and the restarted recorder had neither its own kill in ``faults`` nor
    its departure in ``membership``. The plant's restart is done at once now, the faults
    before it keep their times, and the recorder asks the launcher what it missed."""
    faults = """
[[faults]]
at = 4.81
kill_plant = true

[[faults]]
at = 6.44
kill_recorder = true

[[faults]]
at = 6.49
restart_plant = true

[[faults]]
at = 7.1
restart_recorder = true
"""
    config = write_config(tmp_path, "resilient4", faults, 27.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep") as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert [w["kind"] for w in summary["warnings"] if w["kind"] == "stalled"] == []
    rec = Recording(run.out)
    done = [(kind, detail.split(" (")[0]) for _w, _t, kind, detail in rec.faults]
    assert [d for d in done if d[0] in ("kill", "restart")] == [
        ("kill", "kill plant/0"),
        ("restart", "restart plant/0"),
        ("kill", "kill recorder/0"),
        ("restart", "restart recorder/0"),
    ]
    recorder = [alive for _w, _t, role, _i, alive in rec.membership if role == "recorder"]
    assert recorder[:3] == [1, 0, 1]  # it came, was killed, came back
    _t, rel = relative(run.out)
    assert np.all(rel[-1] < 1e-6), rel[-1]


@pytest.mark.exact
def test_lockstep_an_agent_stopped_where_nobody_waits_for_it_dies_at_the_stop(tmp_path) -> None:
    """``hobs soak`` seed 0 (resilient4, lockstep): agent 4 stopped at 12.92 s while a
    partition cut it from agents 2 and 3, the only ones that hear it. Nobody waited for its
    z, so time went on for the lease's wall second before it was seen dead, as far as the
    machine's speed took it: two runs differed from event 16 on (2e-12). It is now held at
    the stop until everyone has seen it dead, as a kill is: it dies at 12.92 s in every
    run."""
    faults = """
[[faults]]
at = 11.9
partition = [[1, 4], [2, 3]]
until = 13.88

[[faults]]
at = 12.92
stop = 4

[[faults]]
at = 16.68
cont = 4
"""
    config = write_config(tmp_path, "resilient4", faults, 34.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep") as run:
        assert run.wait(timeout=100) == 0, "".join(run.stderr)
    rec = Recording(run.out)
    gone = [t for _w, t, role, i, alive in rec.membership if (role, i, alive) == ("agent", 4, 0)]
    assert gone[0] == pytest.approx(12.92, abs=1e-9), rec.membership
    removed = [g for g in rec.graph if 4 in (g["absent"] or [])]
    assert removed and removed[0]["reason"] == "remove agent 4", rec.graph
    _t, rel = relative(run.out)
    assert np.all(rel[-1] < 1e-6), rel[-1]


@pytest.mark.exact
def test_lockstep_an_agent_restarted_waits_for_a_neighbour_that_joined_before_it(
    tmp_path,
) -> None:
    """``hobs soak`` seed 0 (paper, agent faults, lockstep): agent 2 restarted at 7.72 s
    listens until event 20, and said so in a ``Joined`` it sent then; agent 3, restarted at
    14.13 s, was not there to hear it, and took agent 2 in from whichever of its z came
    first: three runs gave agent 3 three estimates at event 20. A newcomer now reads, in
    its roll call, from which event each agent sends (its status): three runs are equal at
    every event, bit for bit (before, one of three differed at events 20 and 21)."""
    faults = """
[[faults]]
at = 7.72
restart = 2

[[faults]]
at = 14.13
restart = 3
"""
    config = write_config(tmp_path, "paper", faults, 26.0)
    estimates = []
    for n in range(3):
        with swarm_up(config, tmp_path, "--mode", "lockstep", out=tmp_path / f"run{n}") as run:
            assert run.wait(timeout=100) == 0, "".join(run.stderr)
        estimates.append({(e, a): x for e, a, _t, x in Recording(run.out).estimates})
    assert {e for e, _a in estimates[0]} == set(range(1, 27))
    for other in estimates[1:]:
        assert [k for k in sorted(estimates[0]) if other.get(k) != estimates[0][k]] == []


@pytest.mark.exact
def test_lockstep_a_frozen_agent_thawed_rejoins_at_the_thaw_for_an_agent_that_never_saw_it(
    tmp_path,
) -> None:
    """``hobs soak`` seed 13 (resilient4, lockstep): agent 1 killed at 5.31 s, agent 3
    stopped at 8 s (dead to everyone alive), agent 1 started again at 8.64 s, agent 3 thawed
    at 9.89 s. The new agent 1 had never seen agent 3, so the launcher did not count agent 3
    dead before the thaw, did not hold the stream for its return, and the process started
    in its place joined wherever the stream had got to: at 14 s in one run, 16 s in
    another. Never seen is dead: it returns at the thaw, in every run."""
    faults = """
[[faults]]
at = 5.31
kill = 1

[[faults]]
at = 8.0
stop = 3

[[faults]]
at = 8.64
restart = 1

[[faults]]
at = 9.89
cont = 3
"""
    config = write_config(tmp_path, "resilient4", faults, 30.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep") as run:
        assert run.wait(timeout=150) == 0, "".join(run.stderr)
    rec = Recording(run.out)
    three = [(t, up) for _w, t, role, i, up in rec.membership if (role, i) == ("agent", 3)]
    assert three[:3] == [(0.0, 1), (8.0, 0), (pytest.approx(9.89, abs=1e-9), 1)], three
    rejoined = [t for _w, t, kind, _d in rec.faults if kind == "rejoin"]
    assert rejoined == [pytest.approx(9.89, abs=1e-9)], rec.faults
