"""Input at the edges: non-finite flags, an empty swarm name, states that overflow float64,
too many iterations, large plants. Each is one line ``hobs: error: FIELD: reason`` with
exit status 2 before anything starts, or it works.

The command-line cases run ``hobs.cli.main`` in-process with a private registry and with
``asyncio.run`` and ``subprocess.Popen`` replaced by traps, so a check that came too late
fails the test instead of starting a swarm.
"""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from hobs.cli import main
from hobs.errors import HobsError
from tests.conftest import EXAMPLES, example

PAPER = str(EXAMPLES / "paper.toml")
SPEED = "must be a finite number > 0, not"
SECONDS = "must be a finite number of seconds > 0, not"
PROBABILITY = "must be a probability in [0, 1], not"
DELAY = "must be a finite number of seconds >= 0, not"
SWARM = "swarm name '' must be 1 to 64 letters, digits, '-' or '_'"


class Started(Exception):
    """Raised by the traps: something would have started."""


@pytest.fixture
def nothing_starts(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[str]:
    """A private registry, and traps on every way a command starts processes or a loop."""
    import hobs.cli.swarm_cmd
    import hobs.deploy.member
    import hobs.node.runtime

    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))
    started: list[str] = []

    def trap(what: str):
        def start(*args: object, **kwargs: object) -> None:
            started.append(what)
            if args and hasattr(args[0], "close"):
                args[0].close()  # the coroutine asyncio.run was given
            raise Started(what)

        return start

    monkeypatch.setattr(hobs.cli.swarm_cmd.asyncio, "run", trap("asyncio.run"))
    monkeypatch.setattr(hobs.node.runtime.asyncio, "run", trap("asyncio.run"))
    monkeypatch.setattr(subprocess, "Popen", trap("subprocess.Popen"))
    # a swarm process dumps its stacks on SIGUSR1 to the real stderr, which capsys replaces
    monkeypatch.setattr(hobs.deploy.member.faulthandler, "register", lambda *a, **k: None)
    return started


def one_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``hobs ARGV``; it must exit 2 with one line on stderr, which is returned."""
    status = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    assert status == 2, err
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


# --- hobs swarm up flags ------------------------------------------------------------------

SWARM_UP_CASES = {
    "speed-nan": (["--speed", "nan"], f"--speed: {SPEED} nan"),
    "speed-inf": (["--speed", "inf"], f"--speed: {SPEED} inf"),
    "speed-minus-inf": (["--speed=-inf"], f"--speed: {SPEED} -inf"),
    "speed-zero": (["--speed", "0"], f"--speed: {SPEED} 0"),
    "duration-nan": (["--duration", "nan"], f"--duration: {SECONDS} nan"),
    "duration-inf": (["--duration", "inf"], f"--duration: {SECONDS} inf"),
    "drop-nan": (["--drop", "nan"], f"--drop: {PROBABILITY} nan"),
    "duplicate-inf": (["--duplicate", "inf"], f"--duplicate: {PROBABILITY} inf"),
    "reorder-above-1": (["--reorder", "1.5"], f"--reorder: {PROBABILITY} 1.5"),
    "delay-inf": (["--delay", "inf"], f"--delay: {DELAY} inf"),
    "jitter-nan": (["--jitter", "nan"], f"--jitter: {DELAY} nan"),
    "delay-negative": (["--delay=-1"], f"--delay: {DELAY} -1"),
    "swarm-empty": (["--swarm", ""], f"--swarm: {SWARM}"),
    "kill-negative-time": (
        ["--kill", "2@-1"],
        "--kill: '2@-1': the time must be seconds >= 0, not -1",
    ),
    "kill-no-time": (
        ["--kill", "2"],
        "--kill: '2' is not WHO@TIME (for example 2@8: agent 2 at t = 8 s)",
    ),
}


@pytest.mark.parametrize(("flags", "message"), SWARM_UP_CASES.values(), ids=SWARM_UP_CASES)
def test_swarm_up_refuses_bad_flags_before_starting(
    flags: list[str], message: str, nothing_starts: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    line = one_error(["swarm", "up", PAPER, *flags], capsys)
    assert line == f"hobs: error: {message}"
    assert nothing_starts == []


# --- hobs plant / agent / record ----------------------------------------------------------

PROCESSES = {
    "plant": ["plant", PAPER],
    "agent": ["agent", PAPER, "--id", "1"],
    "record": ["record", PAPER, "--out", "unused"],
}
PROCESS_CASES = {
    "speed-nan": (["--speed", "nan"], f"--speed: {SPEED} nan"),
    "speed-inf": (["--speed", "inf"], f"--speed: {SPEED} inf"),
    "swarm-empty": (["--swarm", ""], f"--swarm: {SWARM}"),
}


@pytest.mark.parametrize("process", PROCESSES)
@pytest.mark.parametrize(("flags", "message"), PROCESS_CASES.values(), ids=PROCESS_CASES)
def test_a_swarm_process_refuses_bad_flags_before_starting(
    process: str,
    flags: list[str],
    message: str,
    nothing_starts: list[str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    # --connect: no registry lookup, so the flag itself is what must be refused
    argv = [*PROCESSES[process], "--connect", "tcp/127.0.0.1:9", *flags]
    line = one_error(argv, capsys)
    assert line == f"hobs: error: {message}"
    assert nothing_starts == []


@pytest.mark.parametrize("ident", ["0", "4"])
def test_an_agent_that_is_not_in_the_config_starts_nothing(
    ident: str, nothing_starts: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["agent", PAPER, "--id", ident, "--connect", "tcp/127.0.0.1:9"]
    line = one_error(argv, capsys)
    assert line == f"hobs: error: --id: {ident} is not an agent (agents are 1..3)"
    assert nothing_starts == []


# --- hobs simulate ------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "0"])
def test_simulate_refuses_a_duration_that_is_not_a_positive_number(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    line = one_error(["simulate", PAPER, "--duration", value], capsys)
    assert line == f"hobs: error: --duration: {SECONDS} {value}"


@pytest.mark.parametrize(
    ("value", "why"),
    [
        (
            "0.5",
            "0.5 s is shorter than one event period (observer.T = 1 s): the run would have "
            "no event, so no estimate",
        ),
        ("1e9", "1e+09 s at observer.h = 0.001 s is 1e+12 samples; at most 1e+09 are supported"),
    ],
)
@pytest.mark.parametrize("command", [["simulate"], ["swarm", "up"], ["design"]])
def test_a_duration_without_an_event_or_beyond_the_samples_limit_is_refused(
    value: str, why: str, command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before, a run shorter than T ran and reported healthy agents as hung (a swarm) or
    no numbers without a word (the simulator); the limit named observer.h. From a flag the
    line names the flag, from the config its field (design takes no flag)."""
    if command == ["design"]:
        config = paper_with(tmp_path, "duration = 30.0", f"duration = {value}")
        assert one_error(["design", config], capsys) == f"hobs: error: run.duration: {why}"
    else:
        line = one_error([*command, PAPER, "--duration", value], capsys)
        assert line == f"hobs: error: --duration: {why}"


@pytest.mark.parametrize(
    ("value", "why"),
    [
        (-1, "must be a finite number of seconds > 0; it is -1"),
        (float("nan"), "must be a finite number of seconds > 0; it is nan"),
        (True, "must be a number of seconds; it is True"),
        ("5", "must be a number of seconds; it is '5'"),
        (
            0.5,
            "0.5 s is shorter than one event period (observer.T = 1 s): the run would have "
            "no event, so no estimate",
        ),
        (1e12, "1e+12 s at observer.h = 0.001 s is 1e+15 samples; at most 1e+09 are supported"),
    ],
)
def test_the_api_checks_a_duration_as_the_cli_does(value: object, why: str) -> None:
    """Before: a raw ValueError, OverflowError or MemoryError (7 TiB), or a silent 0 s run."""
    import hobs
    from hobs.errors import ConfigError

    design = hobs.design(PAPER)
    with pytest.raises(ConfigError) as caught:
        hobs.simulate(design, duration=value)  # type: ignore[arg-type]
    assert str(caught.value) == f"duration: {why}"


# --- the config: states that overflow, too many iterations ---------------------------------


def paper_with(tmp_path: Path, old: str, new: str) -> str:
    text = Path(PAPER).read_text()
    assert old in text
    path = tmp_path / "c.toml"
    path.write_text(text.replace(old, new))
    return str(path)


LIMIT_TAIL = "hobs supports no larger numbers, whose squares overflow float64"
CONFIG_CASES = {  # hobs design on each is in test_config_errors.py
    "x0-1e308": (
        ("x0 = [3, 2, 4, 1]", "x0 = [1e308, 0, 0, 0]"),
        f"system.x0: |x(t)| exceeds 1e+150 by t = 0 s: {LIMIT_TAIL}",
    ),
    "q-1e9": (
        ("q = 45 ", "q = 1000000000 "),
        "observer.q: 1000000000 iterations per event are more than the 10000 hobs supports",
    ),
}


@pytest.mark.parametrize("command", ["simulate", "check"])
@pytest.mark.parametrize(("edit", "message"), CONFIG_CASES.values(), ids=CONFIG_CASES)
def test_a_config_beyond_the_limits_is_refused_up_front(
    command: str,
    edit: tuple[str, str],
    message: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    started = time.perf_counter()
    line = one_error([command, paper_with(tmp_path, *edit)], capsys)
    assert line.startswith(f"hobs: error: {message}"), line
    assert time.perf_counter() - started < 10


def test_swarm_up_refuses_an_overflowing_state_before_starting(
    tmp_path: Path, nothing_starts: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """A lockstep swarm on ``x0 = 1e308`` hung (the plant's truth is not finite)."""
    config = paper_with(tmp_path, "x0 = [3, 2, 4, 1]", "x0 = [1e308, 0, 0, 0]")
    line = one_error(["swarm", "up", config, "--mode", "lockstep"], capsys)
    assert line == f"hobs: error: system.x0: |x(t)| exceeds 1e+150 by t = 0 s: {LIMIT_TAIL}"
    assert nothing_starts == []


def test_a_state_just_below_the_limit_runs(tmp_path: Path, capsys) -> None:
    config = paper_with(tmp_path, "x0 = [3, 2, 4, 1]", "x0 = [3e145, 2e145, 4e145, 1e145]")
    assert main(["simulate", config, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["final_relative_error"] < 1e-9


def test_the_simulator_reports_a_run_that_overflows_instead_of_nulls() -> None:
    """What the up-front check cannot see (here a design changed after it) is an error."""
    design = example("paper")
    design = design.replace(x0=np.full(4, 1e300))
    from hobs.sim.simulator import simulate

    with pytest.raises(HobsError, match=r"^simulation: \|x\(t\)\| exceeds 1e\+150 by t = 1 s"):
        simulate(design)


# --- large plants -------------------------------------------------------------------------


def oscillators(n: int, m: int, single_output: bool = False) -> str:
    """``n/2`` slightly unstable oscillators at 1, 1.02, 1.04, ... rad/s; agent ``i`` senses the
    first coordinate of every oscillator ``b`` with ``b % m != i`` (one output each, or their
    sum as one output), so no agent sees everything and any ``m - 1`` see it jointly."""
    A = np.zeros((n, n))
    for k in range(0, n - 1, 2):
        w = 1 + 0.01 * k
        A[k : k + 2, k : k + 2] = [[0.01, w], [-w, 0.01]]
    rows = ["[" + ", ".join(f"{v:g}" for v in row) + "]" for row in A]
    lines = [
        f'name = "big{n}"',
        "[system]",
        f"A = [{', '.join(rows)}]",
        f"x0 = [{', '.join(['1'] * n)}]",
    ]
    for i in range(m):
        seen = [k for k in range(0, n, 2) if (k // 2) % m != i]
        C = np.zeros((len(seen), n))
        C[np.arange(len(seen)), seen] = 1.0
        if single_output:
            C = C.sum(axis=0, keepdims=True)
        lines += [
            "[[agents]]",
            "C = [" + ", ".join("[" + ", ".join(f"{v:g}" for v in r) + "]" for r in C) + "]",
        ]
    everyone = list(range(1, m + 1))
    lines += [
        "[observer]",
        "T = 1.0",
        "tau = 0.5",
        "q = 30",
        "h = 0.01",
        "[graph]",
        f"neighbors = {[everyone] * m}",
        "[run]",
        "duration = 5.0",
    ]
    return "\n".join(lines) + "\n"


def test_a_plant_of_200_states_designs(tmp_path: Path, capsys) -> None:
    """Four agents, each seeing 75 of the 100 oscillators: a Riccati gain per agent."""
    path = tmp_path / "big200.toml"
    path.write_text(oscillators(200, 4))
    status = main(["design", str(path), "--json"])  # how long: bench/bench_simulator.py
    out, err = capsys.readouterr()
    assert status == 0, err
    report = json.loads(out)
    assert report["n"] == 200 and [a["n_i"] for a in report["agents"]] == [150] * 4
    assert all(a["K_source"] == "riccati" and a["rate"] >= 2.0 for a in report["agents"])
    assert report["contraction"] is not None and report["contraction"] < 1


def test_a_plant_seen_through_one_output_per_agent_is_refused(tmp_path: Path, capsys) -> None:
    """One output cannot observe 75 oscillators of close frequencies in float64."""
    path = tmp_path / "big200.toml"
    path.write_text(oscillators(200, 4, single_output=True))
    started = time.perf_counter()
    line = one_error(["design", str(path)], capsys)
    assert line == (
        "hobs: error: agents[1].K: no local observer decaying at omega = 2 could be computed: "
        "(Cbar_1, Abar_1) is too weakly observable for float64 (150 states seen through "
        "1 output); give agents[1].K, or let agent 1 sense more outputs"
    )
    assert time.perf_counter() - started < 30


LARGE = (
    "system.A: n = {n} states is more than the 300 hobs supports "
    "(the design's work grows as n^3: about 25 s at n = 300)"
)


def test_the_size_limit(tmp_path: Path, capsys) -> None:
    path = tmp_path / "big301.toml"
    path.write_text(oscillators(301, 3))
    line = one_error(["design", str(path)], capsys)
    assert line == "hobs: error: " + LARGE.format(n=301)


def test_a_huge_plant_is_refused_quickly(tmp_path: Path, nothing_starts: list[str], capsys) -> None:
    """n = 2000: 12 MB of TOML, which takes tomllib half a minute to read, refused in a few s."""
    n = 2000
    row = "[" + ", ".join(["0"] * n) + "]"
    one = "[" + ", ".join(["1"] + ["0"] * (n - 1)) + "]"
    text = (
        f'name = "huge"\n[system]\nA = [{", ".join([row] * n)}]\n'
        f"[[agents]]\nC = [{one}]\n"
        "[observer]\nT = 1.0\ntau = 0.5\nq = 30\n[graph]\nneighbors = [[1]]\n"
    )
    path = tmp_path / "huge.toml"
    path.write_text(text)
    for command in (["design"], ["check"], ["simulate"], ["swarm", "up"]):
        started = time.perf_counter()
        line = one_error([*command, str(path)], capsys)
        assert line == "hobs: error: " + LARGE.format(n=n)
        assert time.perf_counter() - started < 5
    assert nothing_starts == []


def test_large_n_bounds_rho_within_its_budget() -> None:
    """Past its work budget ``rho`` is a certified upper bound, and says why: at most the
    largest norm of two different projections side by side."""
    from hobs.core import theory

    rng = np.random.default_rng(1)
    n = 400
    Ps = []
    for _ in range(3):
        u = np.linalg.qr(rng.standard_normal((n, n // 10)))[0]
        Ps.append(u @ u.T)
    started = time.perf_counter()
    value, method = theory.rho(Ps)
    assert time.perf_counter() - started < 20
    pairs = max(np.linalg.norm(P @ Q, 2) for P in Ps for Q in Ps if P is not Q)
    assert value == pytest.approx(pairs) and value < 1
    assert method == (
        "upper bound (branch and bound stopped after 13 products, all that n = 400 affords)"
    )
    assert math.isfinite(value)


def test_a_config_given_for_a_deployment_file_is_named_as_such(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """It said 'name: unknown field (check its spelling against the README's config
    format)': the first key a deployment file does not have."""
    assert one_error(["lab", PAPER], capsys) == (
        f"hobs: error: {PAPER}: is a hobs config (it has [system] and [[agents]]), not a "
        "deployment file (hosts and where each member runs: see the README's 'Several hosts')"
    )
