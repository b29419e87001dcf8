"""``swarm refilter``: a recording's readings through other filters, side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.core.particle_belief import DEFAULT_PARTICLES

from .common import REBUILD_HINT, CLIError, controllers, positive_int

NAME = "refilter"
HELP = "re-run a recording's readings through other filters, side by side"
DESCRIPTION = (
    "Run the agent core offline over each robot's recorded readings and odometry for every variant, "
    "and report each variant's estimate error against the recorded poses and its commands against the recorded ones. "
    "A tracked or mixed run, whose odometry, readings and poses carry different clocks, is aligned on the recorder's receive times."
)


def _particle_counts(text: str) -> list[int]:
    return [positive_int(p.strip()) for p in text.split(",")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("--controller", type=controllers, default=["bayesian", "motion", "ukf"], help="comma-separated (default bayesian,motion,ukf)")
    p.add_argument("--particles", type=_particle_counts, default=[DEFAULT_PARTICLES], help=f"comma-separated particle counts for bayesian (default {DEFAULT_PARTICLES})")
    p.add_argument("--seed", type=int, help="seed of the filters' streams (default: the recording's)")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/<name>-refilter)")


def run(args: argparse.Namespace) -> int:
    from services.config.paths import writable_dir
    from services.offline.refilter import refilter
    from services.record.mcap_io import check_recording

    check_recording(args.input, hint=REBUILD_HINT)
    out = writable_dir(Path(args.out or Path("out") / (Path(args.input).stem + "-refilter")))
    try:
        print(refilter(Path(args.input), args.controller, args.particles, out, seed=args.seed))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    return 0
