"""Every bad config is one line on stderr naming the field and the reason, and exit status 2.

Each case starts from a copy of ``examples/paper.toml`` (3 agents, n = 4) read into a dict,
changes one thing, writes the result back as TOML into ``tmp_path`` and runs
``hobs design`` on it: in-process through ``hobs.cli.main`` for speed, and for a few cases
as a real subprocess, to show that the installed command behaves the same.
"""

from __future__ import annotations

import copy
import json
import math
import re
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hobs.cli import main

PAPER = Path(__file__).resolve().parent.parent / "examples" / "paper.toml"
PAPER_DATA: dict[str, Any] = tomllib.loads(PAPER.read_text())

# A disconnected graph for the 3 agents: agent 3 is nobody's neighbour but its own.
DISCONNECTED = [[1, 2], [1, 2], [2, 3]]
CONNECTED = PAPER_DATA["graph"]["neighbors"]


# --- a small TOML writer (no tomli_w here) -------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(key: str) -> str:
    return key if _BARE_KEY.match(key) else json.dumps(key)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are valid in a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(data: dict[str, Any], prefix: str, lines: list[str]) -> None:
    for k, v in data.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in data.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, dict):
            lines += ["", f"[{name}]"]
            _table(v, name, lines)
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]"]
                _table(item, name, lines)


def toml_dumps(data: dict[str, Any]) -> str:
    lines: list[str] = []
    _table(data, "", lines)
    return "\n".join(lines) + "\n"


def test_toml_writer_round_trips_the_paper_config() -> None:
    data = copy.deepcopy(PAPER_DATA)
    data["system"]["A"][0][0] = math.nan
    data["system"]["x0"][0] = -math.inf
    data["system"]["disturbance"] = {"kind": "cos", "amplitude": 1.0}
    data["graph"] = {"schedule": [{"at": 0.0, "neighbors": CONNECTED}]}
    back = tomllib.loads(toml_dumps(data))
    assert math.isnan(back["system"]["A"][0][0])
    back["system"]["A"][0][0] = data["system"]["A"][0][0] = 0.0
    assert back == data


# --- building the bad configs -----------------------------------------------------------

Mutation = Callable[[dict[str, Any]], None]


def _steps(path: str) -> list[str | int]:
    """``"agents[2].K"`` -> ``["agents", 1, "K"]``: positions count from 1, like hobs's fields."""
    out: list[str | int] = []
    for part in path.split("."):
        name, *indices = re.split(r"\[", part)
        out.append(name)
        out += [int(i.rstrip("]")) - 1 for i in indices]
    return out


def _parent(data: dict[str, Any], path: str) -> tuple[Any, str | int]:
    *head, last = _steps(path)
    node: Any = data
    for step in head:
        node = node[step]
    return node, last


def set_(path: str, value: Any) -> Mutation:
    def mutate(data: dict[str, Any]) -> None:
        node, last = _parent(data, path)
        node[last] = copy.deepcopy(value)

    return mutate


def drop(path: str) -> Mutation:
    def mutate(data: dict[str, Any]) -> None:
        node, last = _parent(data, path)
        del node[last]

    return mutate


def rename(path: str, new: str) -> Mutation:
    def mutate(data: dict[str, Any]) -> None:
        node, last = _parent(data, path)
        node[new] = node.pop(last)

    return mutate


def bad_config(tmp_path: Path, *mutations: Mutation) -> Path:
    data = copy.deepcopy(PAPER_DATA)
    for mutate in mutations:
        mutate(data)
    path = tmp_path / "bad.toml"
    path.write_text(toml_dumps(data))
    return path


def run_design(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    status = main(["design", str(path)])
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_error(status: int, out: str, err: str, field: str, *reasons: str) -> None:
    """Exit status 2, nothing on stdout, one line ``hobs: error: FIELD: REASON`` on stderr."""
    assert "Traceback" not in err, err
    assert status == 2, err
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), err
    assert err.endswith("\n")
    line = lines[0]
    assert line.startswith(f"hobs: error: {field}: "), line
    for reason in reasons:
        assert reason in line, line


# --- cases: (mutations, field, reason fragments) ----------------------------------------

CASES: dict[str, tuple[list[Mutation], str, tuple[str, ...]]] = {
    # shapes
    "A-not-square": (
        [set_("system.A", [[0, 0.4, 0], [0, 0, 0], [0, 0, 0], [0, 0, -2]])],
        "system.A",
        ("must be square", "4 x 3"),
    ),
    "A-ragged": (
        [set_("system.A[2]", [0, 0, 0])],
        "system.A",
        ("row 2 has 3 entries", "row 1 has 4"),
    ),
    "A-empty": ([set_("system.A", [])], "system.A", ("is empty",)),
    "x0-wrong-length": (
        [set_("system.x0", [3, 2, 4])],
        "system.x0",
        ("has 3 entries", "expected n", "= 4"),
    ),
    "C-wrong-columns": (
        [set_("agents[3].C", [[0, 0, 1]])],
        "agents[3].C",
        ("has 3 columns", "expected n = 4"),
    ),
    "C-empty": ([set_("agents[2].C", [])], "agents[2].C", ("is empty",)),
    "K-wrong-shape": (
        [set_("agents[2].K", [[-2, 0]])],
        "agents[2].K",
        ("is 1 x 2", "expected n_2 x s_2 = 1 x 1"),
    ),
    "w0-wrong-length": (
        [set_("agents[1].w0", [2])],
        "agents[1].w0",
        ("has 1 entry;", "expected n_1", "= 2"),
    ),
    "xhat0-wrong-length": (
        [set_("agents[2].xhat0", [-4, -4, -4])],
        "agents[2].xhat0",
        ("has 3 entries", "expected n", "= 4"),
    ),
    "L-wrong-columns": (
        [set_("agents[1].L", [[0, 1, 0], [1, 0, 0]])],
        "agents[1].L",
        ("has 3 columns", "expected n = 4"),
    ),
    "L-wrong-rows": (
        [set_("agents[1].L", [[0, 1, 0, 0]])],
        "agents[1].L",
        ("has 1 rows", "n_1 = 2 rows"),
    ),
    "L-dependent-rows": (
        [set_("agents[1].L", [[0, 1, 0, 0], [0, 2, 0, 0]])],
        "agents[1].L",
        ("has rank 1", "must be independent"),
    ),
    # non-finite numbers
    "A-nan": ([set_("system.A[3][2]", math.nan)], "system.A[3][2]", ("finite number",)),
    "C-inf": ([set_("agents[3].C[1][3]", math.inf)], "agents[3].C[1][3]", ("finite number",)),
    "x0-minus-inf": ([set_("system.x0[1]", -math.inf)], "system.x0[1]", ("finite number",)),
    "A-bool": ([set_("system.A[1][2]", True)], "system.A[1][2]", ("must be a number",)),
    # the mathematics
    "C-zero": (
        [set_("agents[2].C", [[0, 0, 0, 0]])],
        "agents[2].C",
        ("is zero", "must sense something"),
    ),
    "not-jointly-observable-x4": (
        # x4 no longer drives x3 (A[3][4] = 0) and agent 3 senses x3 alone: x4 is unseen
        [set_("system.A[3][4]", 0), set_("agents[3].C", [[0, 0, 1, 0]])],
        "agents",
        ("not jointly observable", "no agent sees the direction [0, 0, 0, 1] of x"),
    ),
    "not-jointly-observable-x3-x4": (
        # agent 3 senses what agent 1 does: nobody sees the (x3, x4) oscillator
        [set_("agents[3].C", [[1, 0, 0, 0]])],
        "agents",
        ("not jointly observable", "directions", "[0, 0, 0, 1]", "[0, 0, 1, 0]"),
    ),
    "L-wrong-kernel": (
        [set_("agents[1].L", [[0, 1, 0, 0], [0, 0, 1, 0]])],
        "agents[1].L",
        ("kernel is not the unobservable space of (C_1, A)",),
    ),
    "K-unstable": (
        [set_("agents[2].K", [[2]])],
        "agents[2].K",
        ("Abar_2 + K_2 Cbar_2 is not stable", "eigenvalues are 2"),
    ),
    "G-spectrum-too-large": (
        [set_("agents[1].G", [[2, 0], [0, 2]])],
        "agents[1].G",
        ("must lie in (0, 1]",),
    ),
    # graphs
    "graph-not-strongly-connected": (
        [set_("graph.neighbors", DISCONNECTED)],
        "graph.neighbors",
        ("not strongly connected", "information from agent 3 never reaches agents 1, 2"),
    ),
    "schedule-not-strongly-connected": (
        [
            set_(
                "graph",
                {
                    "schedule": [
                        {"at": 0.0, "neighbors": CONNECTED},
                        {"at": 5.0, "neighbors": DISCONNECTED},
                    ]
                },
            )
        ],
        "graph.schedule[2].neighbors",
        ("t = 5", "not strongly connected", "information from agent 3 never reaches agents 1, 2"),
    ),
    "neighbor-label-too-large": (
        [set_("graph.neighbors[2]", [1, 2, 4])],
        "graph.neighbors[2]",
        ("4 is not an agent label", "1..3"),
    ),
    "neighbor-label-zero": (
        [set_("graph.neighbors[3]", [0, 3])],
        "graph.neighbors[3]",
        ("0 is not an agent label", "1..3"),
    ),
    "wrong-number-of-neighbor-lists": (
        [set_("graph.neighbors", [[1, 2], [1, 2]])],
        "graph.neighbors",
        ("has 2 lists", "expected one per agent (3)"),
    ),
    "schedule-not-starting-at-0": (
        [set_("graph", {"schedule": [{"at": 1.0, "neighbors": CONNECTED}]})],
        "graph.schedule[1].at",
        ("must start at 0", "starts at 1"),
    ),
    "schedule-times-not-increasing": (
        [
            set_(
                "graph",
                {
                    "schedule": [
                        {"at": 0.0, "neighbors": CONNECTED},
                        {"at": 5.0, "neighbors": CONNECTED},
                        {"at": 3.0, "neighbors": CONNECTED},
                    ]
                },
            )
        ],
        "graph.schedule[3].at",
        ("= 3 must be later than the entry before (5)",),
    ),
    "schedule-empty": ([set_("graph", {"schedule": []})], "graph.schedule", ("is empty",)),
    "neighbors-and-schedule": (
        [set_("graph.schedule", [{"at": 0.0, "neighbors": CONNECTED}])],
        "graph",
        ("exactly one of graph.neighbors, graph.schedule or graph.random", "neighbors, schedule"),
    ),
    "neighbors-and-random": (
        [set_("graph.random", {"switch_every": 1.0})],
        "graph",
        ("exactly one of", "neighbors, random"),
    ),
    "no-graph-given": ([set_("graph", {})], "graph", ("exactly one of",)),
    "arc-probability-above-1": (
        [set_("graph", {"random": {"switch_every": 1.0, "arc_probability": 2.0}})],
        "graph.random.arc_probability",
        ("less than or equal to 1",),
    ),
    # timing
    "tau-equal-T": (
        [set_("observer.tau", 1.0)],
        "observer.tau",
        ("must be smaller than T = 1", "it is 1"),
    ),
    "tau-above-T": (
        [set_("observer.tau", 1.5)],
        "observer.tau",
        ("must be smaller than T = 1", "it is 1.5"),
    ),
    "q-zero": ([set_("observer.q", 0)], "observer.q", ("greater than or equal to 1",)),
    "q-not-integer": ([set_("observer.q", 4.5)], "observer.q", ("valid integer", "fractional")),
    "T-not-multiple-of-h": (
        [set_("observer.h", 0.003)],
        "observer.T",
        ("= 1 is not a whole multiple of observer.h = 0.003", "333.333 samples"),
    ),
    "tau-not-multiple-of-h": (
        [set_("observer.h", 0.002), set_("observer.tau", 0.501)],
        "observer.tau",
        ("= 0.501 is not a whole multiple of observer.h = 0.002",),
    ),
    "h-negative": ([set_("observer.h", -0.001)], "observer.h", ("greater than 0",)),
    # the schema
    "unknown-field": (
        [set_("observer.tua", 0.5)],
        "observer.tua",
        ("unknown field (did you mean 'tau'?)",),
    ),
    "unknown-field-like-no-other": (
        [set_("observer.zzz", 0.5)],
        "observer.zzz",
        ("unknown field", "check its spelling"),
    ),
    "missing-required-field": (
        [drop("observer.q")],
        "observer.q",
        ("required field is missing",),
    ),
    "bad-swarm-name": (
        [set_("name", "bad name!")],
        "name",
        ("must be 1 to 64 letters, digits, '-' or '_'",),
    ),
    "no-agents": ([set_("agents", [])], "agents", ("at least 1 item",)),
    "A-not-a-matrix": ([set_("system.A", 5)], "system.A", ("valid list",)),
    "A-entry-a-string": (
        [set_("system.A[4][4]", "x")],
        "system.A[4][4]",
        ("valid number",),
    ),
    "disturbance-without-b": (
        [set_("system.disturbance", {"kind": "cos", "amplitude": 1.0, "frequency": 1.0})],
        "system.disturbance",
        ("needs system.b",),
    ),
    "disturbance-unknown-kind": (
        [set_("system.b", [1, 0, 0, 0]), set_("system.disturbance", {"kind": "square"})],
        "system.disturbance.kind",
        ("'cos', 'sin', 'step' or 'none'",),
    ),
    "noise-negative-std": (
        [set_("system.noise", {"std": -1.0})],
        "system.noise.std",
        ("greater than or equal to 0",),
    ),
    # numbers float64 cannot carry through the run (squared norms must stay finite)
    "x0-overflows": (
        [set_("system.x0", [1e308, 0, 0, 0])],
        "system.x0",
        ("|x(t)| exceeds 1e+150 by t = 0 s", "whose squares overflow float64"),
    ),
    "x0-grows-past-the-limit": (
        # x3, x4 grow at 0.1/s: 1e149 reaches 1e150 after about ln(10)/0.1 = 23 s
        [set_("system.x0", [0, 0, 1e149, 0])],
        "system.x0",
        ("|x(t)| exceeds 1e+150 by t = 2",),
    ),
    "disturbance-drives-past-the-limit": (
        [
            set_("system.b", [1, 1, 1, 1]),
            set_("system.disturbance", {"kind": "step", "amplitude": 1e300}),
        ],
        "system.disturbance.amplitude",
        ("|x(t)| exceeds 1e+150 by t = 0",),
    ),
    "xhat0-overflows": (
        [set_("agents[2].xhat0", [1e300, 0, 0, 0])],
        "agents[2].xhat0",
        ("|x_2(t)| exceeds 1e+150 by t = 0 s",),
    ),
    "xhat0-grows-past-the-limit-before-the-first-event": (
        [set_("agents[3].xhat0", [0, 0, 0, 9.9e149])],
        "agents[3].xhat0",
        ("|x_3(t)| exceeds 1e+150 by t = 0.",),
    ),
    "w0-overflows": (
        [set_("agents[1].w0", [1e300, 4])],
        "agents[1].w0",
        ("|w_1(t)| exceeds 1e+150 by t = 0 s",),
    ),
    "noise-overflows": (
        [set_("system.noise", {"std": 1e300})],
        "system.noise.std",
        ("1e+300 exceeds 1e+150", "whose squares overflow float64"),
    ),
    "q-too-many-iterations": (
        [set_("observer.q", 1_000_000_000)],
        "observer.q",
        ("1000000000 iterations per event are more than the 10000 hobs supports",),
    ),
}


@pytest.mark.parametrize(("mutations", "field", "reasons"), CASES.values(), ids=CASES.keys())
def test_bad_config(
    mutations: list[Mutation],
    field: str,
    reasons: tuple[str, ...],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = bad_config(tmp_path, *mutations)
    assert_one_error(*run_design(path, capsys), field, *reasons)


def test_misspelt_field_names_the_misspelling(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Not also "observer.tau: required field is missing": the misspelling is that field."""
    path = bad_config(tmp_path, rename("observer.tau", "tua"))
    status, out, err = run_design(path, capsys)
    assert_one_error(status, out, err, "observer.tua", "unknown field")
    assert err == "hobs: error: observer.tua: unknown field (did you mean 'tau'?)\n"


def _keys(data: Any, at: str = "") -> list[str]:
    """Every key of ``data`` as a path ``_steps`` reads (``agents[2].C``)."""
    out = []
    for key, value in data.items():
        path = f"{at}.{key}" if at else key
        out.append(path)
        if isinstance(value, dict):
            out += _keys(value, path)
        elif _is_table_array(value):
            for i, item in enumerate(value, start=1):
                out += _keys(item, f"{path}[{i}]")
    return out


WITH_LINKS_AND_FAULTS = {
    **PAPER_DATA,
    "network": {"drop": 0.1, "links": [{"from": 1, "to": 2, "delay": 0.01}]},
    "faults": [
        {"at": 4.0, "kill": 2},
        {"at": 6.0, "partition": [[1], [2, 3]], "until": 8.0},
        {"at": 6.5, "kill_router": 0},
        {"at": 7.0, "topology": "set", "agent": 2, "neighbors": [1, 2], "effective": 9.0},
        {"at": 7.5, "topology": "add", "agent": 3, "force": True},
    ],
}


@pytest.mark.parametrize("key", _keys(WITH_LINKS_AND_FAULTS))
def test_every_misspelt_key_is_named_with_the_key_it_is_closest_to(
    key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Any key of a config, with its last letter doubled, is one line naming the right key."""
    *_, last = key.split(".")
    name = re.sub(r"\[.*", "", last)
    where = key.removesuffix(name).rstrip(".")
    typo = name + name[-1]
    data = copy.deepcopy(WITH_LINKS_AND_FAULTS)
    rename(key, typo)(data)
    path = tmp_path / "typo.toml"
    path.write_text(toml_dumps(data))
    field = f"{where}.{typo}" if where else typo
    assert run_design(path, capsys) == (
        2,
        "",
        f"hobs: error: {field}: unknown field (did you mean {name!r}?)\n",
    )


def test_every_problem_is_listed_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A misspelt key, a wrong type and a missing field: three lines under one heading."""
    path = bad_config(
        tmp_path, rename("observer.tau", "tua"), set_("system.x0[2]", "two"), drop("observer.q")
    )
    status, out, err = run_design(path, capsys)
    assert (status, out) == (2, "")
    assert err.splitlines() == [
        f"hobs: error: 3 problems in {path}:",
        "  observer.tua: unknown field (did you mean 'tau'?)",
        "  system.x0[2]: Input should be a valid number, unable to parse string as a number",
        "  observer.q: required field is missing",
    ]


def test_the_api_gets_every_problem_too() -> None:
    from hobs import config

    data = copy.deepcopy(PAPER_DATA)
    data["observr"] = data.pop("observer")
    data["graph"]["neighbors"] = "all"
    with pytest.raises(config.ConfigError) as caught:
        config.parse(data)
    assert isinstance(caught.value, config.ConfigProblems)
    assert caught.value.problems == (
        ("observr", "unknown field (did you mean 'observer'?)"),
        ("graph.neighbors", "Input should be a valid list"),
    )
    assert (caught.value.field, caught.value.reason) == caught.value.problems[0]
    assert str(caught.value).splitlines()[0] == "2 problems in the config:"


def test_long_event_period_does_not_crash(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """zeta T = 800 overflows e^{zeta T}: the factor is reported infinite, not a crash (a
    large zeta from a nilpotent block: the state itself grows only linearly)."""
    A = [[0, 400.0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 2], [0, 0, -2, 0.2]]
    path = bad_config(tmp_path, set_("system.A", A), set_("observer.T", 4.0))
    status, _, err = run_design(path, capsys)
    assert "Traceback" not in err
    assert status == 0


# --- files that are not configs -----------------------------------------------------------


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "nope.toml"
    assert_one_error(*run_design(path, capsys), str(path), "no such file")


def test_not_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "broken.toml"
    path.write_text(PAPER.read_text().replace("x0 = [3, 2, 4, 1]", "x0 = [3, 2, 4, 1"))
    assert_one_error(*run_design(path, capsys), str(path), "not valid TOML")


def test_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "dir.toml"
    path.mkdir()
    assert_one_error(*run_design(path, capsys), str(path), "is a directory")


def test_binary_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00\x81 binary")
    assert_one_error(*run_design(path, capsys), str(path), "is not a text file")


# --- the real command -------------------------------------------------------------------


def run_command(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hobs", "design", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    "case", ["schedule-not-strongly-connected", "K-unstable", "A-nan", "unknown-field"]
)
def test_real_command(case: str, tmp_path: Path) -> None:
    mutations, field, reasons = CASES[case]
    path = bad_config(tmp_path, *mutations)
    done = run_command(path)
    assert_one_error(done.returncode, done.stdout, done.stderr, field, *reasons)


def test_real_command_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    done = run_command(path)
    assert_one_error(done.returncode, done.stdout, done.stderr, str(path), "no such file")


def test_real_command_lists_every_problem(tmp_path: Path) -> None:
    path = bad_config(tmp_path, rename("observer.tau", "tua"), drop("observer.q"))
    done = run_command(path)
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == (
        f"hobs: error: 2 problems in {path}:\n"
        "  observer.tua: unknown field (did you mean 'tau'?)\n"
        "  observer.q: required field is missing\n"
    )


def no_swarm_may_start(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``swarm up`` fails the test if it gets as far as starting a swarm (its registry in
    ``tmp_path/registry``)."""
    import hobs.cli.swarm_cmd

    def no_swarm(coroutine: Any) -> None:
        coroutine.close()
        raise AssertionError("swarm up started a swarm")

    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))
    monkeypatch.setattr(hobs.cli.swarm_cmd.asyncio, "run", no_swarm)


# --- [[faults]] are checked by every command that reads a config --------------------------

RESILIENT4 = PAPER.parent / "resilient4.toml"
KILL_9 = (
    "hobs: error: faults[1].kill: '9' is not an agent (agents are 1..4) nor plant, topology, "
    "recorder or router/N"
)


@pytest.mark.parametrize(
    ("fault", "line"),
    [
        ("at = 5.0\nkill = 9", KILL_9),
        (
            "at = 5.0\npartition = [[1, 2], [3, 5]]\nuntil = 6.0",
            "hobs: error: faults[1].partition: 5 is not an agent (agents are 1..4)",
        ),
    ],
    ids=["kill-9", "partition-5"],
)
@pytest.mark.parametrize("command", [["design"], ["simulate"], ["swarm", "up"]], ids=" ".join)
def test_a_fault_on_a_missing_agent_fails_every_command_alike(
    command: list[str],
    fault: str,
    line: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``design`` and ``simulate`` run no faults, yet refuse what ``swarm up`` refuses."""
    no_swarm_may_start(monkeypatch, tmp_path)
    path = tmp_path / "faulty.toml"
    path.write_text(RESILIENT4.read_text() + f"\n[[faults]]\n{fault}\n")
    status = main([*command, str(path)])
    out, err = capsys.readouterr()
    assert (status, out, err) == (2, "", line + "\n")


# --- [[faults]]: routers and topology commands ---------------------------------------------

ONE_ACTION = (
    "give exactly one action: kill, restart, stop, cont (= agent), kill_router, restart_router, "
    "stop_router, cont_router (= router id), kill_plant, restart_plant, kill_topology, "
    "restart_topology, kill_recorder, restart_recorder (= true), partition, cut_host (= a host's "
    "name) or topology (= set, remove or add)"
)


@pytest.mark.parametrize(
    ("fault", "line"),
    [
        (
            {"topology": "set", "agent": 2},
            "faults[1].neighbors: required with topology = 'set' (the new N_i)",
        ),
        (
            {"topology": "remove", "agent": 2, "neighbors": [1, 2]},
            "faults[1].neighbors: only with topology = 'set'",
        ),
        (
            {"topology": "add"},
            "faults[1].agent: required with topology = 'add' (the agent it is about)",
        ),
        (
            {"topology": "remove", "agent": 4},
            "faults[1].agent: 4 is not an agent (agents are 1..3)",
        ),
        (
            {"topology": "set", "agent": 1, "neighbors": [1, 0]},
            "faults[1].neighbors: 0 is not an agent (agents are 1..3)",
        ),
        (
            {"topology": "add", "agent": 3, "effective": 6.0},
            "faults[1].effective: must be later than at = 6 s, not 6 s",
        ),
        (
            {"kill": 2, "effective": 9.0},
            "faults[1].effective: only with topology (when the command takes effect)",
        ),
        (
            {"kill": 2, "agent": 2},
            "faults[1].agent: only with topology (a command about that agent)",
        ),
        ({"restart": 2, "neighbors": [1]}, "faults[1].neighbors: only with topology (the new N_i)"),
        (
            {"kill": 2, "force": True},
            "faults[1].force: only with topology (apply even if not strongly connected)",
        ),
        (
            {"topology": "drop", "agent": 1},
            "faults[1].topology: Input should be 'set', 'remove' or 'add'",
        ),
        ({"kill_router": -1}, "faults[1].kill_router: Input should be greater than or equal to 0"),
        ({"restart_router": True}, "faults[1].restart_router: must be a number, not true or false"),
        ({"kill_router": 0, "kill": 2}, f"faults[1]: {ONE_ACTION} (found kill, kill_router)"),
        ({"cut_host": "robot1"}, "faults[1]: a cut needs until, later than at"),
        (
            {"cut_host": "robot 1", "until": 9.0},
            "faults[1].cut_host: String should match pattern '^[A-Za-z0-9_-]{1,32}$'",
        ),
    ],
    ids=[
        "set-without-neighbors",
        "neighbors-with-remove",
        "command-without-agent",
        "command-on-agent-4",
        "neighbor-0",
        "effective-not-after-at",
        "effective-without-command",
        "agent-without-command",
        "neighbors-without-command",
        "force-without-command",
        "unknown-command",
        "router-minus-1",
        "router-true",
        "router-0-is-an-action",
        "cut-without-until",
        "cut-of-a-bad-name",
    ],
)
def test_a_bad_router_fault_or_topology_command_is_one_line_naming_its_field(
    fault: dict[str, Any], line: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = bad_config(tmp_path, set_("faults", [{"at": 6.0, **fault}]))
    assert run_design(path, capsys) == (2, "", f"hobs: error: {line}\n")


def test_router_faults_and_topology_commands_are_named_as_not_simulated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The simulator runs no scripted fault: a router's, which changes no number in
    lockstep, and a topology command, which does, are both named as not run, as every other
    fault is; neither is refused there (whether the swarm has routers is swarm up's to say)."""
    faults = [
        {"at": 6.0, "topology": "set", "agent": 2, "neighbors": [1, 2], "effective": 9.0},
        {"at": 7.0, "kill_router": 0},
        {"at": 8.0, "restart_router": 0},
        {"at": 8.5, "topology": "remove", "agent": 3, "force": True},
    ]
    path = bad_config(tmp_path, set_("faults", faults))
    assert main(["simulate", str(path), "--json"]) == 0
    out, _err = capsys.readouterr()
    warnings = json.loads(out)["warnings"]
    assert [w["kind"] for w in warnings] == ["faults_not_simulated"]
    assert (
        "(topology set 2 --neighbors 1,2 --at 9 at t = 6 s, kill router/0 at t = 7 s, "
        "restart router/0 at t = 8 s, topology remove 3 --force at t = 8.5 s)"
    ) in warnings[0]["message"]


NO_ROUTERS = (
    "router/0 is not a member of this swarm: it has no routers (they come with --links hub, "
    "or router = true on a host of a deployment file)"
)


@pytest.mark.parametrize(
    ("args", "line"),
    [
        ((), f"faults[1].kill_router: {NO_ROUTERS}"),
        (("--links", "mesh"), f"faults[1].kill_router: {NO_ROUTERS}"),
        (
            ("--links", "hub", "--restart", "router/1@7"),
            "--restart: router/1 is not a member of this swarm: its only router is router/0",
        ),
    ],
    ids=["default", "mesh", "hub-router-1"],
)
def test_a_fault_on_a_router_the_swarm_lacks_fails_swarm_up_before_anything_is_made(
    args: tuple[str, ...],
    line: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Before, the swarm ran, and the fault was a warning that it was not carried out."""
    no_swarm_may_start(monkeypatch, tmp_path)
    path = tmp_path / "routers.toml"
    path.write_text(RESILIENT4.read_text() + "\n[[faults]]\nat = 5.0\nkill_router = 0\n")
    out = tmp_path / "run"
    status = main(["swarm", "up", str(path), "--out", str(out), *args])
    assert (status, *capsys.readouterr()) == (2, "", f"hobs: error: {line}\n")
    assert not out.exists() and not list((tmp_path / "registry").glob("*"))


# --- a q below Theorem 1's bound is only a warning -------------------------------------


def test_q_below_bound_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = bad_config(tmp_path, set_("observer.q", 20))
    status, out, err = run_design(path, capsys)
    assert status == 0, err
    assert "Traceback" not in err and "error" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("hobs: warning: observer.q = 20 ")
    assert "q > 44.99" in lines[0]
    assert "paper: n = 4 states, m = 3 agents" in out
    assert "q = 20" in out
    assert "Local observers" in out and "Theorem 1" in out


def test_unmodified_copy_is_valid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The baseline: the paper config, written back by ``toml_dumps``, designs cleanly."""
    status, out, err = run_design(bad_config(tmp_path), capsys)
    assert (status, err) == (0, "")
    assert "paper: n = 4 states, m = 3 agents" in out


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ('"later"', "observer.rejoin_listen: must be a number of seconds or \"auto\", not 'later'"),
        ("-2", "observer.rejoin_listen: must be a finite number of seconds >= 0, not -2"),
    ],
)
def test_rejoin_listen_is_seconds_or_auto(tmp_path, value, message) -> None:
    from hobs import config

    text = (PAPER.parent / "resilient4.toml").read_text()
    path = tmp_path / "c.toml"
    path.write_text(text.replace("omega = 2.0\n", f"omega = 2.0\nrejoin_listen = {value}\n"))
    with pytest.raises(config.ConfigError) as err:
        config.load(path)
    assert str(err.value) == message


@pytest.mark.parametrize(
    ("mode", "deploy", "line"),
    [
        (
            "lockstep",
            'launcher = "10.79.0.254"\n[[hosts]]\nname = "robot1"\naddress = "10.79.0.1"\n'
            'start = "netns"\nnetns = "r1"\nplant = true\ntopology = true\nrecorder = true\n'
            'agents = [1]\n[[hosts]]\nname = "robot2"\naddress = "10.79.0.2"\nstart = "netns"\n'
            'netns = "r2"\nagents = [2, 3, 4]\n',
            "faults[1].cut_host: lockstep cuts only a host of agents alone (an agent cut off is "
            "started again once its link is back; a plant, controller, recorder or router cut "
            "off would hold the run): 'robot1' has plant/0, topology/0, recorder/0; run it with "
            "--mode realtime",
        ),
        (
            "realtime",
            None,
            "faults[1].cut_host: 'robot1' is not a host to cut: the swarm runs on this machine "
            "alone (cut_host needs --deploy)",
        ),
        (
            "realtime",
            'launcher = "127.0.0.1"\n[[hosts]]\nname = "here"\naddress = "127.0.0.1"\n'
            "agents = [1, 2, 3, 4]\nplant = true\ntopology = true\nrecorder = true\n",
            "faults[1].cut_host: 'robot1' is not a host to cut: the deployment has no host with "
            "start = 'netns'",
        ),
    ],
    ids=["lockstep", "no-deployment", "no-namespace-host"],
)
def test_a_cut_of_a_host_the_swarm_lacks_fails_swarm_up_before_anything_is_made(
    mode: str,
    deploy: str | None,
    line: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    no_swarm_may_start(monkeypatch, tmp_path)
    path = tmp_path / "cut.toml"
    path.write_text(
        RESILIENT4.read_text() + '\n[[faults]]\nat = 5.0\ncut_host = "robot1"\nuntil = 8.0\n'
    )
    args = ["--mode", mode]
    if deploy is not None:
        (tmp_path / "deploy.toml").write_text(deploy)
        args += ["--deploy", str(tmp_path / "deploy.toml")]
    out = tmp_path / "run"
    status = main(["swarm", "up", str(path), "--out", str(out), *args])
    assert (status, *capsys.readouterr()) == (2, "", f"hobs: error: {line}\n")
    assert not out.exists() and not list((tmp_path / "registry").glob("*"))
