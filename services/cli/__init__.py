"""The ``swarm`` command: a registry of commands, one module per command.

Every command module has ``NAME``, ``HELP`` (one line for ``swarm --help``), ``DESCRIPTION``,
``add_arguments(parser)`` and ``run(args) -> int``. ``run`` only builds its service's settings
from the arguments and calls the service; what a command does lives in the service. The heavy
parts of a service (matplotlib, the experiment engine, the simulator) are imported inside ``run``;
the error types ``main`` turns into one line pull in numpy, msgspec, mcap and zenoh (about 0.2 s).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from collections.abc import Sequence
from types import ModuleType

from agents.presence import AlreadyRunning
from services.config.paths import PathError
from services.config.scenario import ScenarioError
from services.config.settings import SettingsError
from services.config.zenoh_config import ZenohSetupError
from services.record.mcap_io import RecordingError

from .common import CLIError

# in the order `swarm --help` lists them
COMMANDS = (
    "sim",
    "lab",
    "agent",
    "simulator",
    "router",
    "record",
    "replay",
    "analyze",
    "refilter",
    "tracker",
    "sense",
    "gateway",
    "ros2",
    "fake_swistrack",
    "fake_khepera",
    "fake_lab",
    "fake_ros2",
    "experiment",
    "sweep",
    "check_condition",
    "controllers",
    "status",
    "view",
    "compose",
    "certs",
    "secure_config",
    "schema",
    "bench",
)


def command_modules() -> list[ModuleType]:
    return [importlib.import_module(f"{__name__}.{name}") for name in COMMANDS]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bayesian-rendezvous-swarm")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm",
        description="Bayesian rendezvous (Gowal & Martinoli, IROS 2011) for robot swarms on Zenoh: the simulated swarm, "
        "one robot's agent, the simulator and router services, MCAP recording, replay and analysis, and the paper's "
        "Monte Carlo experiments. Every command has --help.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for mod in command_modules():
        cp = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.DESCRIPTION)
        mod.add_arguments(cp)
        cp.set_defaults(func=mod.run)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:
        # the reader of our output left (`swarm ... | head`): what it did not read it did not want; no traceback,
        # and nothing more to write at exit (stdout now goes nowhere). 141 = 128 + SIGPIPE, as a shell's own tools
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def _main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from services.config.runtime import EXIT_INCOMPLETE, PARENT_DEATH_SIGNAL, die_with_parent, parent_fd_from_env

    fd = parent_fd_from_env()
    orphaned = die_with_parent(fd)  # started by a launcher (swarm sim, swarm lab): end with it
    try:
        rc = int(args.func(args))
        return EXIT_INCOMPLETE if orphaned() else rc
    except (CLIError, ScenarioError, ZenohSetupError, AlreadyRunning, PathError, RecordingError, SettingsError) as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if fd is not None:  # the command is over: a launcher's death now has nothing left to stop
            signal.signal(PARENT_DEATH_SIGNAL, signal.SIG_IGN)
