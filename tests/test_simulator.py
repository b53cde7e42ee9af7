"""The reference simulator reproduces the paper and agrees with the per-agent loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hobs.cli import main
from hobs.core import design as design_module
from hobs.core import theory
from hobs.core.design import Design
from hobs.report.summary import event_errors
from hobs.sim.loop import simulate_per_agent
from hobs.sim.simulator import Trajectory, simulate
from tests.conftest import EXAMPLES, example


def relative_errors(traj: Trajectory) -> np.ndarray:
    return event_errors(traj.event_x, traj.event_xhat).max(axis=1) / np.linalg.norm(
        traj.event_x, axis=1
    )


def test_paper_converges_to_machine_precision(paper: Design) -> None:
    traj = simulate(paper)
    rel = relative_errors(traj)
    t = traj.event_t
    assert np.all(rel[t >= 25] < 1e-9)
    assert rel[t == 18].item() < 1e-12
    assert rel[0] > 0.1


def test_paper_summary_rate_matches_local_observers(capsys: pytest.CaptureFixture) -> None:
    assert main(["simulate", str(EXAMPLES / "paper.toml"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["event_times"]) == 30
    assert summary["event_times"][:3] == [1.0, 2.0, 3.0]
    assert summary["empirical_rate"] == pytest.approx(2.0, rel=0.10)
    assert summary["final_relative_error"] < 1e-9
    assert summary["lambda"] == pytest.approx(0.025, abs=5e-5)
    assert set(summary["per_agent_error"]) == {"1", "2", "3"}
    for key in ("error", "relative_error"):
        assert len(summary[key]) == 30


@pytest.mark.parametrize("name", ["paper", "switching", "paper_disturbance", "random6"])
def test_vectorised_equals_per_agent_loop(name: str) -> None:
    design = example(name, run={"duration": 6.0})
    traj = simulate(design)
    t, x, xhat = simulate_per_agent(design)
    assert np.array_equal(t, traj.event_t)
    scale = np.linalg.norm(x, axis=1)[:, None, None]
    assert np.max(np.abs(x - traj.event_x) / scale[:, :, 0]) < 1e-12
    assert np.max(np.abs(xhat - traj.event_xhat) / scale) < 1e-12


def test_noisy_run_is_identical_in_both_and_stays_bounded() -> None:
    design = example("paper", run={"duration": 8.0})
    from hobs.core.plant import Noise

    design = design.replace(noise=Noise(0.01, 7, design.outputs))
    traj = simulate(design)
    _t, _x, xhat = simulate_per_agent(design)
    assert np.max(np.abs(xhat - traj.event_xhat)) < 1e-9
    rel = relative_errors(traj)
    assert 1e-6 < rel[-1] < 1e-2


def test_local_observer_error_contracts_by_the_designed_spectrum(paper: Design) -> None:
    """mu = w - L x obeys mu(t + h) = Phi mu(t) exactly, with eig(Phi) = exp(h eig(Abar + K Cbar))."""
    for a in paper.agents:
        want = np.sort_complex(np.exp(paper.h * a.poles))
        got = np.sort_complex(np.linalg.eigvals(a.Phi))
        assert np.allclose(got, want, rtol=1e-12, atol=1e-14)
    traj = simulate(paper, duration=3.0, record_every=0.5)
    start = 0
    for a in paper.agents:
        cols = traj.w_agent == a.id
        mu = traj.w[:, cols] - traj.x @ a.L.T
        step = np.linalg.matrix_power(a.Phi, round(0.5 / paper.h))
        for k in range(1, len(traj.t)):
            assert np.allclose(mu[k], step @ mu[k - 1], rtol=1e-10, atol=1e-13)
        start += a.n_i


def test_zero_order_hold_would_not_be_exact(paper: Design) -> None:
    """Holding y over a sample leaves mu driven by x; the sampled observer here does not.

    Over one sample ``mu(t+h) = M mu(t) + (M - G Cbar - e^{Abar h}) L x(t)`` for an observer
    ``w(t+h) = M w(t) - G y(t)``: the second term must vanish for every x.
    """
    from scipy.linalg import expm

    for a in paper.agents:
        n_i, s_i = a.K.shape
        aug = np.zeros((n_i + s_i, n_i + s_i))
        aug[:n_i, :n_i] = a.Abar + a.K @ a.Cbar
        aug[:n_i, n_i:] = a.K
        E = expm(aug * paper.h)
        zoh_residual = E[:n_i, :n_i] - E[:n_i, n_i:] @ a.Cbar - expm(a.Abar * paper.h)
        ours = a.Phi - a.Gamma @ a.Cbar - expm(a.Abar * paper.h)
        if a.n_i > 1:  # a scalar observer of a constant happens to be exact under a hold
            assert np.linalg.norm(zoh_residual) > 1e-6
        assert np.linalg.norm(ours) < 1e-14


def test_disturbance_run_has_a_bounded_error_plateau() -> None:
    traj = simulate(example("paper_disturbance"))
    rel = relative_errors(traj)
    assert rel[-10:].max() < 0.05
    assert rel[-10:].min() > 1e-6  # nu is unmeasured: the error does not vanish


def test_certified_bound_holds_at_every_event(paper: Design) -> None:
    constants = theory.analyze(paper)
    traj = simulate(paper)
    bound = theory.certified_bound(paper, constants, traj.event_t)
    err = event_errors(traj.event_x, traj.event_xhat).max(axis=1)
    assert np.all(err <= bound * (1 + 1e-9) + 1e-10)


def test_trajectory_file_loads_in_one_call(tmp_path, paper: Design) -> None:
    traj = simulate(paper, duration=3.0)
    traj.save(tmp_path / "run.npz")
    data = np.load(tmp_path / "run.npz")
    assert data["xhat"].shape == (len(data["t"]), 3, 4)
    assert data["w"].shape[1] == 5 and list(data["w_agent"]) == [1, 1, 2, 3, 3]
    assert np.array_equal(data["event_xhat"], traj.event_xhat)


def test_long_runs_are_decimated(paper: Design) -> None:
    traj = simulate(paper, duration=400.0)
    assert len(traj.t) <= 10_001
    assert len(traj.event_t) == 400


def test_simulate_writes_plots(tmp_path) -> None:
    out = tmp_path / "run"
    assert (
        main(
            [
                "simulate",
                str(EXAMPLES / "paper.toml"),
                "--duration",
                "5",
                "--out",
                str(out),
                "--plot",
            ]
        )
        == 0
    )
    for name in ("figure.png", "agents.png", "trajectory.npz", "summary.json"):
        assert (out / name).stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["event_times"]) == 5


def test_design_module_places_poles_where_asked() -> None:
    Abar = np.array([[0.0, 1.0], [-1.0, 0.0]])
    Cbar = np.array([[1.0, 0.0]])
    K, source = design_module.place_observer(Abar, Cbar, 3.0)
    assert source == "placed"
    assert np.allclose(np.sort(np.linalg.eigvals(Abar + K @ Cbar).real), [-4.5, -3.0])
