"""A swarm laid out as a hub (``hobs swarm up --links hub``): every member a Zenoh client of
one router, ``router/0``, instead of a peer linked to every other member."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hobs.cli.swarm_cmd import links_of
from hobs.deploy.swarm import HUB_FROM
from hobs.recorder.store import Recording
from tests.conftest import EXAMPLES
from tests.swarm import faults_done, swarm_up
from tests.test_resilience import relative, write_config
from tests.test_swarm import recorded_vs_simulated

pytestmark = pytest.mark.timeout(120)

MEMBERS = {"plant/0", "agent/1", "agent/2", "agent/3", "agent/4", "topology/0", "recorder/0"}


def test_auto_is_a_hub_from_hub_from_agents_on_and_never_with_a_deployment() -> None:
    assert links_of("auto", HUB_FROM - 1, deployed=False) == "mesh"
    assert links_of("auto", HUB_FROM, deployed=False) == "hub"
    assert links_of("auto", 30, deployed=True) == "mesh"
    assert links_of("hub", 3, deployed=False) == "hub"
    assert links_of("mesh", 30, deployed=False) == "mesh"


@pytest.mark.exact
def test_a_hub_swarm_in_lockstep_equals_the_simulator_and_only_the_router_listens(
    tmp_path,
) -> None:
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--links", "hub") as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    assert recorded_vs_simulated(run.out) < 1e-9
    processes = json.loads((run.out / "processes.json").read_text())
    listening = {name for name, p in processes.items() if p["endpoint"]}
    assert listening == {"router/0"}
    assert "a client of tls/127.0.0.1:" in run.log("agent/2")


ROUTER_FAULTS = """\
[[faults]]
at = 8.0
kill_router = 0

[[faults]]
at = 10.0
restart_router = 0
"""


@pytest.mark.parametrize("scripted", ["flags", "config"])
def test_the_hub_killed_and_restarted_the_swarm_comes_back_to_it(tmp_path, scripted) -> None:
    """The router is every member's only link: killed, the swarm is cut in pieces (said in the
    summary); started again on the port its clients know, they reconnect and converge. Before,
    it came back on a new port, and the run ended with every member lost. Both faults are in
    the recording, though nobody could hear the launcher while the router was down (before,
    neither was). The faults come from the command line or from the config's ``[[faults]]``."""
    args = ("--links", "hub", "--speed", "2", "--duration", "30", "--json")
    config = EXAMPLES / "resilient4.toml"
    faults: tuple[str, ...] = ("--kill", "router/0@8", "--restart", "router/0@10")
    if scripted == "config":
        config = write_config(tmp_path, "resilient4", ROUTER_FAULTS, 30.0)
        faults = ()
    with swarm_up(config, tmp_path, *args, *faults) as run:
        run.wait_ready()
        listing = run.hobs("ls", "--json", "--swarm", run.name)
        assert listing.returncode == 0, listing.stderr
        assert {f"{r['role']}/{r['id']}" for r in json.loads(listing.stdout)} >= MEMBERS
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    summary = json.loads(run.stdout)
    assert summary["links"] == "hub" and summary["final_relative_error"] < 1e-9
    gaps = [w["message"] for w in summary["warnings"] if w["kind"] == "not_observable"]
    assert gaps and all("every agent was gone" in g for g in gaps), summary["warnings"]
    lost = [w for w in summary["warnings"] if w["kind"] == "member_lost"]
    assert not lost, lost
    assert faults_done(summary) == ["kill router/0", "restart router/0"]
    recorded = [(kind, detail.split(" (")[0]) for _, _, kind, detail in Recording(run.out).faults]
    assert [r for r in recorded if "router/0" in r[1]] == [
        ("kill", "kill router/0"),
        ("restart", "restart router/0"),
    ]


@pytest.mark.exact
def test_a_scripted_kill_and_restart_of_the_hub_in_lockstep_comes_back(tmp_path) -> None:
    """In lockstep nothing moves while the hub is down (nobody hears the plant), so its
    restart acts at once, at t = 8 s rather than 10 s, as a restart of the plant does; the
    swarm reconnects to it and converges, and the recording has both faults. Before, the
    restart waited for a clock that never came: the run ended stalled at t = 8 s."""
    config = write_config(tmp_path, "resilient4", ROUTER_FAULTS, 16.0)
    with swarm_up(config, tmp_path, "--mode", "lockstep", "--links", "hub") as run:
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert [f.split(" (")[0] for f in summary["faults_injected"]] == [
        "t = 8 s: kill router/0",
        "t = 8 s: restart router/0",
    ]
    cut = [w for w in summary["warnings"] if w["kind"] in ("stalled", "member_lost")]
    assert not cut, cut
    recorded = [(t, kind) for _, t, kind, what in Recording(run.out).faults if "router/0" in what]
    assert recorded == [(8.0, "kill"), (8.0, "restart")]
    _t, rel = relative(run.out)
    assert np.all(rel[-1] < 1e-6), rel[-1]


def test_a_hub_is_refused_with_a_deployment_file(tmp_path) -> None:
    deploy = EXAMPLES / "deploy-netns.toml"
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--links", "hub", "--deploy", str(deploy)
    ) as run:
        assert run.wait(timeout=30) == 2
    assert run.stderr[-1].strip() == (
        "hobs: error: --links hub: a deployment file places its routers itself (router = true on a host)"
    )
