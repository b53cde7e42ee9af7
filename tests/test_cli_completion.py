"""``hobs completion bash|zsh``: the scripts are generated from the parser, so they hold
every command; the bash one is run in a real bash to see what it completes."""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
from pathlib import Path

import pytest

from hobs.cli import build_parser, main
from hobs.cli.completion_cmd import script
from tests.conftest import EXAMPLES
from tests.test_cli_help import walk

PARSER = build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))


COMMANDS = list(_subcommands(PARSER))


def _with_config(parser: argparse.ArgumentParser) -> list[tuple[str, ...]]:
    """The commands (as words) whose positional arguments include a CONFIG."""
    return [
        words
        for words, sub in walk(parser)
        if any(not a.option_strings and a.metavar == "CONFIG" for a in sub._actions)
    ]


def printed(shell: str, capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["completion", shell]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    return out


def test_bash_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    text = printed("bash", capsys)
    listed = re.search(r"^_shtab_hobs_subparsers=\((.*)\)$", text, re.M)
    assert listed is not None
    assert shlex.split(listed.group(1)) == COMMANDS
    assert {"design", "simulate", "swarm", "schema", "completion"} <= set(COMMANDS)


def test_zsh_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    text = printed("zsh", capsys)
    assert text.startswith("#compdef hobs\n")
    for name in COMMANDS:
        assert re.search(rf"^\s*{re.escape(name)}:'", text, re.M), name


def test_every_config_argument_completes_file_names() -> None:
    text = script("bash")
    with_config = _with_config(PARSER)
    assert {("design",), ("simulate",), ("check",), ("swarm", "up")} <= set(with_config)
    for words in with_config:
        key = "_".join(w.replace("-", "_") for w in words)
        assert f"_shtab_hobs_{key}_pos_0_COMPGEN=_shtab_compgen_files\n" in text, words


def test_an_unknown_shell_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["completion", "fish"])
    assert exc.value.code == 2
    assert "invalid choice: 'fish'" in capsys.readouterr().err


def _complete(completions: Path, line: str, cwd: Path) -> list[str]:
    """What bash offers after ``line`` (the word being completed is its last)."""
    words = shlex.split(line) + ([""] if line.endswith(" ") else [])
    program = (
        f"source {shlex.quote(str(completions))}\n"
        f"COMP_WORDS=({' '.join(shlex.quote(w) for w in words)})\n"
        f"COMP_CWORD={len(words) - 1}\nCOMP_LINE={shlex.quote(line)}\nCOMP_POINT={len(line)}\n"
        '_shtab_hobs\nprintf "%s\\n" "${COMPREPLY[@]}"\n'
    )
    done = subprocess.run(
        ["bash", "--norc", "--noprofile"],
        input=program,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 0, done.stderr
    return sorted(w for w in done.stdout.splitlines() if w)


@pytest.mark.untimed
def test_bash_accepts_and_completes_it(tmp_path: Path) -> None:
    completions = tmp_path / "hobs.bash"
    completions.write_text(script("bash"))
    syntax = subprocess.run(["bash", "-n", str(completions)], capture_output=True, text=True)
    assert (syntax.returncode, syntax.stderr) == (0, "")
    assert _complete(completions, "hobs s", EXAMPLES) == ["schema", "simulate", "soak", "swarm"]
    assert _complete(completions, "hobs swarm u", EXAMPLES) == ["up"]
    assert _complete(completions, "hobs completion ", EXAMPLES) == ["bash", "zsh"]
    assert _complete(completions, "hobs design pa", EXAMPLES) == [
        "paper.toml",
        "paper_disturbance.toml",
    ]
    assert "--duration" in _complete(completions, "hobs simulate paper.toml --d", EXAMPLES)
