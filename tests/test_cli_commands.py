"""The command line's own wiring: each command imports only its module."""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys

from hobs.cli import COMMANDS, MODULE_OF


def test_every_command_is_found_in_the_module_that_defines_it() -> None:
    for module in COMMANDS:
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers(dest="command")
        importlib.import_module(f"hobs.cli.{module}").add_parser(sub)
        assert sub.choices, module
        for name in sub.choices:
            assert MODULE_OF[name] == module, (name, module)
    assert set(MODULE_OF.values()) == set(COMMANDS)


def test_a_swarm_member_loads_neither_the_live_view_nor_the_figures() -> None:
    code = (
        "import sys; from hobs.cli import build_parser, MODULE_OF; "
        "build_parser(MODULE_OF['agent']).parse_args(['agent', 'x.toml', '--id', '1']); "
        "import hobs.agent.process; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'rich', 'matplotlib', 'scipy'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_command_runs_blas_on_one_thread_unless_told_otherwise(tmp_path) -> None:
    """Not only the members: ``hobs report``'s exponentials took 4.8 s on a loaded machine
    with OpenBLAS's two threads, 0.03 s with one (``ONE_THREAD``)."""
    code = (
        "import os, sys; from hobs.cli import _main; _main(['schema', '--out', sys.argv[1]]); "
        "import numpy; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"
    )
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    run = [sys.executable, "-c", code, str(tmp_path / "schema.json")]
    out = subprocess.run(run, capture_output=True, text=True, check=True, env=env)
    assert out.stdout.splitlines()[-1].split() == ["1", "1"]
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run(run, capture_output=True, text=True, check=True, env=env)
    assert out.stdout.splitlines()[-1].split() == ["2", "1"]


def test_a_run_stopped_before_anything_was_recorded_says_so(tmp_path, paper, capsys) -> None:
    """Ctrl-C 1.5 s into swarm up: 'no summary of the run: RUN/recording.db', a file that
    does not exist, as if it were the reason."""
    from types import SimpleNamespace

    from hobs.cli.swarm_cmd import _finish
    from hobs.core.theory import analyze
    from hobs.deploy.launcher import Outcome

    outcome = Outcome(130, "interrupted", None, None, None)
    plan = SimpleNamespace(links="mesh")
    assert _finish(plan, paper, analyze(paper), tmp_path, outcome) == 130  # type: ignore[arg-type]
    assert capsys.readouterr().err == (
        f"hobs: error: no summary of the run: {tmp_path / 'recording.db'} was never written "
        "(the run ended before the recorder wrote anything)\n"
    )


def test_a_recording_that_lost_rows_is_written_as_incomplete(tmp_path, paper, capsys) -> None:
    """The summary of a run whose recorder could not write 5097 rows said "wrote
    RUN/recording.db" as after any other run; it says there that it is incomplete."""
    import asyncio
    from types import SimpleNamespace

    from hobs.cli import main
    from hobs.cli.swarm_cmd import _finish
    from hobs.core.theory import analyze
    from hobs.deploy.launcher import Outcome
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Wire
    from tests.conftest import EXAMPLES
    from tests.fakes import recorder_status

    out = tmp_path / "run"
    assert main(["simulate", str(EXAMPLES / "paper.toml"), "--out", str(out)]) == 0

    async def common_status() -> dict:
        return MemoryBus().port(Wire.of("w", paper), "recorder", 0).common_status()

    common = asyncio.run(common_status())
    status = recorder_status(
        common,
        closed=True,
        unwritten=5097,
        degraded=True,
        write_errors=8,
        last_write_error="database or disk is full",
    )
    capsys.readouterr()
    plan = SimpleNamespace(links="mesh")
    outcome = Outcome(74, None, 1.0, 5.0, status)
    code = _finish(plan, paper, analyze(paper), out, outcome, figures=False)  # type: ignore[arg-type]
    printed = " ".join(capsys.readouterr().out.split())  # as printed, unwrapped
    assert code == 74
    assert f"wrote {out / 'recording.db'} (incomplete: 5097 rows not written)" in printed
    assert "5097 rows were not written; the recording is incomplete" in printed
