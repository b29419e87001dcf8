"""``swarm schema``: the JSON Schema of every bus message."""

from __future__ import annotations

import argparse
import json

from .common import CLIError

NAME = "schema"
HELP = "print the JSON Schema of every bus message"
DESCRIPTION = "JSON Schema (2020-12) of each message, by key kind, for clients in other languages."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", nargs="?", help="one of pose, obs, odom, cmd_vel, belief, clock")


def run(args: argparse.Namespace) -> int:
    from schemas.codec import json_schemas

    schemas = json_schemas()
    if args.kind:
        if args.kind not in schemas:
            raise CLIError(f"unknown message kind {args.kind!r}; one of {', '.join(schemas)}")
        schemas = {args.kind: schemas[args.kind]}
    print(json.dumps(schemas, indent=2))
    return 0
