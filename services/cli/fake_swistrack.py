"""``swarm fake-swistrack``: a SwisTrack server streaming a capture file, for tests and dry runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_log_level, positive_float

NAME = "fake-swistrack"
HELP = "stream a SwisTrack capture as a SwisTrack server would (tests, dry runs)"
DESCRIPTION = (
    "A TCP server that sends every client the capture's tracking steps (their own lines and checksums) at --rate "
    "steps per second; with --loop it starts again at the end, otherwise the connection stays open and silent."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .common import nonneg_int

    p.add_argument("--replay", type=Path, required=True, metavar="FILE.nmea", help="the capture to stream")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=nonneg_int, default=3000, help="port to listen on; 0 picks a free one (default 3000)")
    p.add_argument("--rate", type=positive_float, default=30.0, help="tracking steps per second (default 30)")
    p.add_argument("--loop", action="store_true", help="start the capture again at its end")
    add_log_level(p, "info")


def run(args: argparse.Namespace) -> int:
    from services.config.paths import readable_file
    from services.config.runtime import setup_logging, stop_on_signals
    from services.real.fakes.swistrack import FakeSwisTrack, FakeSwisTrackSettings

    from .common import CLIError

    setup_logging(args.log_level)
    readable_file(args.replay, "capture")
    settings = FakeSwisTrackSettings(replay=args.replay, host=args.host, port=args.port, rate=args.rate, loop=args.loop)
    stop = stop_on_signals()
    try:
        server = FakeSwisTrack(settings)
        with server:
            print(f"fake swistrack listening on {args.host}:{server.port}, {len(server.steps)} steps from {args.replay}", flush=True)
            server.serve(stop)
    except (ValueError, OSError) as exc:
        raise CLIError(str(exc)) from None
    return 0
