"""The one Zenoh configuration helper every command uses.

Flags: ``--connect ENDPOINT`` (repeatable), ``--listen ENDPOINT`` (repeatable),
``--mode peer|client|router``, ``--zenoh-config FILE.json5`` (a zenohd-style configuration file,
applied first; the flags override it), ``--scouting`` (multicast scouting, off by default so that
nothing leaves loopback unless asked).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from dataclasses import dataclass, field

import zenoh


class ZenohSetupError(RuntimeError):
    """A configuration or connection problem, with a one-line explanation."""


@dataclass(frozen=True)
class ZenohOptions:
    mode: str | None = "peer"  # None: the configuration file's (``--zenoh-config`` without ``--mode``)
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    scouting: bool = False
    extra: tuple[tuple[str, str], ...] = field(default=())

    def with_mode(self, mode: str | None) -> "ZenohOptions":
        return ZenohOptions(mode, self.connect, self.listen, self.config_file, self.scouting, self.extra)


def add_zenoh_arguments(p: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)")
    g.add_argument("--mode", choices=("peer", "client", "router"),
                   help=f"zenoh session mode (default: the --zenoh-config file's, else {default_mode})")  # fmt: skip
    p.set_defaults(zenoh_default_mode=default_mode)
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="zenohd-style configuration file; the flags above override it")
    g.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="raw config entry, e.g. transport/link/tx/lease:3000 (repeatable)")


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    extra = []
    for item in getattr(args, "cfg", []) or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ZenohSetupError(f"--cfg expects KEY:VALUE, got {item!r}")
        extra.append((key, value))
    return ZenohOptions(
        # a configuration file's mode stands unless --mode is given: a secure client file says client
        mode=args.mode or (None if args.zenoh_config else args.zenoh_default_mode),
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
        scouting=bool(args.scouting),
        extra=tuple(extra),
    )


def check_key_expr(text: str) -> str:
    """``text`` if Zenoh accepts it as a key expression, else ValueError saying why (one line)."""
    try:
        zenoh.KeyExpr(text)
    except Exception as exc:  # zenoh raises its own ZError
        raise ValueError(f"{text!r} is not a valid key expression: {_first_line(exc)}") from None
    return text


def make_config(opts: ZenohOptions) -> zenoh.Config:
    if opts.config_file:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            raise ZenohSetupError(f"cannot load zenoh config {opts.config_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    try:
        if opts.mode is not None:
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        if opts.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
        if not opts.scouting:
            conf.insert_json5("scouting/multicast/enabled", "false")
        for key, value in opts.extra:
            conf.insert_json5(key, value)
    except Exception as exc:
        raise ZenohSetupError(f"invalid zenoh configuration: {exc}") from None
    return conf


def open_session(opts: ZenohOptions, wait_connected: float = 3.0) -> zenoh.Session:
    """Open a session; with ``--connect``, fail with a clear error if no endpoint answers within ``wait_connected`` s."""
    conf = make_config(opts)
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        where = ", ".join(opts.connect) or ", ".join(opts.listen) or "the configured endpoints"
        raise ZenohSetupError(f"cannot open a zenoh {opts.mode or 'configured'} session ({where}): {_first_line(exc)}") from None
    if opts.connect and opts.mode != "router":
        deadline = time.monotonic() + wait_connected
        while not connected(session):
            if time.monotonic() > deadline:
                session.close()
                raise ZenohSetupError(f"no zenoh router or peer answered at {', '.join(opts.connect)} within {wait_connected:g} s")
            time.sleep(0.02)
    return session


def connected(session: zenoh.Session) -> bool:
    """Does ``session`` reach a router or a peer?"""
    info = session.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


def _first_line(exc: BaseException) -> str:
    """The message of a Zenoh error without the Rust source location it ends with."""
    text = str(exc).strip().splitlines()
    if not text:
        return type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", text[0].split("  at ")[0]).rstrip()


