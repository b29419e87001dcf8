"""``swarm router``: an embedded Zenoh router (the Python binding's router mode), no zenohd needed."""

from __future__ import annotations

import argparse

from .common import CLIError, add_log_level

NAME = "router"
HELP = "run an embedded Zenoh router (no zenohd needed)"
DESCRIPTION = "A Zenoh router in this process, e.g. swarm router --listen tcp/127.0.0.1:7447. SIGINT/SIGTERM stop it."


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    add_log_level(p, "info")
    add_zenoh_arguments(p, default_mode="router")


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import serve_router, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args

    setup_logging(args.log_level)
    opts = options_from_args(args).with_mode("router")
    if not opts.listen and not opts.config_file:
        raise CLIError("give --listen ENDPOINT (e.g. tcp/127.0.0.1:7447) or --zenoh-config FILE")
    return serve_router(opts, stop_on_signals())
