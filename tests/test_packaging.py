"""What a user who installs the wheel gets: the examples the help names, the type hints,
the license, and ``hobs init`` to start from one of the examples."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from hobs.cli import main
from tests.conftest import ROOT, UNTIMED_NICE

PIP_WHEEL = (sys.executable, "-m", "pip", "wheel", "-q", "--no-deps")


def test_init_writes_an_example_that_designs_and_simulates_and_never_overwrites(
    tmp_path, monkeypatch, capsys
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["init", "resilient4"]) == 0
    assert capsys.readouterr().out == (
        "wrote resilient4.toml: try 'hobs design resilient4.toml', then "
        "'hobs swarm up resilient4.toml'\n"
    )
    assert (tmp_path / "resilient4.toml").read_text().startswith("# ")  # commented
    assert main(["design", "resilient4.toml", "--json"]) == 0
    assert main(["simulate", "resilient4.toml", "--duration", "2", "--json"]) == 0
    capsys.readouterr()
    assert main(["init", "resilient4"]) == 2
    assert capsys.readouterr().err == (
        "hobs: error: --out: resilient4.toml exists; give another file, or --force to replace it\n"
    )


@pytest.mark.untimed
@pytest.mark.timeout(
    900
)  # a wheel built in an isolated environment, a fresh venv: on a loaded machine minutes
def test_the_wheel_carries_the_examples_the_type_hints_and_the_license_and_runs_alone(
    tmp_path,
) -> None:
    """Built as pip builds it (an isolated environment with the setuptools the project asks
    for), then installed in a fresh virtualenv where ``hobs init`` and ``hobs simulate`` run."""
    done = subprocess.run(
        ["nice", "-n", str(UNTIMED_NICE), *PIP_WHEEL, "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    (wheel,) = tmp_path.glob("hobs-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "hobs/py.typed" in names
    assert {f"hobs/examples/{n}.toml" for n in ("paper", "resilient4", "deploy-netns")} <= set(
        names
    )
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    assert "License-Expression: Apache-2.0" in text and "License-File: LICENSE" in text
    assert "Classifier: Operating System :: POSIX :: Linux" in text
    installed_in_a_fresh_venv_it_inits_and_simulates(wheel, tmp_path / "fresh")


def installed_in_a_fresh_venv_it_inits_and_simulates(wheel: Path, venv: Path) -> None:
    """The wheel alone (no checkout on the path): its dependencies come from this test's
    environment through a ``.pth`` line, so no network is needed, and the editable install of
    the checkout there is not seen (a path line does not run that directory's ``.pth``)."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.check_output(
            [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], text=True
        ).strip()
    )
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    pip = [*PIP_WHEEL[:3], "--python", str(python), "install", "-q", "--no-deps", str(wheel)]
    done = subprocess.run(pip, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    work = venv.parent / "user"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def hobs(*argv: str) -> str:
        done = subprocess.run(
            [str(venv / "bin" / "hobs"), *argv],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        return done.stdout

    assert hobs("init", "paper").startswith("wrote paper.toml")
    summary = json.loads(hobs("simulate", "paper.toml", "--duration", "4", "--json"))
    assert summary["name"] == "paper" and summary["final_relative_error"] < 1e-2
    where = subprocess.check_output(
        [python, "-c", "import hobs; print(hobs.__file__)"], cwd=work, env=env, text=True
    )
    assert where.startswith(str(site)), where  # the wheel's hobs, not the checkout's
