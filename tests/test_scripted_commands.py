"""Runtime topology commands written in the config (``[[faults]]`` with ``topology = set |
remove | add``): the launcher sends each at its ``at``, as ``hobs topology`` would, and a
lockstep run of them is as reproducible as one without."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hobs.recorder.store import Recording
from hobs.report.runs import from_recording, load_run_design
from tests.swarm import swarm_up
from tests.test_resilience import relative, write_config
from tests.test_swarm import recorded_vs_simulated

pytestmark = pytest.mark.timeout(180)

RESILIENT4 = [[1, 2, 3], [1, 2, 3, 4], [1, 2, 3, 4], [2, 3, 4]]
WITHOUT_3 = [[1, 2], [1, 2, 4], [3], [2, 4]]
REMOVE_THEN_ADD = """\
[[faults]]
at = 6.0
topology = "remove"
agent = 3

[[faults]]
at = 14.0
topology = "add"
agent = 3
effective = 17.5
"""
"""Agent 3 out of the graph from the first window the controller can still change (the
horizon is 2 T ahead of the clock: t = 8.5 s), back in at t = 17.5 s as asked."""


@pytest.mark.exact
def test_a_scripted_remove_and_add_in_lockstep_is_recorded_converges_and_reproduces(
    tmp_path,
) -> None:
    config = write_config(tmp_path, "resilient4", REMOVE_THEN_ADD, 28.0)
    estimates, records = [], []
    for attempt in (1, 2):
        where = tmp_path / f"run{attempt}"
        where.mkdir()
        with swarm_up(config, where, "--mode", "lockstep") as run:
            assert run.wait(timeout=120) == 0, "".join(run.stderr)
        summary = json.loads((run.out / "summary.json").read_text())
        assert summary["faults_injected"] == [
            "t = 6 s: topology remove 3: accepted: remove agent 3 from t = 8.5 s",
            "t = 14 s: topology add 3 --at 17.5: accepted: add agent 3 from t = 17.5 s",
        ]
        assert summary["warnings"] == []
        rec = Recording(run.out)
        versions = [
            (g["version"], g["at"], g["neighbors"], g["absent"], g["reason"]) for g in rec.graph
        ]
        assert versions == [
            (1, 0.0, RESILIENT4, [], "config"),
            (2, 8.5, WITHOUT_3, [3], "remove agent 3"),
            (3, 17.5, RESILIENT4, [], "add agent 3"),
        ]
        said = [(t, kind, detail) for _, t, kind, detail in rec.faults]
        assert said == [
            (6.0, "topology", "topology remove 3: accepted: remove agent 3 from t = 8.5 s"),
            (8.5, "graph", "remove agent 3"),
            (14.0, "topology", "topology add 3 --at 17.5: accepted: add agent 3 from t = 17.5 s"),
            (17.5, "graph", "add agent 3"),
        ]
        _t, rel = relative(run.out)
        assert np.all(rel[-1] < 1e-6), rel[-1]
        traj = from_recording(load_run_design(run.out), rec)
        estimates.append(traj.event_xhat)
        records.append((versions, said))
    assert records[0] == records[1]
    assert np.array_equal(estimates[0], estimates[1], equal_nan=True)


REFUSED = """\
[[faults]]
at = 2.0
topology = "set"
agent = 2
neighbors = [2]
"""


@pytest.mark.exact
def test_a_refused_scripted_command_is_said_with_its_reason_and_the_run_goes_on(
    tmp_path,
) -> None:
    """``N_2 = {2}`` on ``paper.toml`` (a path 1 - 2 - 3) would cut agent 2 off from the others'
    information: the controller refuses it, the summary and the recording say why, and the
    run goes on unchanged, so it is still exactly the simulator's."""
    config = write_config(tmp_path, "paper", REFUSED, 6.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep") as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    why = (
        "refused: the graph from t = 4.5 s would not be strongly connected: information from "
        "agent 1 would never reach agents 2, 3 (and from 1 other agent) (--force to apply anyway)"
    )
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["faults_injected"] == [f"t = 2 s: topology set 2 --neighbors 2: {why}"]
    assert summary["warnings"] == []
    rec = Recording(run.out)
    assert [(t, kind, detail) for _, t, kind, detail in rec.faults] == [
        (2.0, "topology", f"topology set 2 --neighbors 2: {why}")
    ]
    assert [g["reason"] for g in rec.graph] == ["config"]
    assert run.final_status("topology/0").refused == 1
    assert recorded_vs_simulated(run.out) < 1e-9


def test_a_command_due_while_the_controller_restarts_waits_for_it_in_realtime(tmp_path) -> None:
    """``hobs soak`` realtime seed 6 of resilient4: a scripted command due while the
    topology controller was starting again was sent at once and "not carried out:
    topology/0 did not answer". The launcher now waits for the new controller to be up
    (as a restart does, at most 30 s), then sends it: accepted."""
    faults = """
[[faults]]
at = 6.0
restart_topology = true

[[faults]]
at = 6.1
topology = "remove"
agent = 3
"""
    config = write_config(tmp_path, "resilient4", faults, 20.0)
    with swarm_up(config, tmp_path, "--speed", "2") as run:
        assert run.wait(timeout=120) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert [w for w in summary["warnings"] if w["kind"] == "fault_not_done"] == []
    (sent,) = [f for f in summary["faults_injected"] if "topology remove 3" in f]
    assert ": accepted: remove agent 3 from t = " in sent, summary["faults_injected"]
