"""``hobs export RUN --format parquet|csv|mcap``: a recording as files for other tools."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from hobs.cli.common import add_command
from hobs.errors import HobsError

NEEDS = {"parquet": "pyarrow", "mcap": "mcap"}
"""The library each format needs (both in the ``export`` extra); CSV needs none."""

DEFAULT_OUT = {"parquet": "parquet", "csv": "csv", "mcap": "recording.mcap"}
"""Where in RUN each format goes without ``--out``."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "export",
        "Write a run's recording (a swarm's, or hobs simulate --out's) as Parquet or CSV "
        "tables (vectors as columns x1..xn, and every agent's errors) or as one MCAP file "
        "that Foxglove opens.",
        "hobs export runs/paper --format mcap",
    )
    p.add_argument("run", metavar="RUN", help="the run directory (runs/NAME: its latest run)")
    p.add_argument(
        "--format",
        required=True,
        choices=("parquet", "csv", "mcap"),
        dest="fmt",
        help="parquet or csv: one file per table; mcap: one file of channels",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        help="a directory for parquet and csv (default RUN/parquet, RUN/csv), a file for mcap "
        "(default RUN/recording.mcap)",
    )
    p.add_argument("--force", action="store_true", help="replace files a previous export wrote")
    p.set_defaults(func=run)


def require(fmt: str) -> None:
    """Raise ``HobsError`` (one line saying what to install) if ``fmt``'s library is missing."""
    module = NEEDS.get(fmt)
    if module is None:
        return
    try:
        importlib.import_module(module)
    except ImportError:
        raise HobsError(f"--format {fmt} needs {module}: pip install 'hobs[export]'") from None


def destination(fmt: str, run: Path, out: str | None, force: bool) -> Path:
    """Where the export goes; refused (``HobsError``) if it would replace files, unless
    ``force``."""
    from hobs.report import export

    path = Path(out) if out else run / DEFAULT_OUT[fmt]
    if fmt == "mcap" and path.is_dir():
        path = path / DEFAULT_OUT[fmt]
    there = [p for p in export.targets(fmt, path) if p.exists()]
    if there and not force:
        if fmt == "mcap":
            raise HobsError(f"--out: {path} exists; give another file, or --force to replace it")
        names = ", ".join(p.name for p in there)
        raise HobsError(
            f"--out: {path} holds an export ({names}); give another directory, or --force to "
            "replace it"
        )
    return path


def run(args: argparse.Namespace) -> int:
    from hobs import rundir

    path = rundir.resolve(args.run)
    if not (path / "recording.db").exists():
        raise HobsError(f"{path}: no recording.db here (is it a run directory?)")
    require(args.fmt)
    out = destination(args.fmt, path, args.out, args.force)
    from hobs.recorder.store import Recording
    from hobs.report import export
    from hobs.report.runs import load_run_design
    from hobs.report.warnings import unverified

    design = load_run_design(path)
    rec = Recording(path)
    for found in unverified(rec):
        print(f"warning: {found['message']}", file=sys.stderr)
    try:
        if args.fmt == "mcap":
            counts = export.write_mcap(design, rec, out)
        else:
            tables = export.tables(design, rec)
            write = export.write_parquet if args.fmt == "parquet" else export.write_csv
            written = write(tables, out)
    except OSError as exc:
        raise HobsError(f"--out: cannot write {out}: {exc.strerror or exc}") from None
    if args.fmt == "mcap":
        print(f"wrote {out}: {len(counts)} channels, {sum(counts.values())} messages")
        width = max(map(len, counts))
        for topic, count in counts.items():
            print(f"  {topic:<{width}}  {count}")
    else:
        for file, table in zip(written, tables, strict=True):
            print(f"wrote {file} ({len(table)} row{'' if len(table) == 1 else 's'})")
    return 0
