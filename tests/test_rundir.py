"""Runs are never overwritten: a new directory for every run, a previous one refused."""

from __future__ import annotations

import os

import pytest

from hobs import rundir
from hobs.cli import main
from hobs.errors import HobsError
from tests.conftest import EXAMPLES


def test_every_run_gets_a_new_directory_and_latest_links_the_newest(tmp_path) -> None:
    first = rundir.new("paper", tmp_path)
    second = rundir.new("paper", tmp_path)
    assert first != second and first.parent == second.parent == tmp_path / "paper"
    assert (tmp_path / "paper" / "latest").resolve() == second.resolve()
    assert rundir.resolve(tmp_path / "paper") == second.resolve()
    assert rundir.resolve(first) == first


def test_a_directory_with_a_previous_run_is_refused_unless_forced(tmp_path) -> None:
    (tmp_path / "creds").mkdir()  # credentials alone are no run
    assert rundir.claim(tmp_path, force=False) == tmp_path
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(HobsError) as exc:
        rundir.claim(tmp_path, force=False)
    assert str(exc.value) == (
        f"--out: {tmp_path} holds a previous run (summary.json); give another directory, "
        "or --force to replace it"
    )
    assert rundir.claim(tmp_path, force=True) == tmp_path


def test_simulate_plot_twice_keeps_both_runs_and_out_refuses_the_first(
    tmp_path, monkeypatch, capsys
) -> None:
    """The help's own example, run twice from a working directory: two run directories,
    the first untouched; ``--out`` onto the first is one line and exit 2."""
    monkeypatch.chdir(tmp_path)
    config = str(EXAMPLES / "paper.toml")
    assert main(["simulate", config, "--duration", "2", "--plot"]) == 0
    assert main(["simulate", config, "--duration", "2", "--plot"]) == 0
    runs = sorted(p for p in (tmp_path / "runs" / "paper").iterdir() if p.name != "latest")
    assert len(runs) == 2 and all((r / "summary.json").exists() for r in runs)
    first = (runs[0] / "summary.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["simulate", config, "--duration", "2", "--out", str(runs[0])]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"hobs: error: --out: {runs[0]} holds a previous run (recording.db, summary.json, "
        "trajectory.npz); give another directory, or --force to replace it\n"
    )
    assert (runs[0] / "summary.json").stat().st_mtime_ns == first
    assert main(["simulate", config, "--duration", "2", "--out", str(runs[0]), "--force"]) == 0
    assert os.readlink(tmp_path / "runs" / "paper" / "latest") == runs[1].name


@pytest.mark.exact
def test_a_run_directory_is_its_owners_only(tmp_path) -> None:
    """Every file of a swarm's run (the recording holds the true state, which the observer
    identity may not read), and what report and export write into it, is 0600 and every
    directory 0700: they were 0644, readable by any local user."""
    import stat
    import subprocess
    import sys

    from tests.swarm import swarm_up

    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "3"
    ) as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    for args in (["report", str(run.out), "--plot"], ["export", str(run.out), "--format", "csv"]):
        done = subprocess.run(
            [sys.executable, "-m", "hobs", *args], capture_output=True, env=run.env
        )
        assert done.returncode == 0, done.stderr
    paths = [run.out, *run.out.rglob("*")]
    assert {"recording.db", "summary.json", "figure.png", "truth.csv"} <= {p.name for p in paths}
    opened = [
        f"{p.relative_to(tmp_path)} {stat.filemode(p.lstat().st_mode)}"
        for p in paths
        if not p.is_symlink() and p.lstat().st_mode & 0o077
    ]
    assert opened == []
