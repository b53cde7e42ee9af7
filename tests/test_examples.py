"""The shipped examples are what their comments claim."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hobs.core import linalg
from hobs.core.graph import is_strongly_connected
from hobs.sim.simulator import simulate
from tests.conftest import example


def jointly_observable(design, members) -> bool:
    bases = [linalg.observable_basis(design.agents[i].C, design.A) for i in members]
    return linalg.null_basis(np.hstack(bases).T).shape[1] == 0


def test_resilient4_survives_the_loss_of_any_one_agent() -> None:
    design = example("resilient4")
    adj = design.graph.graph(0)
    assert design.m == 4
    assert not adj[0, 3] and not adj[3, 0]
    assert all(adj[i, j] for i in range(4) for j in range(4) if {i, j} != {0, 3})
    assert all(a.n_i < design.n for a in design.agents), "no agent observes everything"
    for lost in range(4):
        rest = [i for i in range(4) if i != lost]
        assert jointly_observable(design, rest), f"without agent {lost + 1}"
        assert is_strongly_connected(adj[np.ix_(rest, rest)]), f"without agent {lost + 1}"
    # but two agents are not always enough
    assert not all(jointly_observable(design, pair) for pair in itertools.combinations(range(4), 2))


def test_paper_example_no_agent_observes_everything(paper) -> None:
    assert [a.n_i for a in paper.agents] == [2, 1, 2]
    assert jointly_observable(paper, range(3))


@pytest.mark.parametrize("name", ["switching", "resilient4", "random6"])
def test_examples_converge(name: str) -> None:
    design = example(name)
    traj = simulate(design)
    err = np.linalg.norm(traj.event_xhat - traj.event_x[:, None], axis=2).max(axis=1)
    assert err[-1] / np.linalg.norm(traj.event_x[-1]) < 1e-9


def test_switching_changes_graph_inside_windows() -> None:
    design = example("switching")
    starts = [design.graph.start(v) for v in range(1, design.graph.last_version + 1)]
    inside = [t for t in starts if (t % design.T) >= design.T - design.tau]
    assert len(inside) >= 3
