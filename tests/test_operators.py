"""Two operators acting at the same time: a run directory, a swarm name or a member id that
one of them holds is never taken by the other."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from hobs.recorder.store import Recording
from tests.conftest import EXAMPLES
from tests.swarm import swarm_up

PAPER = str(EXAMPLES / "paper.toml")


def hobs(run, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hobs", *args],
        capture_output=True,
        text=True,
        env=run.env,
        timeout=timeout,
    )


@pytest.mark.untimed
def test_force_never_replaces_the_directory_of_a_running_swarm(tmp_path) -> None:
    """``--force`` over a live run's ``--out`` (another ``swarm up``, or ``simulate``) is
    refused in one line naming the swarm that holds it, and the live run goes on to write
    its own recording and summary there."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        pid = run.process.pid
        refusal = (
            f"hobs: error: --out: {run.out} is in use by the running swarm {run.name!r} "
            f"(pid {pid}): a directory in use is never replaced, --force or not; give another "
            f"directory, or end it first: hobs swarm down {run.name}\n"
        )
        again = hobs(run, "swarm", "up", PAPER, "--swarm", "intruder", "--out", str(run.out))
        assert (again.returncode, again.stderr) == (2, refusal)
        forced = hobs(
            run, "swarm", "up", PAPER, "--swarm", "intruder", "--out", str(run.out), "--force"
        )
        assert (forced.returncode, forced.stderr) == (2, refusal)
        simulated = hobs(run, "simulate", PAPER, "--out", str(run.out), "--force")
        assert (simulated.returncode, simulated.stderr) == (2, refusal)
        assert run.hobs("swarm", "down", run.name).returncode == 0
        assert run.wait(timeout=30) == 130
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["swarm"] == run.name
    assert Recording(run.out).meta["swarm"] == run.name
    # once the swarm is gone its directory is a previous run like any other
    forced = hobs(run, "simulate", PAPER, "--duration", "2", "--out", str(run.out), "--force")
    assert forced.returncode == 0, forced.stderr


@pytest.mark.untimed
@pytest.mark.parametrize("secure", [True, False], ids=["secure", "insecure"])
def test_two_swarm_ups_of_one_name_at_the_same_moment_one_runs(tmp_path, secure) -> None:
    """Claiming a name is atomic: of two launchers started together exactly one runs, the
    other is refused naming it, and ``hobs swarm list`` shows the one that runs."""
    flags = () if secure else ("--insecure",)
    name = f"same{int(secure)}"
    with (
        swarm_up(
            EXAMPLES / "paper.toml",
            tmp_path,
            "--duration",
            "600",
            *flags,
            name=name,
            out=tmp_path / "a",
        ) as first,
        swarm_up(
            EXAMPLES / "paper.toml",
            tmp_path,
            "--duration",
            "600",
            *flags,
            name=name,
            out=tmp_path / "b",
        ) as second,
    ):
        deadline = time.monotonic() + 60
        while first.process.poll() is None and second.process.poll() is None:
            assert time.monotonic() < deadline, "neither launcher was refused"
            time.sleep(0.05)
        loser, winner = (first, second) if first.process.poll() is not None else (second, first)
        assert loser.wait(timeout=10) == 2
        assert "".join(loser.stderr) == (
            f"hobs: error: a swarm named {name!r} is already running here (launcher pid "
            f"{winner.process.pid}); give --swarm NAME\n"
        )
        winner.wait_ready()
        listed = [
            json.loads(line) for line in winner.hobs("swarm", "list", "--json").stdout.splitlines()
        ]
        assert [(e["swarm"], e["pid"]) for e in listed] == [(name, winner.process.pid)]
        assert winner.hobs("swarm", "down", name).returncode == 0
        assert winner.wait(timeout=30) == 130
