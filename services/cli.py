"""The ``swarm`` command line."""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path

import msgspec
import numpy as np

from agents.core.agent_step import CONTROLLERS

from .scenario import PROFILES, Scenario, ScenarioError, encode_scenario, load_scenario


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {bad or text!r}; choose from {','.join(CONTROLLERS)}")
    return names


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (v >= 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _resolve_scenario(args: argparse.Namespace) -> Scenario:
    if args.scenario and args.profile:
        raise CLIError("give either a profile name or --scenario FILE, not both")
    if args.scenario:
        scn = load_scenario(args.scenario)
    else:
        name = args.profile or "fig6b"
        if name not in PROFILES:
            raise CLIError(f"unknown profile {name!r}; choose from {', '.join(PROFILES)} or give --scenario FILE")
        scn = PROFILES[name]
    changes: dict[str, object] = {}
    for key in ("runs", "seed", "duration"):
        if getattr(args, key, None) is not None:
            changes[key] = getattr(args, key)
    if getattr(args, "controller", None):
        changes["controllers"] = args.controller
    agent_changes = {}
    if getattr(args, "particles", None) is not None:
        agent_changes["particles"] = args.particles
    if getattr(args, "walk_sigma", None) is not None:
        agent_changes["walk_sigma"] = args.walk_sigma
    if agent_changes:
        changes["agent"] = msgspec.structs.replace(scn.agent, **agent_changes)
    if changes:
        scn = msgspec.structs.replace(scn, **changes)
        # re-validate through the decoder so overrides obey the same constraints as files
        from .scenario import decode_scenario

        scn = decode_scenario(encode_scenario(scn), "command line")
    return scn


# ---------------------------------------------------------------- experiment


def cmd_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .experiment import run_experiment
    from .plots import plot_rmse, plot_trajectories

    if args.list:
        for name, scn in PROFILES.items():
            print(f"{name:10s} {scn.description}")
        return 0
    scn = _resolve_scenario(args)
    if args.dump_scenario:
        sys.stdout.write(encode_scenario(scn))
        return 0
    out = Path(args.out or f"out/{scn.name}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"cannot create output folder {out}: {exc.strerror}") from None
    print(
        f"{scn.name}: {scn.runs} runs x {', '.join(scn.controllers)}; {scn.world.robots} robots, "
        f"{scn.duration:g} s at dt {scn.world.dt:g} s; noise {_noise_text(scn)}; seed {scn.seed}",
        flush=True,
    )
    bar = tqdm(total=scn.runs * len(scn.controllers), unit="run", desc=scn.name, disable=args.quiet, file=sys.stderr)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    res = run_experiment(scn, jobs=args.jobs, block_runs=args.block_runs, progress=progress, keep_trajectory=True)
    bar.close()
    (out / "scenario.toml").write_text(encode_scenario(scn))
    with open(out / "rmse.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "controller", "mean", "std"])
        for c in res.controllers:
            mean, std = res.rmse[c].mean(axis=0), res.rmse[c].std(axis=0)
            for t, m, s in zip(res.times, mean, std):
                w.writerow([f"{t:.3f}", c, f"{m:.6f}", f"{s:.6f}"])
    rows = res.summary()
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})
    plot_rmse(res.times, res.rmse, out / "rmse.png", title=scn.description or scn.name)
    written = ["scenario.toml", "rmse.csv", "summary.csv", "rmse.png"]
    if args.trajectories:
        plot_trajectories(res.trajectory, out / "trajectories.png", scn.world.arena, title=f"{scn.name}: run 0")
        written.append("trajectories.png")
    print(format_summary(rows))
    updates = res.particle_updates()
    rate = f", {updates / res.wall_seconds / 1e6:.1f} M particle updates/s" if updates else ""
    print(f"wall time {res.wall_seconds:.1f} s on {res.jobs} worker(s){rate}")
    print(f"wrote {', '.join(str(out / w) for w in written)}")
    return 0


def _noise_text(scn: Scenario) -> str:
    n = scn.noise_model()
    cov = np.asarray(n.covariance)
    if cov[0, 1] == 0:
        return f"sigma_range {n.sigma_range:g} m, sigma_bearing {n.sigma_bearing:g} rad"
    return f"covariance {cov.tolist()}"


def format_summary(rows: list[dict[str, object]]) -> str:
    head = f"{'controller':10s} {'10 s':>7s} {'20 s':>7s} {'30 s':>7s} {'60 s':>7s}   {'t(mean<0.2m)':>12s} {'runs<0.2m@end':>13s}"
    lines = ["mean RMSE [m]", head]
    for r in rows:
        t = r["t_mean_below_0.2m"]
        t_txt = "never" if not np.isfinite(t) else f"{t:.1f} s"  # type: ignore[arg-type]
        lines.append(
            f"{r['controller']!s:10s} {r['rmse_10s']:7.3f} {r['rmse_20s']:7.3f} {r['rmse_30s']:7.3f} {r['rmse_60s']:7.3f}"
            f"   {t_txt:>12s} {100 * r['frac_below_0.2m_at_end']:12.1f}%"  # type: ignore[operator]
        )
    return "\n".join(lines)


# ---------------------------------------------------------------- check-condition


def cmd_check_condition(args: argparse.Namespace) -> int:
    from agents.core.agent_step import AgentConfig
    from agents.core.range_bearing import RangeBearingNoise

    from .check_condition import check_condition, format_report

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
        geometries = args.geometries
        draws = args.draws if args.draws else (32 if c == "bayesian" else 500)
        if geometries is None:
            geometries = 200 if c == "bayesian" else 2000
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


# ---------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm",
        description="Bayesian rendezvous (Gowal & Martinoli, IROS 2011) for robot swarms: "
        "Monte Carlo experiments, condition checks, and (with Zenoh) agents and services.",
    )
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("bayesian-rendezvous-swarm")
    except PackageNotFoundError:
        ver = "unknown"
    p.add_argument("--version", action="version", version=f"%(prog)s {ver}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    e = sub.add_parser(
        "experiment",
        help="reproduce the paper's simulations (Fig. 6b, 6c, ...) with a vectorised Monte Carlo engine",
        description="Run R runs of every selected controller in one vectorised batch and write rmse.csv "
        "(time,controller,mean,std), summary.csv, rmse.png and, with --trajectories, trajectories.png. "
        "Same seed, same numbers.",
    )
    e.add_argument("profile", nargs="?", help=f"built-in scenario: {', '.join(PROFILES)} (default fig6b)")
    e.add_argument("--scenario", metavar="FILE.toml", help="scenario file instead of a profile (see --dump-scenario)")
    e.add_argument("--runs", type=_positive_int, help="runs per controller (default: the scenario's, 1000)")
    e.add_argument("--seed", type=int, help="master seed (default: the scenario's, 0)")
    e.add_argument("--duration", type=_positive_float, help="simulated seconds per run (default 60)")
    e.add_argument("--controller", type=_controllers, help=f"comma-separated, from {','.join(CONTROLLERS)}")
    e.add_argument("--particles", type=_positive_int, help="particles per neighbour for bayesian (default 512)")
    e.add_argument("--walk-sigma", type=_nonneg_float, help="random walk of Eq. 11 [m/sqrt(s)] (default 0.1)")
    e.add_argument("--out", metavar="DIR", help="output folder (default out/<scenario name>)")
    e.add_argument("--trajectories", action="store_true", help="also plot run 0's paths (like Fig. 3)")
    e.add_argument("--jobs", type=_positive_int, help="worker processes (default: one per core)")
    e.add_argument("--block-runs", type=_positive_int, default=25, help="runs per vectorised batch (part of the seed's meaning; default 25)")
    e.add_argument("--dump-scenario", action="store_true", help="print the resolved scenario as TOML and exit")
    e.add_argument("--list", action="store_true", help="list the built-in profiles and exit")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_experiment)

    c = sub.add_parser(
        "check-condition",
        help="check condition (ii) of Theorems 2/3 numerically: does the expected noisy control keep the noise-free sign?",
        description="Over random geometries, estimate E[u~] under the observation noise by Monte Carlo with the "
        "agent's own estimator, and report the fraction of geometries where E[u~]*u < 0 (three standard errors) "
        "and the worst case.",
    )
    c.add_argument("--sigma-range", type=_positive_float, required=True, help="range noise standard deviation [m]")
    c.add_argument("--sigma-bearing", type=_positive_float, required=True, help="bearing noise standard deviation [rad]")
    c.add_argument("--controller", type=_controllers, default=["basic", "motion", "bayesian"], help="comma-separated (default basic,motion,bayesian)")
    c.add_argument("--neighbors", type=_positive_int, default=3, help="neighbours per robot (default 3)")
    c.add_argument("--geometries", type=_positive_int, help="random geometries (default 2000; 200 for bayesian)")
    c.add_argument("--draws", type=_positive_int, help="noise draws per geometry (default 500; 32 for bayesian)")
    c.add_argument("--observations", type=_positive_int, default=1, help="readings per neighbour folded in first (default 1)")
    c.add_argument("--particles", type=_positive_int, default=512, help="particles per neighbour (default 512)")
    c.add_argument("--arena", type=_positive_float, default=3.0, help="side of the square the neighbours are drawn in [m]")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--strict", action="store_true", help="exit 1 if any geometry violates the condition")
    c.set_defaults(func=cmd_check_condition)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except (CLIError, ScenarioError) as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
