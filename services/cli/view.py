"""``swarm view``: the swarm live in a browser: one page and a WebSocket, on loopback by default."""

from __future__ import annotations

import argparse

from .common import add_log_level, nonneg_int, swarm_name

NAME = "view"
HELP = "the swarm live in a browser: arena, trails, beliefs, RMSE, health (one page and a WebSocket)"
DESCRIPTION = (
    "Subscribe to the swarm's keys (default: as a client of tcp/127.0.0.1:7447) and serve one page at --http "
    "(default 127.0.0.1:8080; port 0: a free one) with a WebSocket streaming the swarm's state at most 20 times "
    "a second: every robot (position, heading, the last 10 s of its path; simulated and tracked robots told "
    "apart) on a metre grid, each agent's beliefs as the mean and 2-sigma ellipse of each neighbour, the "
    "pairwise RMSE over time, and the swarm's health (processes alive by role, message rates per key kind, "
    "rejected payloads, sequence gaps, stale commands). Works on a live swarm and on swarm replay alike. "
    "The page has no authentication: an address off loopback gets a warning. --foxglove also serves the Foxglove "
    "WebSocket protocol (/tf, a /scene of robots and belief ellipses, the raw channels with their JSON schemas) for "
    "Foxglove's 3D panel and plots. Runs until Ctrl-C (exit 0)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    p.add_argument("--swarm", type=swarm_name, default="demo", metavar="NAME", help="swarm name in the keys (default demo)")
    p.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT", help="where the page is served (default 127.0.0.1:8080; port 0: a free one)")
    p.add_argument("--foxglove", action="store_true", help="also serve the live swarm to Foxglove (ws://127.0.0.1:--foxglove-port)")
    p.add_argument("--foxglove-port", type=nonneg_int, default=8765, help="the Foxglove server's port on 127.0.0.1 (default 8765; 0: a free one)")
    add_log_level(p, "warning")
    add_zenoh_arguments(p, default_mode="client")


def run(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from services.config.runtime import EXIT_OK, session, setup_logging, stop_on_signals, wait_until_stopped
    from services.config.zenoh_config import options_from_args
    from services.view.server import ViewError, check_http, open_viewer

    from .common import CLIError

    setup_logging(args.log_level)
    try:
        check_http(args.http)
    except ViewError as exc:
        raise CLIError(str(exc)) from None
    opts = options_from_args(args)
    if not opts.connect and not opts.config_file:
        opts = type(opts)(opts.mode, ("tcp/127.0.0.1:7447",), opts.listen, opts.config_file, opts.scouting, opts.extra)
    stop = stop_on_signals()
    with session(opts) as sess, ExitStack() as stack:
        if args.foxglove:  # first: a busy port is refused before the page is served
            from services.view.foxglove_live import BridgeStartError, FoxgloveBridge

            try:
                fox = stack.enter_context(FoxgloveBridge(sess, args.swarm, port=args.foxglove_port))
            except BridgeStartError as exc:
                raise CLIError(str(exc)) from None
            print(f"swarm view: Foxglove on {fox.url} (open it in Foxglove: Open connection, Foxglove WebSocket)", flush=True)
        try:
            viewer = open_viewer(sess, args.swarm, args.http)
        except ViewError as exc:
            raise CLIError(str(exc)) from None
        with viewer:
            wait_until_stopped(stop)
    return EXIT_OK
