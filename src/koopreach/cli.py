"""The ``koopreach`` command.

``koopreach paper --out DIR`` reproduces the paper's Section 6 (Figures 4-17,
eigenvalues, Table 3) into DIR; see `koopreach.paper`.  ``koopreach
--version`` prints the installed version.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from . import __version__


def _count(least: int) -> Callable[[str], int]:
    """An argparse type: an integer >= `least`."""
    def parse(text: str) -> int:
        value = int(text)
        if value < least:
            raise argparse.ArgumentTypeError(f"must be an integer >= {least}, got {value}")
        return value

    return parse


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="koopreach", description="Koopman-spectrum reachable sets of python-control "
                                      "systems.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    paper = commands.add_parser(
        "paper", help="reproduce the paper's Figures 4-17 and Table 3",
        description="Reproduce Kumar, Umathe & Kelkar (Machines 2024) Section 6: Figures "
                    "4-17 as PNGs, report.md and report.json (eigenvalues, agreement with "
                    "the ground truth, timing, Table 3 sensitivity).")
    paper.add_argument("--out", required=True,
                       help="output directory (created if missing; must be writable)")
    paper.add_argument("--n", type=_count(10), default=None,
                       help="trajectories per tube of Figures 4-7 (default 10000, 1000 with "
                            "--quick); Figures 8-17 use n/5 per parameter value")
    paper.add_argument("--quick", action="store_true",
                       help="small samples everywhere (a smoke run; the fits and curves remain)")
    paper.add_argument("--figures", type=int, nargs="+", metavar="N", choices=range(4, 18),
                       help="only these paper figure numbers (4-17; default all)")
    paper.add_argument("--jobs", type=_count(1), default=min(2, os.cpu_count() or 1),
                       help="worker processes (default: min(2, CPUs))")
    paper.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def _output_dir(text: str) -> Path:
    """The ``--out`` directory, created and checked writable.

    Parameters
    ----------
    text : str
        The argument as given.

    Returns
    -------
    Path
        The directory.

    Raises
    ------
    ValueError
        If `text` is empty, names an existing file or a path under a file, or
        the directory cannot be created or written to; the message is one line.
    """
    if not text.strip():
        raise ValueError("--out: the output directory must not be empty")
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {text!r} is an existing file, not a directory")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--out: {text!r} is under {str(parent)!r}, which is a file")
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        raise ValueError(f"--out: cannot write to {text!r}: {err.strerror or err}") from None
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``koopreach`` command.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``).  Invalid ones exit through
        argparse with status 2; a bad ``--out`` (empty, an existing file, a
        path under a file, not writable) with one line on stderr.

    Returns
    -------
    int
        Exit status, 0.
    """
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        out = _output_dir(args.out)
    except ValueError as err:
        parser.exit(2, f"{parser.prog} {args.command}: error: {err}\n")
    from .paper import Settings, run  # the job's imports only when it runs

    n = args.n if args.n is not None else (1000 if args.quick else 10000)
    report = run(out, Settings.for_run(n, args.quick), figures=args.figures,
                 jobs=args.jobs, progress=not args.no_progress)
    worst = report["agreement"]["shell_agreement"]
    print(f"wrote {len(report['figures'])} figures, report.md and report.json to {out} "
          f"in {report['timing']['total_s']:.1f} s; worst shell agreement "
          f"{100 * worst['value']:.2f} % (figure {worst['figure']})")
    return 0
