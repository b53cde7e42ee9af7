"""The run's design file and the runtime directory: nothing that executes crosses
processes, and a directory another user controls is refused."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hobs.deploy import designs, registry
from hobs.errors import HobsError
from tests.conftest import EXAMPLES, example


def test_a_run_directory_gives_back_the_design_to_the_bit(tmp_path) -> None:
    design = example("resilient4", run={"duration": 12.0})
    designs.write(design, (EXAMPLES / "resilient4.toml").read_text(), tmp_path)
    back = designs.read(tmp_path)
    assert back.duration == 12.0  # the launcher's duration, not the config's
    for a, b in zip(design.agents, back.agents, strict=True):
        for name in ("K", "Phi", "Gamma", "Q", "P", "L", "poles", "w0", "xhat0"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.K_source == b.K_source
    for name in ("Ad", "bd", "expA_tau", "expA_rest"):
        assert np.array_equal(getattr(design, name), getattr(back, name))
    assert not list(tmp_path.glob("*.pkl"))


def test_a_design_file_holding_a_python_object_is_refused(tmp_path) -> None:
    design = example("paper")
    designs.write(design, (EXAMPLES / "paper.toml").read_text(), tmp_path)
    with np.load(tmp_path / designs.DESIGN) as f:
        arrays = dict(f)
    arrays["agent1.K"] = np.array([object()], dtype=object)  # what would unpickle
    np.savez(tmp_path / designs.DESIGN, **arrays)
    with pytest.raises(HobsError, match=r"design\.npz: not a readable design"):
        designs.read(tmp_path)


def test_the_runtime_directory_is_made_private(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "hobs"))
    path = registry.directory()
    assert os.stat(path).st_mode & 0o777 == 0o700


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to give a directory to another user")
def test_a_runtime_directory_owned_by_another_user_is_refused(tmp_path, monkeypatch) -> None:
    foreign = tmp_path / "hobs"
    foreign.mkdir(mode=0o700)
    os.chown(foreign, 4242, 4242)
    (foreign / "demo.json").write_text("{}")
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(foreign))
    with pytest.raises(HobsError) as err:
        registry.running()
    assert str(err.value) == (
        f"runtime directory {foreign}: owned by uid 4242, not by you (uid 0); refusing to "
        "use it: remove it, or set HOBS_RUNTIME_DIR to a directory of your own"
    )


def test_a_runtime_directory_others_may_write_to_is_refused(tmp_path, monkeypatch) -> None:
    shared = tmp_path / "hobs"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(shared))
    with pytest.raises(HobsError, match=r"writable by group \(mode 777\); refusing to use it"):
        registry.lookup("demo")


def test_a_runtime_directory_that_is_a_link_is_refused(tmp_path, monkeypatch) -> None:
    target = tmp_path / "elsewhere"
    target.mkdir(mode=0o700)
    (tmp_path / "hobs").symlink_to(target)
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "hobs"))
    with pytest.raises(HobsError, match="is not a directory but a link or file"):
        registry.directory()
