"""``swarm check-condition``: condition (ii) of Theorems 2 and 3, checked numerically."""

from __future__ import annotations

import argparse

from agents.core.particle_belief import DEFAULT_PARTICLES

from .common import CLIError, controllers, positive_float, positive_int

NAME = "check-condition"
HELP = "check condition (ii) of Theorems 2/3 numerically: does the expected noisy control keep the noise-free sign?"
DESCRIPTION = (
    "Over random geometries, estimate E[u~] under the observation noise by Monte Carlo with the agent's own "
    "estimator and control law, and report the fraction of geometries where E[u~]*u < 0 (three standard errors) "
    "and the worst case."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sigma-range", type=positive_float, required=True, help="range noise standard deviation [m]")
    p.add_argument("--sigma-bearing", type=positive_float, required=True, help="bearing noise standard deviation [rad]")
    p.add_argument("--controller", type=controllers, default=["basic", "motion", "bayesian"], help="comma-separated (default basic,motion,bayesian)")
    p.add_argument("--neighbors", type=positive_int, default=3, help="neighbours per robot (default 3)")
    p.add_argument("--geometries", type=positive_int, help="random geometries (default 2000; 200 for bayesian)")
    p.add_argument("--draws", type=positive_int, help="noise draws per geometry (default 500; 32 for bayesian)")
    p.add_argument("--observations", type=positive_int, default=1, help="readings per neighbour folded in first (default 1)")
    p.add_argument("--particles", type=positive_int, default=DEFAULT_PARTICLES, help=f"particles per neighbour (default {DEFAULT_PARTICLES})")
    p.add_argument("--arena", type=positive_float, default=3.0, help="side of the square the neighbours are drawn in [m]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--strict", action="store_true", help="exit 1 if any geometry violates the condition")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from agents.core.agent_step import AgentConfig
    from agents.core.range_bearing import RangeBearingNoise
    from services.offline.check_condition import check_condition, format_report

    try:
        noise = RangeBearingNoise.diagonal(args.sigma_range, args.sigma_bearing)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    print(
        f"sigma_range {args.sigma_range:g} m, sigma_bearing {args.sigma_bearing:g} rad, {args.neighbors} neighbours "
        f"in a {args.arena:g} m square, {args.observations} observation(s) per neighbour, seed {args.seed}"
    )
    worst_fraction = 0.0
    for c in args.controller:
        geometries = args.geometries if args.geometries is not None else (200 if c == "bayesian" else 2000)
        draws = args.draws if args.draws else (32 if c == "bayesian" else 500)
        cfg = AgentConfig(noise=noise, controller=c, particles=args.particles)
        rep = check_condition(
            cfg,
            np.random.default_rng(args.seed),
            n_neighbors=args.neighbors,
            geometries=geometries,
            draws=draws,
            observations=args.observations,
            arena=args.arena,
        )
        print(format_report(rep))
        worst_fraction = max(worst_fraction, rep.fraction_violated)
    return 1 if (args.strict and worst_fraction > 0) else 0
