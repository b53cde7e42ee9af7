"""The ``hobs`` command: one sub-command per module of this package.

A command imports only its own module (``hobs --help`` imports them all): a process of the
swarm loads neither the live view nor the figures, and a quick ``hobs get`` starts quickly.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys

from hobs import __version__
from hobs.errors import HobsError

COMMANDS = (
    "design_cmd",
    "check_cmd",
    "simulate_cmd",
    "swarm_cmd",
    "inspect_cmds",
    "process_cmds",
    "topology_cmd",
    "report_cmd",
    "export_cmd",
    "creds_cmd",
    "lab_cmd",
    "soak_cmd",
    "init_cmd",
    "logs_cmd",
    "schema_cmd",
    "completion_cmd",
)
MODULE_OF = {
    "design": "design_cmd",
    "check": "check_cmd",
    "simulate": "simulate_cmd",
    "swarm": "swarm_cmd",
    **dict.fromkeys(("ls", "keys", "echo", "get", "graph"), "inspect_cmds"),
    **dict.fromkeys(("plant", "agent", "record", "router"), "process_cmds"),
    "topology": "topology_cmd",
    "report": "report_cmd",
    "export": "export_cmd",
    "creds": "creds_cmd",
    "lab": "lab_cmd",
    "soak": "soak_cmd",
    "init": "init_cmd",
    "logs": "logs_cmd",
    "schema": "schema_cmd",
    "completion": "completion_cmd",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hobs",
        description="Hybrid distributed observer (Wang, Morse, Fullmer, Liu): design, simulate, run.",
        epilog="Start with: hobs design examples/paper.toml",
    )
    parser.add_argument("--version", action="version", version=f"hobs {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS if only is None else (only,):
        importlib.import_module(f"hobs.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 for any bad input). Everything a
    command writes is its owner's only (``PRIVATE``); the locks it took (its run directory,
    its swarm's name: ``hobs.files.hold``) are given up when it returns."""
    from hobs.files import release_all

    umask = os.umask(PRIVATE)
    try:
        code = _main(argv)
    finally:
        release_all()
        os.umask(umask)
    link = sys.modules.get("hobs.node.bridge")  # loaded only by commands that joined a swarm
    if argv is None and link is not None and any(t.is_alive() for t in link.UNFINISHED_CLOSES):
        # a Zenoh close still waits on a frozen peer: leave without waiting for it
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)
    return code


PRIVATE = 0o077
"""The umask of every command (files 0600, directories 0700): a run directory holds the
true state, which the observer identity may not read, estimates, logs and credentials, and
members and exports inherit it (it was 0644: any local user read the recording)."""

ONE_THREAD = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Every command runs numpy's BLAS on one thread unless these say otherwise. hobs's
matrices are small (n states, n up to a few hundred), and a thread pool only competes with
the swarm's processes for the cores: a pool costs each member 0.14 s of CPU to start, and
on a loaded 2-core machine ``hobs report``'s thousand 4 x 4 exponentials took 4.8 s with
OpenBLAS's two threads against 0.03 s with one, ``hobs design`` of a 200-state plant 51 s
(23 s of CPU) against 18 s (7 s)."""


def _main(argv: list[str] | None) -> int:
    words = sys.argv[1:] if argv is None else argv
    first = words[0] if words else None
    if "numpy" not in sys.modules:
        for name in ONE_THREAD:
            os.environ.setdefault(name, "1")
    args = build_parser(MODULE_OF.get(first)).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HobsError as exc:
        print(f"hobs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader went away (``| head``): not an error of ours
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")
        return 0
