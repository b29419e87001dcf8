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
from .zenoh_config import ZenohSetupError


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {bad or text!r}; choose from {','.join(CONTROLLERS)}")
    return names


def _number(convert, ok, what: str):
    """An argparse type: ``convert`` the text, then require ``ok`` of the value, else say ``what`` was expected."""

    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_positive_float = _number(float, lambda v: v > 0 and np.isfinite(v), "a positive number")
_nonneg_float = _number(float, lambda v: v >= 0 and np.isfinite(v), "a number >= 0")


def _add_log_level(p: argparse.ArgumentParser, default: str = "info") -> None:
    p.add_argument("--log-level", default=default, choices=("debug", "info", "warning", "error"), help=f"(default {default})")


def _revalidated(scn: Scenario, changes: dict[str, object]) -> Scenario:
    """Apply command-line overrides, then decode again so they obey the same constraints as a file."""
    if not changes:
        return scn
    from .scenario import decode_scenario

    return decode_scenario(encode_scenario(msgspec.structs.replace(scn, **changes)), "command line")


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
    return _revalidated(scn, changes)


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


# ---------------------------------------------------------------- runtime commands


def _scenario_or_default(path: str | None) -> Scenario:
    return load_scenario(path) if path else Scenario()


def cmd_agent(args: argparse.Namespace) -> int:
    from agents.core.seeding import agent_generator, robot_index_from_name
    from agents.node import AgentNode, AgentSettings
    from schemas.keys import check_name

    from .runtime import session, setup_logging, stop_on_signals
    from .zenoh_config import options_from_args

    setup_logging(args.log_level)
    try:
        check_name(args.robot, "robot")
        check_name(args.swarm, "swarm")
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    scn = _scenario_or_default(args.scenario)
    if args.sigma_range is not None or args.sigma_bearing is not None:
        noise = msgspec.structs.replace(
            scn.noise,
            sigma_range=args.sigma_range or scn.noise.sigma_range,
            sigma_bearing=args.sigma_bearing or scn.noise.sigma_bearing,
            covariance=None,
            measured=False,
        )
        scn = msgspec.structs.replace(scn, noise=noise)
    controller = args.controller or (scn.controllers[0] if args.scenario else "bayesian")
    names = scn.robot_names()
    neighbors = None
    distance = None
    if args.scenario and args.robot in names:
        i = names.index(args.robot)
        wcfg = scn.world_config()
        assert wcfg.adjacency is not None
        neighbors = [names[j] for j in np.flatnonzero(wcfg.adjacency[i])]
        index = i
        if scn.agent.law == "formation":
            from agents.core.control_laws import square_offsets

            off = square_offsets(len(names), scn.agent.formation_diagonal)
            distance = {names[j]: float(np.linalg.norm(off[i] - off[j])) for j in range(len(names)) if j != i}
    else:
        index = robot_index_from_name(args.robot)
    cfg = scn.agent_config(controller)
    seed = scn.seed if args.seed is None else args.seed
    settings = AgentSettings(
        robot=args.robot,
        agent=cfg,
        generator=agent_generator(seed, 0, scn.controller_index(controller), index),
        swarm=args.swarm,
        clock=args.clock,
        period=args.period,
        belief_every=args.belief_every,
        neighbors=neighbors,
        formation_distance=distance,
        status_every=args.status_every,
    )
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        return AgentNode(sess, settings).run(stop)


def cmd_simulator(args: argparse.Namespace) -> int:
    from .runtime import session, setup_logging, stop_on_signals
    from .simulator import Simulator, SimulatorSettings
    from .zenoh_config import options_from_args

    setup_logging(args.log_level)
    scn = _resolve_scenario(args)
    settings = SimulatorSettings(
        scenario=scn,
        controller=args.controller[0] if args.controller else scn.controllers[0],
        swarm=args.swarm,
        clock="realtime" if args.realtime else "lockstep",
        cmd_timeout=args.cmd_timeout,
        tick_timeout=args.tick_timeout,
        wait_agents=args.wait_agents,
        speed=args.speed,
    )
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        res = Simulator(sess, settings).run(stop)
    print(f"simulated {res.times[-1]:.2f} s in {res.wall_seconds:.1f} s; final RMSE {res.rmse[-1]:.3f} m; {res.stats}")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from .runtime import session, setup_logging, stop_on_signals
    from .zenoh_config import options_from_args

    setup_logging(args.log_level)
    opts = options_from_args(args).with_mode("router")
    if not opts.listen and not opts.config_file:
        raise CLIError("give --listen ENDPOINT (e.g. tcp/127.0.0.1:7447) or --zenoh-config FILE")
    stop = stop_on_signals()
    with session(opts) as sess:
        print(f"zenoh router {sess.zid()} listening on {', '.join(opts.listen) or 'the configured endpoints'}", flush=True)
        stop.wait()
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .launcher import LaunchSettings, launch, summarize
    from .plots import plot_rmse, plot_trajectories
    from .runtime import setup_logging, stop_on_signals

    setup_logging(args.log_level)
    if args.scenario:
        scn = load_scenario(args.scenario)
    else:
        scn = PROFILES["fig6b"]
    changes: dict[str, object] = {"runs": 1}
    if args.duration is not None:
        changes["duration"] = args.duration
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.robots is not None:
        changes["world"] = msgspec.structs.replace(scn.world, robots=args.robots)
    scn = _revalidated(scn, changes)
    controller = args.controller[0] if args.controller else "bayesian"
    out = Path(args.out)
    clock = "realtime" if args.realtime else "lockstep"
    print(
        f"swarm sim: {scn.world.robots} agent processes ({controller}), {clock}, {scn.duration:g} s, "
        f"noise {_noise_text(scn)}, seed {scn.seed}" + (f", joining {args.connect[0]}" if args.connect else ", embedded router"),
        flush=True,
    )
    steps = scn.steps
    bar = tqdm(total=steps, unit="step", desc="sim", disable=args.quiet, file=sys.stderr)
    from agents.core.world import pairwise_rmse

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        bar.update(k - bar.n)
        if k % 16 == 0 or k == steps:
            bar.set_postfix_str(f"t={t:5.1f}s RMSE={float(pairwise_rmse(pose)):.3f}m")

    stop = stop_on_signals()
    settings = LaunchSettings(
        scenario=scn,
        controller=controller,
        clock=clock,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        out=out,
        log_level=args.log_level,
        record=Path(args.record) if args.record else None,
    )
    res = launch(settings, stop, progress)
    bar.close()
    summ = summarize(res)
    times, rmse = res.times, res.rmse
    with open(out / "rmse.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "controller", "mean", "std"])
        for t, r in zip(times, rmse):
            w.writerow([f"{t:.3f}", controller, f"{r:.6f}", "0.000000"])
    plot_trajectories({controller: res.poses}, out / "trajectories.png", scn.world.arena, title=f"swarm sim: {controller}, seed {scn.seed}")
    plot_rmse(times, {controller: rmse[None]}, out / "rmse.png", title=f"swarm sim: {controller}")
    conv = summ["t_below_0.2m"]
    print(
        f"simulated {summ['sim_seconds']:.1f} s in {summ['wall_seconds']:.1f} s wall; RMSE {summ['initial_rmse']:.3f} -> "
        f"{summ['final_rmse']:.3f} m; below 0.2 m " + ("never" if not np.isfinite(conv) else f"at {conv:.1f} s")
    )
    st = res.stats
    print(
        f"twists {st['twists']}, missing {st['missing_twists']}, stale {st['stale_twists']}, deadman stops {st['deadman_stops']}; "
        f"rejected payloads {res.rejections or 0}; agents dropped {res.dropped_agents or 'none'}"
    )
    print(f"wrote {out / 'rmse.csv'}, {out / 'rmse.png'}, {out / 'trajectories.png'}, {out / 'scenario.toml'}")
    if res.recording is not None:
        from .recorder import format_stats

        sink, rec = res.recording  # type: ignore[misc]
        print(format_stats(sink, rec.rejections))
    return 130 if stop.is_set() else 0


def cmd_record(args: argparse.Namespace) -> int:
    from .recorder import Recorder, RecorderSettings, format_stats, recover
    from .runtime import session, setup_logging, stop_on_signals
    from .zenoh_config import options_from_args

    setup_logging(args.log_level)
    if args.recover:
        broken, fixed = Path(args.recover[0]), Path(args.recover[1])
        if not broken.exists():
            raise CLIError(f"no such file: {broken}")
        n, ch = recover(broken, fixed)
        print(f"recovered {n} messages on {ch} channels from {broken} into {fixed}")
        return 0
    if not args.out:
        raise CLIError("give the output file: swarm record OUT.mcap (or --recover BROKEN FIXED)")
    from schemas.keys import Keys

    keys = Keys(args.swarm)
    settings = RecorderSettings(
        out=Path(args.out),
        swarm=args.swarm,
        keys=list(args.key),
        manifest={"recorded_by": "swarm record", "swarm": args.swarm, "keys": ",".join(args.key) or keys.all()},
        split_size=int(args.split_size * 1e6) if args.split_size else None,
        split_duration=args.split_duration,
        chunk_seconds=args.chunk_seconds,
    )
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        rec = Recorder(sess, settings)
        print(f"recording {', '.join(args.key) or keys.all()} into {args.out} (Ctrl-C to stop)", flush=True)
        sink = rec.run(stop)
    print(format_stats(sink, rec.rejections))
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis import analyze_file

    out = Path(args.out or Path("out") / (Path(args.input).stem + "-analysis"))
    if not Path(args.input).exists():
        raise CLIError(f"no such file: {args.input}")
    try:
        print(analyze_file(Path(args.input), out, recover=args.recover))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    return 0


def cmd_refilter(args: argparse.Namespace) -> int:
    from .refilter import refilter

    if not Path(args.input).exists():
        raise CLIError(f"no such file: {args.input}")
    try:
        particles = [int(p) for p in args.particles.split(",")]
    except ValueError:
        raise CLIError(f"--particles expects comma-separated integers, got {args.particles!r}") from None
    if any(p < 1 for p in particles):
        raise CLIError("--particles must be positive")
    out = Path(args.out or Path("out") / (Path(args.input).stem + "-refilter"))
    try:
        print(refilter(Path(args.input), args.controller, particles, out, seed=args.seed))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import replay
    from .runtime import session, setup_logging, stop_on_signals
    from .zenoh_config import options_from_args

    setup_logging(args.log_level)
    if not Path(args.input).exists():
        raise CLIError(f"no such file: {args.input}")
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        n, bad = replay(sess, Path(args.input), stop, keys=list(args.key), speed=None if args.as_fast_as_possible else args.speed, loop=args.loop)
    print(f"replayed {n} messages from {args.input}" + (f"; {bad} records that are not valid messages skipped" if bad else ""))
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    import json

    from schemas.codec import json_schemas

    schemas = json_schemas()
    if args.kind:
        if args.kind not in schemas:
            raise CLIError(f"unknown message kind {args.kind!r}; one of {', '.join(schemas)}")
        schemas = {args.kind: schemas[args.kind]}
    print(json.dumps(schemas, indent=2))
    return 0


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

    from .zenoh_config import add_zenoh_arguments

    a = sub.add_parser(
        "agent",
        help="run one robot's agent: Bayes filter + control law on its own Zenoh keys",
        description="Subscribe to swarm/<swarm>/<robot>/obs, odom and the clock; publish cmd_vel and belief; "
        "declare swarm/<swarm>/<robot>/alive/agent. SIGINT/SIGTERM publish a zero twist and exit 0.",
    )
    a.add_argument("--robot", required=True, help="this robot's bus name (letters, digits, _ and -), e.g. r0")
    a.add_argument("--swarm", default="demo", help="swarm name in the keys (default demo)")
    a.add_argument("--controller", choices=CONTROLLERS, help="estimator (default: the scenario's first, or bayesian)")
    a.add_argument("--scenario", metavar="FILE.toml", help="noise model, agent parameters and, for robots r0..rN-1, the graph")
    a.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime", help="react in real time or answer the simulator's ticks")
    a.add_argument("--period", type=_positive_float, default=0.064, help="real-time control period [s] (default 0.064)")
    a.add_argument("--belief-every", type=int, default=4, help="publish the belief every N steps, 0 = never (default 4)")
    a.add_argument("--sigma-range", type=_positive_float, help="range noise of the board [m] (overrides the scenario)")
    a.add_argument("--sigma-bearing", type=_positive_float, help="bearing noise of the board [rad] (overrides the scenario)")
    a.add_argument("--seed", type=int, help="seed of the agent's random stream (default: the scenario's)")
    a.add_argument("--status-every", type=_positive_float, default=10.0, help="log a status line with counters every S seconds (default 10)")
    _add_log_level(a, "info")
    add_zenoh_arguments(a)
    a.set_defaults(func=cmd_agent)

    sm = sub.add_parser(
        "simulator",
        help="run the simulator service: poses, readings and odometry out, twists in",
        description="Simulate a scenario's robots behind their keys. Lockstep (default): tick, wait for every live "
        "agent's twist, integrate. --realtime: paced by the wall clock, deadman stop on stale commands.",
    )
    sm.add_argument("profile", nargs="?", help=f"built-in scenario: {', '.join(PROFILES)} (default fig6b)")
    sm.add_argument("--scenario", metavar="FILE.toml")
    sm.add_argument("--seed", type=int)
    sm.add_argument("--duration", type=_positive_float, help="simulated seconds (default: the scenario's)")
    sm.add_argument("--controller", type=_controllers, help="selects the sensing-noise stream of the seed (default: the scenario's first)")
    sm.add_argument("--swarm", default="demo")
    sm.add_argument("--realtime", action="store_true", help="real-time clock instead of lockstep")
    sm.add_argument("--speed", type=_positive_float, default=1.0, help="real-time factor (default 1)")
    sm.add_argument("--cmd-timeout", type=_positive_float, default=0.5, help="deadman: stop a robot whose command is older [s]")
    sm.add_argument("--tick-timeout", type=_positive_float, default=2.0, help="lockstep: longest wait for the agents' twists [s]")
    sm.add_argument("--wait-agents", type=_nonneg_float, default=20.0, help="wait this long for all agents to be up before starting [s]; 0: start at once")
    _add_log_level(sm, "info")
    add_zenoh_arguments(sm)
    sm.set_defaults(func=cmd_simulator)

    r = sub.add_parser("router", help="run an embedded Zenoh router (no zenohd needed)",
                       description="A Zenoh router in this process, e.g. swarm router --listen tcp/127.0.0.1:7447.")
    _add_log_level(r, "info")
    add_zenoh_arguments(r, default_mode="router")
    r.set_defaults(func=cmd_router)

    si = sub.add_parser(
        "sim",
        help="the main job: embedded router + simulator + one agent process per robot, with progress and a summary",
        description="Start an embedded Zenoh router (or join one with --connect), the simulator and N agent processes; "
        "show sim time and RMSE while running; end with a summary, rmse.csv, rmse.png and trajectories.png in --out.",
    )
    si.add_argument("--robots", type=_positive_int, help="number of robots (default 4)")
    si.add_argument("--controller", type=_controllers, help="estimator of every agent (default bayesian)")
    si.add_argument("--duration", type=_positive_float, help="simulated seconds (default 60)")
    si.add_argument("--seed", type=int, help="seed (default 0)")
    si.add_argument("--realtime", action="store_true", help="real-time clocks instead of lockstep")
    si.add_argument("--scenario", metavar="FILE.toml", help="scenario file (default: the Fig. 6b profile)")
    si.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="where the embedded router listens, so outside tools can watch")
    si.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="join an existing router instead of starting one")
    si.add_argument("--out", default="out/sim", metavar="DIR", help="output folder (default out/sim)")
    si.add_argument("--record", metavar="OUT.mcap", help="record every key of the run into an MCAP file")
    si.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_log_level(si, "warning")
    si.set_defaults(func=cmd_sim)

    rc = sub.add_parser(
        "record",
        help="record the swarm's keys into MCAP (JSON + JSON Schema; Foxglove and the mcap CLI read it)",
        description="Subscribe to every key of the swarm (or --key expressions) and write MCAP: one channel per key, "
        "zstd chunks closed every second, message and chunk indexes, a run manifest and per-channel counts and "
        "sequence gaps. SIGINT/SIGTERM finish the file. --recover rebuilds a file whose recorder was killed.",
    )
    rc.add_argument("out", nargs="?", metavar="OUT.mcap")
    rc.add_argument("--key", action="append", default=[], metavar="EXPR", help="key expression to record (repeatable; default swarm/<swarm>/**)")
    rc.add_argument("--swarm", default="demo")
    rc.add_argument("--split-size", type=_positive_float, metavar="MB", help="start a new file after this many megabytes")
    rc.add_argument("--split-duration", type=_positive_float, metavar="S", help="start a new file after this many seconds")
    rc.add_argument("--chunk-seconds", type=_positive_float, default=1.0, help="close a chunk at least this often (default 1 s)")
    rc.add_argument("--recover", nargs=2, metavar=("BROKEN", "FIXED"), help="rewrite the readable part of a broken file")
    _add_log_level(rc, "info")
    add_zenoh_arguments(rc)
    rc.set_defaults(func=cmd_record)

    an = sub.add_parser("analyze", help="RMSE over time, convergence time and plots from a recording's poses",
                        description="Read the pose channels of a recording: rmse.csv (time,controller,mean,std), summary, paths and RMSE PNGs.")
    an.add_argument("input", metavar="IN.mcap")
    an.add_argument("--out", metavar="DIR", help="output folder (default out/<name>-analysis)")
    an.add_argument("--recover", action="store_true", help="read a file with a missing summary (killed recorder)")
    an.set_defaults(func=cmd_analyze)

    rp = sub.add_parser("replay", help="republish a recording on its original keys",
                        description="Republish recorded messages on their original keys with the original timing scaled by --speed. "
                        "Replaying only obs and odom (--key swarm/demo/*/obs --key swarm/demo/*/odom) drives live agents from a recording.")
    rp.add_argument("input", metavar="IN.mcap")
    rp.add_argument("--speed", type=_positive_float, default=1.0, help="time scale (default 1 = recorded timing)")
    rp.add_argument("--as-fast-as-possible", action="store_true", help="no pacing")
    rp.add_argument("--key", action="append", default=[], metavar="EXPR", help="only keys matching this expression (repeatable)")
    rp.add_argument("--loop", action="store_true", help="start again at the end (until interrupted)")
    _add_log_level(rp, "info")
    add_zenoh_arguments(rp)
    rp.set_defaults(func=cmd_replay)

    rf = sub.add_parser("refilter", help="re-run a recording's readings through other filters, side by side",
                        description="Run the agent core offline over each robot's recorded readings and odometry for every variant, "
                        "and report each variant's estimate error against the recorded poses and its commands against the recorded ones.")
    rf.add_argument("input", metavar="IN.mcap")
    rf.add_argument("--controller", type=_controllers, default=["bayesian", "motion", "ukf"], help="comma-separated (default bayesian,motion,ukf)")
    rf.add_argument("--particles", default="512", help="comma-separated particle counts for bayesian (default 512)")
    rf.add_argument("--seed", type=int, help="seed of the filters' streams (default: the recording's)")
    rf.add_argument("--out", metavar="DIR", help="output folder (default out/<name>-refilter)")
    rf.set_defaults(func=cmd_refilter)

    sc = sub.add_parser("schema", help="print the JSON Schema of every bus message", description="JSON Schema (2020-12) of each message, by key kind.")
    sc.add_argument("kind", nargs="?", help="one of pose, obs, odom, cmd_vel, belief, clock")
    sc.set_defaults(func=cmd_schema)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except (CLIError, ScenarioError, ZenohSetupError) as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
