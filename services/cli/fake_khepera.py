"""``swarm fake-khepera``: a Khepera III's serial line on a TCP port, for tests and dry runs."""

from __future__ import annotations

import argparse

from .common import add_log_level, nonneg_int, pose3

NAME = "fake-khepera"
HELP = "a fake Khepera III on a TCP port (answers D E R I N B; moves and counts encoder ticks)"
DESCRIPTION = "One client at a time, as a serial line; the robot integrates its wheel motion and counts encoder ticks."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=nonneg_int, default=0, help="0 picks a free one (printed)")
    p.add_argument("--pose", type=pose3, default=(0.0, 0.0, 0.0), metavar="X,Y,THETA", help="true starting pose [m, m, rad]")
    add_log_level(p, "info")


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import setup_logging, stop_on_signals
    from services.real.fakes.khepera import FakeKhepera, FakeKheperaSettings

    from .common import CLIError

    setup_logging(args.log_level)
    stop = stop_on_signals()
    try:
        with FakeKhepera(FakeKheperaSettings(host=args.host, port=args.port, pose=args.pose)) as fake:
            print(f"fake khepera listening on {args.host}:{fake.port}", flush=True)
            fake.serve(stop)
    except OSError as exc:
        raise CLIError(f"fake khepera {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0
