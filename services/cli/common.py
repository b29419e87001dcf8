"""What the command modules share: the user-error type, argument types, and scenario resolution from flags.

Nothing here knows what a command does; it only turns text on the command line into settings.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from typing import TypeVar

import msgspec
import numpy as np

from agents.core.particle_belief import DEFAULT_PARTICLES, DEFAULT_WALK_SIGMA
from services.config.scenario import PROFILES, Scenario, load_scenario, revalidate

V = TypeVar("V")
REBUILD_HINT = "rebuild it with swarm record --recover BROKEN FIXED"


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def controllers(text: str) -> list[str]:
    """An argparse type: a comma-separated list of controllers, every one known."""
    from agents.core import plugins

    names = [c.strip() for c in text.split(",") if c.strip()]
    installed = plugins.estimators()
    bad = [c for c in names if c not in installed]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {bad or text!r}; choose from {','.join(installed)} (swarm controllers lists them)")
    return names


def one_controller(text: str) -> str:
    """An argparse type: exactly one controller (a command that runs one estimator refuses a list)."""
    names = controllers(text)
    if len(names) != 1:
        raise argparse.ArgumentTypeError(f"expected one controller, got {len(names)} ({text!r}); every agent of this command runs the same one")
    return names[0]


def number(convert: Callable[[str], V], ok: Callable[[V], bool], what: str) -> Callable[[str], V]:
    """An argparse type: ``convert`` the text, then require ``ok`` of the value, else say ``what`` was expected."""

    def parse(text: str) -> V:
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


positive_int = number(int, lambda v: v >= 1, "a positive integer")
nonneg_int = number(int, lambda v: v >= 0, "an integer >= 0")
positive_float = number(float, lambda v: v > 0 and bool(np.isfinite(v)), "a positive number")
nonneg_float = number(float, lambda v: v >= 0 and bool(np.isfinite(v)), "a number >= 0")
share = number(float, lambda v: 0 <= v <= 1, "a share from 0 to 1")


def robot_name(text: str) -> str:
    """An argparse type: a robot name that is safe inside a key (letters, digits, _ and -)."""
    from schemas.keys import check_name

    try:
        return check_name(text, "robot")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def swarm_name(text: str) -> str:
    """An argparse type: a swarm name that is safe inside a key (letters, digits, _ and -)."""
    from schemas.keys import check_name

    try:
        return check_name(text, "swarm")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def key_expression(text: str) -> str:
    """An argparse type: a valid Zenoh key expression (``swarm/demo/*/obs``, ``swarm/**``)."""
    from services.config.zenoh_config import check_key_expr

    try:
        return check_key_expr(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --- endpoints, identities and places: the real-robot commands' argument types


def finite_float(text: str) -> float:
    """An argparse type: a finite number (``nan`` and ``inf`` are refused here, not in the middle of a run)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def endpoint(text: str) -> str:
    """An argparse type: ``HOST:PORT`` (returned as given: a settings field)."""
    host, sep, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not sep or not host or not 0 < number < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return text


def id_map(text: str) -> dict[int, str]:
    """An argparse type: ``ID=ROBOT,...`` (integer ids, robot names); an id given twice is refused."""
    out: dict[int, str] = {}
    for item in text.split(","):
        key, sep, robot = item.strip().partition("=")
        try:
            number = int(key)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected ID=ROBOT pairs like 8=r1,11=r2, got {item!r}") from None
        if not sep or not robot:
            raise argparse.ArgumentTypeError(f"expected ID=ROBOT pairs like 8=r1,11=r2, got {item!r}")
        if number in out:
            raise argparse.ArgumentTypeError(f"id {number} is given twice ({out[number]} and {robot}): one robot per id")
        out[number] = robot_name(robot)
    return out


def xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y in metres, got {text!r}")
    return x, y


def robot_at(text: str) -> tuple[str, tuple[float, float]]:
    robot, sep, pos = text.partition("=")
    if not sep or not robot:
        raise argparse.ArgumentTypeError(f"expected ROBOT=X,Y, got {text!r}")
    return robot_name(robot), xy(pos)


def unique_robots(pairs: list[tuple[str, V]], flag: str) -> dict[str, V]:
    """The ``ROBOT=...`` values of a repeated flag as a dict; CLIError when a robot is given twice."""
    out: dict[str, V] = {}
    for robot, value in pairs:
        if robot in out:
            raise CLIError(f"{flag} {robot} is given twice: once per robot")
        out[robot] = value
    return out


def pose3(text: str) -> tuple[float, float, float]:
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA, got {text!r}") from None
    if not all(np.isfinite(v) for v in (x, y, th)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y,THETA, got {text!r}")
    return x, y, th


def robot_pose(text: str) -> tuple[str, tuple[float, float, float]]:
    robot, sep, pose = text.partition("=")
    if not sep or not robot:
        raise argparse.ArgumentTypeError(f"expected ROBOT=X,Y,THETA, got {text!r}")
    return robot_name(robot), pose3(pose)


def add_settings_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--settings FILE.toml``: the service's settings whole (what a launcher hands its child); flags override it."""
    p.add_argument("--settings", metavar="FILE.toml", help=f"{what}'s settings as a TOML file (every field; the flags given override it)")


def settings_from_args(cls: type[V], args: argparse.Namespace, names: dict[str, str] | list[str], **fixed: object) -> V:
    """``cls`` from ``--settings FILE`` (if given), then every flag in ``names`` that was given (not None: flags
    default to None and their help shows the settings' default), then ``fixed``; validated as one whole
    (:func:`services.config.settings.convert`). ``names``: field names, or flag dest -> field name."""
    from services.config.settings import SettingsError, convert, load_raw

    data: dict[str, object] = load_raw(args.settings) if getattr(args, "settings", None) else {}
    pairs = names.items() if isinstance(names, dict) else ((n, n) for n in names)
    for dest, field in pairs:
        value = getattr(args, dest, None)
        if value is not None:
            data[field] = value
    data.update(fixed)
    try:
        return convert(data, cls, "command line" if not getattr(args, "settings", None) else f"{args.settings} and the command line")  # type: ignore[arg-type]
    except SettingsError as exc:
        # name the flag beside the field: `$.reply_timeout` is what --reply-timeout set
        flags = {field: dest for dest, field in (names.items() if isinstance(names, dict) else ((n, n) for n in names))}
        text = re.sub(r"`\$\.([a-z_]+)`", lambda m: f"`{m.group(1)}`" + (f" (--{flags[m.group(1)].replace('_', '-')})" if m.group(1) in flags else ""), str(exc))
        raise CLIError(text) from None


def help_default(cls: type, name: str, unit: str = "") -> str:
    """``(default X UNIT)`` for a help text, from the settings class's own default."""
    from services.config.settings import default

    v = default(cls, name)
    return f"(default {v:g}{' ' + unit if unit else ''})" if isinstance(v, float) else f"(default {v}{' ' + unit if unit else ''})"


def check_view(where: str | None) -> None:
    """``--view HOST:PORT`` of a launcher: an address that cannot be served is refused before anything starts."""
    if where is None:
        return
    from services.view.server import ViewError, check_http

    try:
        check_http(where, "--view")
    except ViewError as exc:
        raise CLIError(str(exc)) from None


def add_swarm_argument(p: argparse.ArgumentParser, default: str | None = "demo", help: str | None = None) -> None:
    p.add_argument("--swarm", type=swarm_name, default=default, metavar="NAME", help=help or f"swarm name in the keys (default {default})")


def add_log_level(p: argparse.ArgumentParser, default: str = "info") -> None:
    p.add_argument("--log-level", default=default, choices=("debug", "info", "warning", "error"), help=f"(default {default})")


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """A built-in profile as a positional name, or --scenario FILE."""
    p.add_argument("profile", nargs="?", help=f"built-in scenario: {', '.join(PROFILES)} (default fig6b)")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario file instead of a profile (see swarm experiment --dump-scenario)")


def add_run_arguments(p: argparse.ArgumentParser, per_cell: bool = False) -> None:
    """The overrides :func:`scenario_from_args` applies: --controller, --runs, --seed, --duration, --particles,
    --walk-sigma (``per_cell``: worded for a sweep, where they hold in every grid cell)."""
    cell = " and cell" if per_cell else ""
    p.add_argument("--controller", type=controllers, help="comma-separated, e.g. basic,motion,bayesian,ukf (default: the scenario's)")
    p.add_argument("--runs", type=positive_int, help=f"runs per controller{cell} (default: the scenario's, 1000)")
    p.add_argument("--seed", type=int, help="master seed" + (", the same in every cell" if per_cell else "") + " (default: the scenario's, 0)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds per run (default 60)")
    p.add_argument("--particles", type=positive_int, help=f"particles per neighbour for bayesian (default {DEFAULT_PARTICLES})")
    p.add_argument("--walk-sigma", type=nonneg_float, help=f"random walk of Eq. 11 [m/sqrt(s)] (default {DEFAULT_WALK_SIGMA:g})")


def revalidated(scn: Scenario, changes: dict[str, object]) -> Scenario:
    """Apply command-line overrides, validated by the same rules as a file (msgspec's bounds, then the scenario's checks)."""
    if not changes:
        return scn
    return revalidate(msgspec.structs.replace(scn, **changes), "command line")


def resolve_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario named by ``profile`` / ``--scenario``, with the overrides the command has flags for
    (``--runs``, ``--seed``, ``--duration``, ``--controller``, ``--particles``, ``--walk-sigma``)."""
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
    controller = getattr(args, "controller", None)
    if controller:
        changes["controllers"] = [controller] if isinstance(controller, str) else controller
    agent_changes = {}
    if getattr(args, "particles", None) is not None:
        agent_changes["particles"] = args.particles
    if getattr(args, "walk_sigma", None) is not None:
        agent_changes["walk_sigma"] = args.walk_sigma
    if agent_changes:
        changes["agent"] = msgspec.structs.replace(scn.agent, **agent_changes)
    return revalidated(scn, changes)


def filter_kernel(controllers: list[str] | str) -> str:
    """``, filter kernel numpy|compiled`` for a run header when a controller is the particle filter (else empty): the
    kernel SWARM_KERNEL picks here (agents/core/kernel.py), checked before any process starts."""
    from agents.core import kernel

    try:
        name = kernel.active()
    except (ValueError, RuntimeError) as exc:  # an unknown SWARM_KERNEL, or compiled where it was not built
        raise CLIError(str(exc)) from None
    names = [controllers] if isinstance(controllers, str) else controllers
    return f", filter kernel {name}" if "bayesian" in names else ""


def noise_text(scn: Scenario) -> str:
    n = scn.noise_model()
    cov = np.asarray(n.covariance)
    if cov[0, 1] == 0:
        return f"sigma_range {n.sigma_range:g} m, sigma_bearing {n.sigma_bearing:g} rad"
    return f"covariance {cov.tolist()}"
