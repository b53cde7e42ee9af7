"""Looking inside a live swarm from the command line: ls, keys, echo, get, graph, watch."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
import zenoh

from hobs import config
from tests.conftest import EXAMPLES, UNTIMED_NICE
from tests.swarm import alive, swarm_up, wait_gone

pytestmark = pytest.mark.timeout(120)

CONFIG = EXAMPLES / "resilient4.toml"
MEMBERS = {"plant/0", "agent/1", "agent/2", "agent/3", "agent/4", "topology/0", "recorder/0"}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """resilient4 in realtime, long enough to outlast every test of this module."""
    with swarm_up(CONFIG, tmp_path_factory.mktemp("inspect"), "--duration", "600") as run:
        run.wait_ready()
        yield run


def cells(line: str) -> list[str]:
    """The cells of one row of a table as rich draws it."""
    return [c.strip() for c in line.strip().strip("│┃").split("│")]


def hobs(run, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return run.hobs(*args, "--swarm", run.name, timeout=timeout)


def json_of(result: subprocess.CompletedProcess):
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_ls_lists_every_process_with_its_pid(live) -> None:
    rows = json_of(hobs(live, "ls", "--json"))
    assert {f"{r['role']}/{r['id']}" for r in rows} == MEMBERS
    pids = live.pids()
    for r in rows:
        assert r["pid"] == pids[f"{r['role']}/{r['id']}"]
        assert r["host"] and r["uptime_s"] > 0
        if r["role"] == "agent":
            assert r["event"] >= 1 and 0 <= r["iteration"] <= 30
    table = live.hobs("ls").stdout  # one swarm running: --swarm may be left out
    for name in MEMBERS:
        role, ident = name.split("/")
        assert any(cells(line)[:2] == [role, ident] for line in table.splitlines()), table


def test_keys_shows_every_documented_key_that_is_in_use(live) -> None:
    """As the observer (the default) every key but the samples and the truth, which it
    may not read and which the listing names as hidden; the operator sees the truth."""
    space = json_of(hobs(live, "keys", "--json"))
    p = f"hobs/{live.name}"
    published = {row["key"]: row for row in space["publications"]}
    expected = {f"{p}/plant/clock"} | {f"{p}/agent/{i}/z/*/*" for i in range(1, 5)}
    expected |= {f"{p}/agent/{i}/estimate" for i in range(1, 5)} | {f"{p}/topology/graph"}
    assert expected <= set(published), sorted(published)
    assert not any("plant/y" in k or "truth" in k for k in published)
    assert {f"{p}/plant/y/*", f"{p}/plant/truth"} <= set(space["hidden"])
    operator = str(live.out / "creds" / "operator")
    seen = json_of(hobs(live, "keys", "plant/**", "--json", "--identity", operator))
    assert {r["key"] for r in seen["publications"]} == {f"{p}/plant/truth", f"{p}/plant/clock"}
    assert seen["hidden"] == [f"{p}/plant/y/*"]
    z = published[f"{p}/agent/1/z/*/*"]
    assert z["rate_hz"] > 0 and z["distinct_keys"] > 1  # the rate is the load's: not judged
    queryables = {q["key"] for q in space["queryables"]}
    assert {f"{p}/status/agent/{i}" for i in range(1, 5)} <= queryables
    assert {f"{p}/topology/graph", f"{p}/topology/command", f"{p}/control/launcher"} <= queryables
    assert f"{p}/agent/3/z/*/*" in queryables
    assert {f"{p}/alive/{m}" for m in MEMBERS} <= set(space["tokens"])
    tree = hobs(live, "keys", "agent/2/**").stdout
    assert "estimate" in tree and "queryable (agent/2)" in tree and "plant" not in tree


def test_echo_decodes_z_to_the_numbers_the_agent_reports(live) -> None:
    echo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hobs",
            "echo",
            "agent/1/z/**",
            "--json",
            "--count",
            "90",
            "--swarm",
            live.name,
        ],
        env=live.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        reported = []
        first = echo.stdout.readline()  # echo is subscribed: what agent 1 sends now, it sees
        for _ in range(4):
            reported.append(json_of(hobs(live, "get", "agent/1", "--json"))["last_z"])
        # the rest from the same buffered reader: communicate() would read the pipe itself and
        # lose what readline() has already buffered (a line or more, under load)
        out = first + echo.stdout.read()
        err = echo.stderr.read()
        echo.wait(timeout=30)
    finally:
        echo.kill()
    assert echo.returncode == 0, err
    shown = [json.loads(line) for line in out.splitlines()]
    seen = {(m["j"], m["k"]): m for m in shown}
    assert len(shown) == len(seen) == 90
    matched = [r for r in reported if (r["j"], r["k"]) in seen]
    assert matched, (reported, sorted(seen)[:3])
    for r in matched:
        message = seen[(r["j"], r["k"])]
        assert message["from"] == "agent/1" and message["kind"] == "z"
        assert message["z"] == r["z"]  # the same float64 numbers


def test_echo_prints_one_line_a_message_and_rates_with_hz(live) -> None:
    lines = hobs(live, "echo", "plant/clock", "--count", "3").stdout.splitlines()
    assert len(lines) == 3 and all(f"hobs/{live.name}/plant/clock" in line for line in lines)
    assert all(" k=" in line and " t=" in line for line in lines)
    rates = [
        json.loads(line)
        for line in hobs(
            live, "echo", "plant/**", "--hz", "--json", "--count", "2"
        ).stdout.splitlines()
    ]
    clock = [r["rate_hz"] for r in rates if r["key"].endswith("/plant/clock")]
    assert len(clock) == 2 and all(10 < r < 30 for r in clock)  # every 0.05 s


def test_get_shows_a_status_with_counts_timing_and_neighbours(live) -> None:
    deadline = time.monotonic() + 60  # an agent rejoining (in CI under load) is not in use
    while True:
        status = json_of(hobs(live, "get", "2", "--json"))
        whole = all(status["alive"].get(f"agent/{i}") for i in (1, 3, 4))
        if (whole and status["neighbors"] == [1, 2, 3, 4]) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert status["role"] == "agent" and status["id"] == 2
    assert status["neighbors"] == [1, 2, 3, 4]  # resilient4: N_2 = {1, 2, 3, 4}
    assert status["counts"]["z_received"] > 0
    # nothing malformed; a z of an event already over is ``stale`` (once, in CI under load)
    assert set(status["rejected"]) <= {"stale"}, status["rejected"]
    assert {"p50", "p99"} <= set(status["iteration_period_s"])
    assert all(status["alive"][f"agent/{i}"] for i in (1, 3, 4))
    text = hobs(live, "get", "agent/2").stdout
    for field in ("neighbours in use", "iteration period", "rejected", "alive"):
        assert field in text
    plant = json_of(hobs(live, "get", "plant", "--json"))
    assert plant["role"] == "plant" and plant["sample"] > 0


def test_graph_is_the_config_s_and_draws(live, tmp_path) -> None:
    """The config's neighbour lists, nobody dead; on a loaded machine an agent frozen past
    the lease is taken out and put back (versions 2 and 3 of the same lists): waited for."""
    png = tmp_path / "graph.png"
    expected = [sorted(n) for n in config.load(CONFIG).graph.neighbors]
    deadline = time.monotonic() + 60
    while True:
        graph = json_of(hobs(live, "graph", "--json", "--plot", str(png)))
        lists = [graph["neighbors"][str(i)] for i in range(1, 5)]
        if (lists == expected and not graph["dead"]) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert lists == expected and graph["dead"] == [] and graph["version"] >= 1
    assert png.stat().st_size > 5_000


def test_graph_plot_to_where_it_cannot_write_is_one_line(live, tmp_path) -> None:
    """Before: a PIL traceback for a missing directory; a hidden '.png' written inside a
    directory given as the file, and 'wrote DIR/'."""
    missing = hobs(live, "graph", "--plot", str(tmp_path / "no" / "graph.png"))
    assert (missing.returncode, missing.stderr) == (
        2,
        f"hobs: error: --plot: cannot write {tmp_path / 'no' / 'graph.png'}: No such file or "
        "directory\n",
    )
    for place in (str(tmp_path), f"{tmp_path}/"):
        into = hobs(live, "graph", "--plot", place)
        assert (into.returncode, into.stderr) == (
            2,
            f"hobs: error: --plot: {place} is a directory; give the PNG file to write\n",
        )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.untimed
def test_commands_against_no_swarm_are_one_line_with_status_2_and_do_not_hang(tmp_path) -> None:
    from hobs.node.session import endpoint, free_ports

    env = {**os.environ, "HOBS_RUNTIME_DIR": str(tmp_path / "registry")}

    def hobs_(*args: str) -> subprocess.CompletedProcess:
        command = ["nice", "-n", str(UNTIMED_NICE), sys.executable, "-m", "hobs", *args]
        return subprocess.run(command, capture_output=True, text=True, env=env, timeout=30)

    result = hobs_("ls", "--swarm", "nosuch")
    assert result.returncode == 2 and result.stderr == (
        "hobs: error: no swarm named 'nosuch' is running here (running: none)\n"
    )
    nowhere = endpoint(free_ports(1)[0])
    for command in ("ls", "keys", "get plant", "graph"):
        started = time.monotonic()
        result = hobs_(*command.split(), "--swarm", "ghost", "--connect", nowhere, "--timeout", "1")
        assert result.returncode == 2 and result.stderr.startswith("hobs: error:"), result.stderr
        assert result.stderr.count("\n") == 1, result.stderr
        # ended by its own 1 s timeout, not the default 3 s nor a hang (under load the
        # interpreter's start alone took seconds)
        assert time.monotonic() - started < 20, command


def test_errors_are_one_line_with_status_2_and_nothing_hangs(live) -> None:
    cases = [
        (
            ["echo", "agent//z", "--swarm", live.name],
            "KEYEXPR: 'agent//z' is not a valid key expression (empty chunks are forbidden",
        ),
        (["echo", "agent/#", "--swarm", live.name], "(`#` and `?` are forbidden characters)"),
        (["get", "agent/x", "--swarm", live.name], "KEY: 'agent/x' names no process"),
        (  # at once, not after the timeout (as hobs swarm kill 9)
            ["get", "9", "--swarm", live.name],
            f"KEY: '9' is not an agent of swarm {live.name!r} (agents are 1..4)",
        ),
        (["keys", "--window", "0", "--swarm", live.name], "--window: must be positive"),
    ]
    for args, message in cases:
        result = live.hobs(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    outside = live.hobs("echo", "nothing/here", "--swarm", live.name, "--timeout", "1")
    assert outside.returncode == 2 and outside.stderr == (
        "hobs: error: refused by the swarm's access policy: nothing/here is not a key of the "
        "swarm that anyone may read (see 'hobs creds policy')\n"
    )
    silent = live.hobs("echo", "fault", "--swarm", live.name, "--timeout", "1")
    assert silent.returncode == 1 and "no message on" in silent.stderr


def tmux_session(name: str, command: str) -> None:
    """A detached 110 x 32 tmux session running ``command``. A tmux server whose last session
    was just killed (by the test before) may still be exiting and refuse it: tried again."""
    for attempt in range(5):
        done = subprocess.run(
            ["tmux", "new-session", "-d", "-s", name, "-x", "110", "-y", "32", command],
            capture_output=True,
            text=True,
        )
        if done.returncode == 0:
            return
        time.sleep(0.3 * (attempt + 1))
    raise AssertionError(f"tmux new-session failed: {done.stderr}")


# -- security: the live swarm is secure (the default) -----------------------------------------
def _as(run, *args: str, who: str | None = None) -> subprocess.CompletedProcess:
    identity = () if who is None else ("--identity", str(run.out / "creds" / who))
    return run.hobs(*args, "--swarm", run.name, *identity, timeout=30)


def test_the_observer_reads_and_may_not_act(live) -> None:
    ls = _as(live, "ls", "--json", who="observer")
    assert ls.returncode == 0 and len(json.loads(ls.stdout)) == 7, ls.stderr
    echo = _as(live, "echo", "agent/1/estimate", "--count", "1", who="observer")
    assert echo.returncode == 0 and "kind=estimate from=agent/1" in echo.stdout
    get = _as(live, "get", "agent/2", "--json", who="observer")
    assert get.returncode == 0 and json.loads(get.stdout)["role"] == "agent"
    graph = _as(live, "graph", "--json", who="observer")
    assert graph.returncode == 0 and json.loads(graph.stdout)["neighbors"]
    hint = f" (the operator may: --identity {live.out / 'creds' / 'operator'})"
    for args, key in (
        (("swarm", "kill", "2"), "control/launcher"),
        (("topology", "set", "1", "--neighbors", "2"), "topology/command"),
    ):
        refused = _as(live, *args, who="observer")
        assert refused.returncode == 2
        assert refused.stderr == (
            f"hobs: error: refused by the swarm's access policy: observer may not query {key}{hint}\n"
        )
    watch = _as(live, "swarm", "watch", "--once", who="observer")
    assert watch.returncode == 0 and "errors hidden: this identity may not read the truth" in (
        watch.stdout
    ), watch.stdout
    assert "e-" not in watch.stdout  # no error is shown: none is known
    truth = _as(live, "echo", "plant/truth", "--count", "1", who="observer")
    assert truth.stderr == (
        f"hobs: error: refused by the swarm's access policy: observer may not read plant/truth{hint}\n"
    )


def test_watch_json_is_the_view_as_data(live) -> None:
    """``swarm watch --once --json``: what the table shows, one object a script can read."""
    done = _as(live, "swarm", "watch", "--once", "--json")
    assert done.returncode == 0, done.stderr
    view = json.loads(done.stdout)
    assert [a["agent"] for a in view["agents"]] == [1, 2, 3, 4]
    for agent in view["agents"]:
        assert agent["state"] == "alive" and agent["event"] >= 1, agent
        assert 0 <= agent["relative_error"] < 1e3 and agent["iterations_per_s"] > 0
        assert agent["missing"] >= 0 and agent["rejected"] >= 0
    assert view["members"]["plant/0"] == "up" and view["members"]["recorder/0"] == "up"
    assert isinstance(view["graph_version"], int) and 0 < view["t"] <= view["duration"] == 600
    assert view["over"] is False and view["errors_hidden"] is False
    hidden = json.loads(_as(live, "swarm", "watch", "--once", "--json", who="observer").stdout)
    assert hidden["errors_hidden"] is True
    assert {a["relative_error"] for a in hidden["agents"]} == {None}


def test_ctrl_c_ends_the_watch_with_status_130(live) -> None:
    """As for echo, keys and logs --follow (it exited 0)."""
    watch = subprocess.Popen(
        [sys.executable, "-m", "hobs", "swarm", "watch", "--json", "--swarm", live.name],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=live.env,
    )
    try:
        assert watch.stdout is not None and json.loads(watch.stdout.readline())["agents"]
        watch.send_signal(signal.SIGINT)
        assert watch.wait(timeout=10) == 130
    finally:
        if watch.poll() is None:
            watch.kill()
            watch.wait()


def test_the_members_refuse_the_observers_orders_themselves(live) -> None:
    """Not only the command line: a session with the observer's identity that asks the
    launcher to kill anyway gets no answer, and the agent lives on."""
    from hobs.deploy.creds import identity
    from hobs.protocol.control import LauncherRequest
    from hobs.protocol.keys import Keys
    from hobs.protocol.messages import ControlWire

    observer = identity(live.out / "creds" / "observer")
    conf = session_config(live, observer.identity)
    payload = ControlWire(live.name, 4).control(
        LauncherRequest("kill", "agent/3"), "cli/1", seq=time.time_ns()
    )
    with zenoh.open(conf) as s:
        time.sleep(0.5)
        replies = list(s.get(Keys(live.name).launcher, payload=payload, timeout=1.0))
    assert replies == []
    assert alive(live.pids()["agent/3"])


def session_config(run, identity):
    from hobs.node import session

    return session.config(
        [], run.entry()["endpoints"], security=session.Security(identity, {"enabled": False})
    )


def test_the_operator_acts_and_a_replayed_order_is_refused(live) -> None:
    """``hobs swarm kill`` as the operator works; the same order sent twice (recorded and
    replayed) is turned away as stale; a graph change is accepted."""
    from hobs.deploy.creds import identity
    from hobs.protocol.control import LauncherReply, LauncherRequest
    from hobs.protocol.keys import Keys
    from hobs.protocol.messages import ControlWire

    killed = _as(live, "swarm", "kill", "4")
    assert killed.returncode == 0, killed.stderr
    assert wait_gone({"agent/4": live.pids()["agent/4"]}, 5) == []
    changed = _as(live, "topology", "set", "1", "--neighbors", "2")
    assert changed.returncode == 0 and changed.stdout.startswith("accepted:"), changed.stderr
    wire = ControlWire(live.name, 4)
    order = wire.control(LauncherRequest("restart", "agent/4"), "cli/1", seq=time.time_ns())
    operator = identity(live.out / "creds" / "operator")
    answers = []
    with zenoh.open(session_config(live, operator.identity)) as s:
        time.sleep(0.5)
        for _ in range(2):
            for reply in s.get(Keys(live.name).launcher, payload=order, timeout=6.0):
                msg = wire.read_control(LauncherReply, reply.ok.payload.to_bytes()).message
                answers.append((msg.ok, msg.message))
    assert answers[0][0] is True, answers
    assert answers[1][0] is False and re.match(r"bad request: .*stale", answers[1][1]), answers
    deadline = time.monotonic() + 10  # the next test needs agent 4 back
    while time.monotonic() < deadline:
        rows = json_of(_as(live, "ls", "--json"))
        if any(r["role"] == "agent" and r["id"] == 4 for r in rows):
            break
    else:
        raise AssertionError("agent 4 did not come back")


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_watch_in_a_terminal_shows_every_agent_and_a_killed_one_dead(live) -> None:
    """Run last: it kills agent 4 (and brings it back)."""
    session = f"hobs-{live.name}"
    command = (
        f"env HOBS_RUNTIME_DIR={live.env['HOBS_RUNTIME_DIR']} {sys.executable} -m hobs "
        f"swarm watch --swarm {live.name}"
    )
    tmux_session(session, command)

    def screen() -> str:
        return subprocess.run(
            ["tmux", "capture-pane", "-p", "-t", session], capture_output=True, text=True
        ).stdout

    def row(text: str, agent: int) -> list[str]:
        return next((c for c in map(cells, text.splitlines()) if c[0] == str(agent)), [])

    def wait_until(predicate, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = screen()
            if predicate(text):
                return text
            time.sleep(0.2)
        raise AssertionError(f"screen never showed it:\n{text}")

    try:
        wait_until(lambda s: all(row(s, a)[1:2] == ["alive"] for a in (1, 2, 3, 4)), 15)
        assert hobs(live, "swarm", "kill", "4").returncode == 0
        # a SIGKILL is seen from the process's exit, not the lease: by the next views
        text = wait_until(lambda s: row(s, 4)[1:2] == ["dead"], 5)
        assert all(row(text, a)[1:2] == ["alive"] for a in (1, 2, 3)) and "kill agent/4" in text
        assert "agent/4" not in {
            f"{r['role']}/{r['id']}" for r in json_of(hobs(live, "ls", "--json"))
        }
        assert json_of(hobs(live, "graph", "--json"))["dead"] == [4]
        assert hobs(live, "swarm", "restart", "4").returncode == 0
        wait_until(lambda s: row(s, 4)[1:2] == ["alive"], 15)
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
@pytest.mark.untimed
def test_swarm_up_in_a_terminal_shows_its_view_and_carries_out_scripted_faults(tmp_path) -> None:
    """With a terminal, ``swarm up`` draws the live view, which listens to the same keys as
    the launcher's fault clock: both must get every message."""
    session = f"hobs-up-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    out = tmp_path / "run"
    command = (
        f"env HOBS_RUNTIME_DIR={tmp_path / 'registry'} nice -n {UNTIMED_NICE} "
        f"{sys.executable} -m hobs swarm up "
        f"{CONFIG} --duration 8 --speed 2 --kill 2@3 --swarm up{int(time.time())} --out {out} "
        "--no-figures; sleep 60"
    )
    tmux_session(session, command)
    try:
        deadline, seen_view = time.monotonic() + 60, False
        while time.monotonic() < deadline and not (out / "summary.json").exists():
            screen = subprocess.run(
                ["tmux", "capture-pane", "-p", "-t", session], capture_output=True, text=True
            ).stdout
            seen_view = seen_view or "rel. error" in screen
            time.sleep(0.3)
        assert json.loads((out / "summary.json").read_text())["faults_injected"]
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
    assert seen_view
    # beside the scripted fault, a member a loaded machine froze past the lease may have been
    # started again by the launcher (kind rejoin): its own doing
    from hobs.recorder.store import Recording

    done = [(k, d.split(" (")[0]) for _w, _t, k, d in Recording(out).faults if k != "graph"]
    assert [f for f in done if f[0] != "rejoin"] == [("kill", "kill agent/2")], done
