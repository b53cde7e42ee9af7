"""Helpers shared by the sub-commands: loading a config, warnings, formatting."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hobs.errors import ConfigError

if TYPE_CHECKING:
    from rich.console import Console

    from hobs.core.design import Design
    from hobs.core.theory import Constants

    stdout: Console
    stderr: Console


def __getattr__(name: str) -> Any:
    """``stdout`` and ``stderr``: rich consoles, made when a command first needs one (a
    swarm member never does)."""
    if name in ("stdout", "stderr"):
        from rich.console import Console

        globals()["stdout"] = Console(highlight=False)
        globals()["stderr"] = Console(stderr=True, highlight=False)
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples in ``epilog`` as written."""


def add_command(
    sub: argparse._SubParsersAction, name: str, help: str, example: str
) -> argparse.ArgumentParser:
    return sub.add_parser(
        name,
        help=help,
        description=help,
        epilog=f"example:\n  {example}",
        formatter_class=Formatter,
    )


def check_positive(flag: str, value: float | None, unit: str = "") -> None:
    """A flag that must be a finite number above 0 (``nan``, ``inf`` and ``0`` are refused)."""
    if value is not None and not 0 < value < math.inf:
        raise ConfigError(flag, f"must be a finite number{unit} > 0, not {value:g}")


def check_network_flag(flag: str, value: float | None) -> None:
    """``--drop``, ``--duplicate``, ``--reorder`` are probabilities; ``--delay``, ``--jitter`` seconds."""
    if value is None:
        return
    if flag in ("drop", "duplicate", "reorder"):
        if not 0 <= value <= 1:
            raise ConfigError(f"--{flag}", f"must be a probability in [0, 1], not {value:g}")
    elif not 0 <= value < math.inf:
        raise ConfigError(f"--{flag}", f"must be a finite number of seconds >= 0, not {value:g}")


def swarm_name(given: str | None, default: str) -> str:
    """``--swarm NAME`` checked, or the config's name when it is not given (an empty name is
    refused, not replaced)."""
    from hobs.protocol.keys import check_swarm

    if given is None:
        return default
    try:
        return check_swarm(given)
    except ValueError as exc:
        raise ConfigError("--swarm", str(exc)) from None


def load_design(path: str, duration: float | None = None) -> Design:
    """The checked design of the config at ``path`` (``duration`` overrides ``run.duration``).

    Its ``[[faults]]`` are checked as ``swarm up`` checks them, so a fault on agent 9 of 4
    fails ``design`` and ``simulate`` (which run no faults) with the same line."""
    from hobs import config as config_module
    from hobs.core.design import build
    from hobs.deploy.faults import from_config

    overrides = {"run": {"duration": duration}} if duration is not None else {}
    config = config_module.load(path, **overrides)
    try:
        design = build(config)
    except ConfigError as exc:  # the length the user typed, not the config's
        if duration is not None and exc.field == "run.duration":
            raise ConfigError("--duration", exc.reason) from None
        raise
    from_config(config)
    return design


def analyze_and_warn(design: Design) -> Constants:
    """The paper's constants; warns on stderr when ``q`` is below the theorem's bound."""
    from hobs.core.theory import analyze

    constants = analyze(design)
    if not constants.q_satisfied:
        hint = (
            f"; this config's own graphs certify convergence from q = {constants.q_certified_min}"
            if constants.q_certified_min is not None
            else ""
        )
        print(
            f"hobs: warning: observer.q = {design.q} does not satisfy Theorem 1's bound "
            f"q > {constants.q_bound_text} (eq. q){hint}",
            file=sys.stderr,
        )
    for _, text in constants.cautions:
        print(f"hobs: warning: {text}", file=sys.stderr)
    return constants


def output_dir(out: str | None, design: Design, force: bool = False) -> Path:
    """``--out`` (refused if it holds a previous run, unless ``force``), or a new
    ``runs/<name>/<time>`` (``hobs.rundir``), created."""
    from hobs import rundir

    user = "hobs simulate"
    return rundir.claim(out, force, user=user) if out else rundir.new(design.name, user=user)


def fmt(value: float | None, digits: int = 6) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}g}"


def rate(value: float | None) -> str:
    """A decay rate for people: ``1.79/s``, or why there is none."""
    if value is None:
        return "- (fewer than 3 events with a decaying error)"
    return f"{value:.3g}/s"
