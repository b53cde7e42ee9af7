"""The command line's own wiring: each command imports only its module."""

from __future__ import annotations

import argparse
import importlib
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
