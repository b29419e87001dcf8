"""``swarm analyze``: the paper's metric from a recording's ground-truth poses."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CLIError

NAME = "analyze"
HELP = "RMSE over time, convergence time and plots from a recording's poses"
DESCRIPTION = "Read the pose channels of a recording: rmse.csv (time,controller,mean,std), summary, paths and RMSE PNGs."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/<name>-analysis)")
    p.add_argument("--recover", action="store_true", help="read a file with a missing summary (killed recorder)")


def run(args: argparse.Namespace) -> int:
    from services.config.paths import writable_dir
    from services.offline.analysis import analyze_file
    from services.record.mcap_io import check_recording

    check_recording(args.input, recover=args.recover)
    out = writable_dir(Path(args.out or Path("out") / (Path(args.input).stem + "-analysis")))
    try:
        print(analyze_file(Path(args.input), out, recover=args.recover))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    return 0
