"""Shared fixtures: the example configs and their designs."""

from __future__ import annotations

import contextlib
import inspect
import os
import subprocess
from pathlib import Path

import pytest
from hypothesis import settings

from hobs.cli import ONE_THREAD  # imports no numpy

for _name in ONE_THREAD:  # as every hobs command does, before numpy loads (see ONE_THREAD)
    os.environ.setdefault(_name, "1")

from hobs import config
from hobs.core.design import Design, build

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("HOBS_CI"):
    settings.load_profile("ci")  # the landing gate draws the same examples every time


STARTS_PROCESSES = ("swarm_up", "hobs_record", "Popen", "subprocess.run")
"""What a test that starts real processes calls: such tests run one at a time, on one
worker, since realtime runs are timed against the wall clock and two swarms at once starve
each other. The ``exact`` ones (marked: lockstep runs whose results cannot depend on
timing) and the ``untimed`` ones (marked: they start processes, but what they assert does
not depend on timing) run niced, with the unit tests, on whichever worker is free: beside
a timed test they yield to it, and two of them at once only slow each other down. (The
inspection tests of the ``live`` swarm are timed: beside the others they starved three
in one CI run.)"""


def _beside_the_timed(item: pytest.Item) -> bool:
    return bool(item.get_closest_marker("exact") or item.get_closest_marker("untimed"))


def _starts_processes(item: pytest.Item) -> bool:
    function = getattr(item, "function", None)
    if function is None:
        return False
    try:
        source = inspect.getsource(function)
    except (OSError, TypeError):
        return True
    return any(name in source for name in STARTS_PROCESSES)


EXACT_NICE = 4
"""The niceness of an ``exact`` test's swarm: it has no deadline, so it yields CPU to the
timed tests (at 10 a restarted member was once starved past the lockstep stall limit, 5 s
without progress, in CI)."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _beside_the_timed(item):
            continue
        if _starts_processes(item):
            item.add_marker(pytest.mark.xdist_group("swarm"))


UNTIMED_NICE = 10
"""The niceness of an ``untimed`` test's processes: nothing of theirs has a deadline, not
even the lockstep stall limit, so they take what the timed tests leave."""


@pytest.fixture(autouse=True)
def _exact_runs_nice(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """An ``exact`` or ``untimed`` test runs its swarms niced, on the other worker, next to
    the timed ones."""
    if request.node.get_closest_marker("exact"):
        monkeypatch.setenv("HOBS_TEST_NICE", str(EXACT_NICE))
    elif request.node.get_closest_marker("untimed"):
        monkeypatch.setenv("HOBS_TEST_NICE", str(UNTIMED_NICE))


def example(name: str, **overrides: object) -> Design:
    return build(config.load(EXAMPLES / f"{name}.toml", **overrides))


@pytest.fixture(scope="session")
def paper() -> Design:
    return example("paper")


class Disk:
    """A tiny tmpfs that can be filled to the last byte and freed again."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.filler = path / "filler"

    def fill(self) -> None:
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        try:
            for chunk in (b"\0" * 65536, b"\0" * 4096, b"\0"):
                with contextlib.suppress(OSError):
                    while os.write(fd, chunk):
                        pass
        finally:
            os.close(fd)
        assert os.statvfs(self.path).f_bavail == 0

    def free(self) -> None:
        self.filler.unlink()


@pytest.fixture
def disk(tmp_path: Path):
    """A 1 MiB tmpfs (root only: skipped otherwise), always unmounted afterwards."""
    yield from tmpfs(tmp_path / "disk", "1m")


@pytest.fixture
def big_disk(tmp_path: Path):
    """A 64 MiB tmpfs, room for a swarm's run directory until it is filled."""
    yield from tmpfs(tmp_path / "big-disk", "64m")


def tmpfs(where: Path, size: str):
    where.mkdir()
    try:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
            capture_output=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"cannot mount a tmpfs: {exc}")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.decode().strip()}")
    try:
        yield Disk(where)
    finally:
        if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(where)], capture_output=True)
