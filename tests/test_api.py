"""The Python API: the README's example runs as written, and a run reads back the same
whichever made it."""

from __future__ import annotations

import re

import numpy as np
import pytest

import hobs
from hobs.cli import main
from hobs.errors import ConfigError
from tests.conftest import EXAMPLES, ROOT


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_as_written(monkeypatch, capsys) -> None:
    monkeypatch.chdir(ROOT)
    exec(compile(readme_example(), "README.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert float(out[0]) < 1e-9  # 20 s of the paper's example
    assert out[-1] == "[2, 1, 2]"  # the StateSpace design equals the config's n_i


def test_a_state_space_model_designs_like_the_config() -> None:
    control = pytest.importorskip("control")
    paper = hobs.design(EXAMPLES / "paper.toml")
    sys = control.ss(paper.A, np.zeros((4, 1)), np.eye(4)[:1], 0)
    same = hobs.design(
        sys,
        [a.C for a in paper.agents],
        observer={"T": paper.T, "tau": paper.tau, "q": paper.q},
        graph={"neighbors": [[1, 2], [1, 2, 3], [2, 3]]},
        system={"x0": paper.x0.tolist()},
    )
    assert [a.n_i for a in same.agents] == [a.n_i for a in paper.agents]
    for a, b in zip(same.agents, paper.agents, strict=True):  # the same observable subspace
        assert np.allclose(a.L.T @ a.L, b.L.T @ b.L, atol=1e-12)
    assert hobs.design(paper) is paper  # a design is already one
    with pytest.raises(ConfigError) as exc:
        hobs.design(sys)
    assert str(exc.value) == "outputs: a state-space model needs the agents' C_i"


def test_a_simulation_written_by_the_cli_opens_as_the_same_run(tmp_path) -> None:
    assert (
        main(["simulate", str(EXAMPLES / "paper.toml"), "--duration", "5", "--out", str(tmp_path)])
        == 0
    )
    opened = hobs.open_run(tmp_path)
    fresh = hobs.simulate(EXAMPLES / "paper.toml", duration=5)
    assert np.array_equal(opened.trajectory.event_xhat, fresh.trajectory.event_xhat)
    assert opened.summary["final_relative_error"] == fresh.summary["final_relative_error"]
    frame = opened.to_pandas()
    assert list(frame.columns[:3]) == ["t", "agent", "relative_error"] and len(frame) == 5 * 3
    assert np.allclose(frame["relative_error"], opened.errors().reshape(-1))


@pytest.mark.parametrize(
    ("fault", "said"),
    [
        (
            "kill = 9",
            "faults[1].kill: '9' is not an agent (agents are 1..3) nor plant, topology, "
            "recorder or router/N",
        ),
        (
            "partition = [[1, 7]]\nuntil = 3.0",
            "faults[1].partition: 7 is not an agent (agents are 1..3)",
        ),
    ],
)
def test_a_fault_on_a_member_the_swarm_lacks_fails_the_api_as_the_cli(
    tmp_path, capsys, fault: str, said: str
) -> None:
    """``load``, ``design`` and ``simulate`` refuse it with the line ``hobs design`` and
    ``hobs swarm up`` print, instead of simulating as if the fault were not there."""
    path = tmp_path / "bad.toml"
    path.write_text((EXAMPLES / "paper.toml").read_text() + f"\n[[faults]]\nat = 2.0\n{fault}\n")
    for call in (hobs.load, hobs.design, hobs.simulate):
        with pytest.raises(ConfigError) as exc:
            call(path)
        assert str(exc.value) == said, call.__name__
    assert main(["design", str(path)]) == 2
    assert capsys.readouterr().err == f"hobs: error: {said}\n"


def test_a_simulation_of_a_config_with_faults_says_it_ran_none_of_them(tmp_path, capsys) -> None:
    """The simulator runs no scripted faults: its numbers are the run without them, and
    the summary says so (API and CLI, printed under the numbers); without faults it says
    nothing."""
    path = tmp_path / "faulty.toml"
    faults = "[[faults]]\nat = 2.0\nkill = 2\n\n[[faults]]\nat = 3.0\npartition = [[1], [2, 3]]\nuntil = 4.0\n"
    path.write_text((EXAMPLES / "paper.toml").read_text() + "\n" + faults)
    said = (
        "the simulator ran none of the config's scripted faults (kill agent/2 at t = 2 s, "
        "partition 1 | 2,3 at t = 3 s): these are the numbers without them (hobs swarm up "
        "runs them)"
    )
    run = hobs.simulate(path, duration=5)
    assert run.summary["warnings"] == [{"kind": "faults_not_simulated", "t": None, "message": said}]
    clean = hobs.simulate(EXAMPLES / "paper.toml", duration=5)
    assert clean.summary["warnings"] == []
    assert run.summary["final_relative_error"] == clean.summary["final_relative_error"]
    assert main(["simulate", str(path), "--duration", "5"]) == 0
    assert f"warning: {said}" in " ".join(capsys.readouterr().out.split())
