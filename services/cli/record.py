"""``swarm record``: the swarm's keys into MCAP; ``--recover`` rebuilds a file whose recorder was killed."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CLIError, add_log_level, add_swarm_argument, help_default, key_expression, positive_float

NAME = "record"
HELP = "record the swarm's keys into MCAP (JSON + JSON Schema; Foxglove and the mcap CLI read it)"
DESCRIPTION = (
    "Subscribe to every key of the swarm (or --key expressions) and write MCAP: one channel per key, "
    "zstd chunks closed every second, message and chunk indexes, a run manifest and per-channel counts and "
    "sequence gaps. SIGINT/SIGTERM finish the file. --recover rebuilds a file whose recorder was killed."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.settings import default
    from services.config.zenoh_config import add_zenoh_arguments
    from services.record.recorder import RecorderSettings

    p.add_argument("out", nargs="?", metavar="OUT.mcap")
    p.add_argument("--key", type=key_expression, action="append", default=[], metavar="EXPR", help="key expression to record (repeatable; default swarm/<swarm>/**)")
    add_swarm_argument(p)
    p.add_argument("--split-size", type=positive_float, metavar="MB", help="start a new file after this many megabytes")
    p.add_argument("--split-duration", type=positive_float, metavar="S", help="start a new file after this many seconds")
    p.add_argument("--chunk-seconds", type=positive_float, default=1.0, help="close a chunk at least this often (default 1 s)")
    p.add_argument("--status-every", type=positive_float, default=default(RecorderSettings, "status_every"), metavar="S",
                   help=f"log a status line (messages, backlog, bytes) every S seconds {help_default(RecorderSettings, 'status_every')}")  # fmt: skip
    p.add_argument("--recover", nargs=2, metavar=("BROKEN", "FIXED"), help="rewrite the readable part of a broken file")
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from schemas.keys import Keys
    from services.config.paths import writable_file
    from services.config.runtime import EXIT_INCOMPLETE, session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.record.mcap_io import recover
    from services.record.recorder import Recorder, RecorderSettings, existing_series, format_report

    setup_logging(args.log_level)
    if args.recover:
        broken, fixed = Path(args.recover[0]), Path(args.recover[1])
        if broken.exists() and fixed.exists() and broken.resolve() == fixed.resolve():
            raise CLIError(f"--recover {broken} {fixed}: the fixed file must be another file (writing it would empty the broken one)")
        writable_file(fixed, "recovered file")
        n, ch = recover(broken, fixed)
        print(f"recovered {n} messages on {ch} channels from {broken} into {fixed}")
        return 0
    if not args.out:
        raise CLIError("give the output file: swarm record OUT.mcap (or --recover BROKEN FIXED)")
    writable_file(Path(args.out), "recording")
    keys = Keys(args.swarm)
    settings = RecorderSettings(
        out=Path(args.out),
        swarm=args.swarm,
        keys=list(args.key),
        manifest={"recorded_by": "swarm record", "swarm": args.swarm, "keys": ",".join(args.key) or keys.all()},
        split_size=int(args.split_size * 1e6) if args.split_size else None,
        split_duration=args.split_duration,
        chunk_seconds=args.chunk_seconds,
        status_every=args.status_every,
    )
    if existing := existing_series(settings):
        raise CLIError(f"{args.out}: {len(existing)} file(s) of a split recording by that name exist already ({existing[0]}"
                       f"{', ...' if len(existing) > 1 else ''}): a new series would overwrite them; move them or choose another name")  # fmt: skip
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        rec = Recorder(sess, settings)
        announce = f"recording {', '.join(args.key) or keys.all()} into {args.out} (Ctrl-C to stop)"
        sink = rec.run(stop, on_ready=lambda: print(announce, flush=True))
    print(format_report(rec, sink))
    return EXIT_INCOMPLETE if rec.error else 0
