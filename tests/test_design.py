"""The design tool reproduces the paper's numbers and the decomposition is right."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hobs.core import theory
from tests.conftest import EXAMPLES, example


@pytest.fixture(scope="module")
def report() -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "hobs", "design", str(EXAMPLES / "paper.toml"), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert out.stderr == ""
    return json.loads(out.stdout)


def test_paper_constants(report: dict) -> None:
    assert report["n"] == 4 and report["m"] == 3
    assert report["zeta"] == pytest.approx(0.2, abs=1e-12)
    assert report["gamma"] == pytest.approx(1 - 2 / 81, abs=1e-12)
    assert round(report["gamma"], 4) == 0.9753
    assert 44.99 < report["q_bound"] < 45
    assert report["q"] == 45 and report["r"] == 9
    assert report["lambda"] == pytest.approx(0.025, abs=5e-5)
    assert report["rho"] == pytest.approx(0.0, abs=1e-12)
    assert report["rho_method"].startswith("exact")
    assert report["omega_satisfied"] is True


def test_paper_certified_contraction(report: dict) -> None:
    """The actual product for q = 45 has mixed norm near 4e-4, far below the theorem's gamma^r."""
    assert 3e-4 < report["contraction"] < 5e-4
    assert report["event_factor"] == pytest.approx(np.exp(0.2) * report["contraction"])
    assert report["certified_rate"] == pytest.approx(-np.log(report["event_factor"]), rel=1e-9)
    assert 1 <= report["q_certified_min"] < 45


def test_paper_local_observers(report: dict) -> None:
    agents = {a["id"]: a for a in report["agents"]}
    assert [agents[i]["n_i"] for i in (1, 2, 3)] == [2, 1, 2]
    poles = {i: sorted(p[0] for p in agents[i]["observer_poles"]) for i in agents}
    assert poles[1] == pytest.approx([-4, -2])
    assert poles[2] == pytest.approx([-2])
    # the paper rounds K_3, so its poles sit near -3 and -2
    assert poles[3] == pytest.approx([-3, -2], abs=0.01)
    assert np.allclose(agents[3]["Abar"], [[0.1, -1.9], [2.1, 0.1]])
    assert np.allclose(agents[3]["Cbar"], [[0, np.sqrt(2)]])
    assert np.allclose(agents[1]["Abar"], [[0, 0], [0.4, 0]])


def test_computed_L_is_orthonormal_with_the_unobservable_kernel() -> None:
    design = example("resilient4")
    for a in design.agents:
        assert np.allclose(a.L @ a.L.T, np.eye(a.n_i), atol=1e-12)
        assert np.allclose(a.L @ design.A, a.Abar @ a.L, atol=1e-10)
        assert np.allclose(a.C, a.Cbar @ a.L, atol=1e-12)
        # every direction of ker L_i is unobservable: C A^k v = 0
        _, _, vt = np.linalg.svd(a.L)
        for v in vt[a.n_i :]:
            for k in range(design.n):
                assert np.allclose(a.C @ np.linalg.matrix_power(design.A, k) @ v, 0, atol=1e-9)


def test_designed_K_decays_at_omega() -> None:
    design = example("resilient4")
    for a in design.agents:
        assert a.K_source == "placed"
        assert a.rate == pytest.approx(design.omega, rel=1e-6)


def test_rho_is_exact_for_commuting_projections() -> None:
    """Coordinate projections commute: any product containing all of them is their intersection."""
    P1 = np.diag([0.0, 1, 1])
    P2 = np.diag([1.0, 0, 1])
    P3 = np.diag([1.0, 1, 0])
    value, method = theory.rho([P1, P2, P3])
    assert value == pytest.approx(0.0, abs=1e-15) and method.startswith("exact")
    # two of the three leave a line: rho of a pair is 1 (their product is a projection)
    value, _ = theory.rho([P1, P2])
    assert value == pytest.approx(1.0)


def test_rho_matches_brute_force_on_random_projections() -> None:
    rng = np.random.default_rng(3)
    n, m = 3, 3
    Ps = []
    for _ in range(m):
        u = np.linalg.qr(rng.standard_normal((n, 2)))[0]
        Ps.append(u @ u.T)
    length = (m - 1) ** 2
    best = 0.0
    for seq in np.ndindex(*([m] * length)):
        if len(set(seq)) == m:
            X = np.linalg.multi_dot([Ps[i] for i in seq])
            best = max(best, np.linalg.norm(X, 2))
    value, method = theory.rho(Ps)
    assert method.startswith("exact")
    assert value == pytest.approx(best, rel=1e-12)


def test_rejoin_listen_auto_waits_out_each_local_observer() -> None:
    """``"auto"``: ln(1e9) / rate_i, the time agent i's local observer needs to shrink its
    error a billionfold; a number is the same for everyone."""
    import math

    from hobs import config
    from hobs.core.design import build
    from tests.conftest import EXAMPLES

    auto = build(config.load(EXAMPLES / "resilient4.toml", observer={"rejoin_listen": "auto"}))
    assert auto.rejoin_listen == tuple(math.log(1e9) / a.rate for a in auto.agents)
    assert all(10.0 < s < 11.0 for s in auto.rejoin_listen)  # rate 2/s: 10.4 s
    fixed = build(config.load(EXAMPLES / "resilient4.toml", observer={"rejoin_listen": 3.0}))
    assert fixed.rejoin_listen == (3.0,) * 4
    with pytest.raises(config.ConfigError, match=r"observer\.rejoin_listen"):
        config.load(EXAMPLES / "resilient4.toml", observer={"rejoin_listen": "later"})


def test_rejoin_listen_defaults_to_auto() -> None:
    """A restarted agent listens first unless told otherwise: its fresh error would pull
    converged neighbours of ``resilient4.toml`` from 1e-13 up to 0.3. ``0`` stays the
    paper's literal rule."""
    import math

    from hobs import config

    assert config.ObserverConfig.model_fields["rejoin_listen"].default == "auto"
    design = example("resilient4")
    assert design.rejoin_listen == tuple(math.log(1e9) / a.rate for a in design.agents)
    assert design.rejoin_listen == pytest.approx((10.36,) * 4, abs=0.01)
    assert example("paper", observer={"rejoin_listen": 0}).rejoin_listen == (0.0,) * 3


PAPER_A = [[0, 0.4, 0, 0], [0, 0, 0, 0], [0, 0, 0, 2], [0, 0, -2, 0.2]]


def scaled_paper(factor: float, gains: bool = True):
    """The paper's example with every entry of A times ``factor`` (and its L_i and K_i, or
    none: designed afresh at the same omega)."""
    import tomllib

    from hobs import config
    from hobs.core.design import build

    data = tomllib.loads((EXAMPLES / "paper.toml").read_text())
    data["system"]["A"] = [[factor * v for v in row] for row in PAPER_A]
    if not gains:
        for agent in data["agents"]:
            agent.pop("L", None)
            agent.pop("K", None)
    return build(config.parse(data))


def test_local_observers_too_slow_for_the_run_are_a_warning_of_every_run() -> None:
    """A times 1e-12 with the paper's gains: observers at 3.9e-13/s; the run ended at a
    relative error of 0.875 with an empty list of warnings and no design note."""
    from hobs.api import simulate

    design = scaled_paper(1e-12).replace(duration=10.0)
    ((kind, text),) = theory.analyze(design).cautions
    assert kind == "slow_observers"
    assert text == (
        "the slowest local observer (agent 3) decays at 3.85e-13/s: over the run's 10 s its "
        "error shrinks by a factor of 1 at most, so the estimates cannot converge within the run"
    )
    assert [(w["kind"], w["message"]) for w in simulate(design).summary["warnings"]] == [
        (kind, text)
    ]
    assert theory.analyze(example("paper")).cautions == []


def test_gains_large_enough_to_lose_precision_are_a_warning() -> None:
    """A times 1e-9, gains designed at omega = 2: K_i up to 1.5e10; the error settled on a
    floor of 6e-5 relative, with no word."""
    cautions = theory.analyze(scaled_paper(1e-9, gains=False)).cautions
    assert [kind for kind, _ in cautions] == ["large_gain", "large_gain"]
    assert cautions[0][1].startswith("agent 1's gain K_i has entries up to ")
