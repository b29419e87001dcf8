"""Who is on the bus: the liveliness checks behind "a process that must be unique refuses to start twice".

One agent per robot (``swarm/<swarm>/<robot>/alive/agent``) and one simulator per swarm
(``swarm/<swarm>/world/alive/simulator``). A process asks, before declaring its own token, whether
the token is already alive; two processes started in the same instant can both pass (a liveliness
query is not a lock), which the simulator's drop accounting and the access-control rules cover.
"""

from __future__ import annotations

import zenoh

QUERY_TIMEOUT = 2.0  # [s] how long to wait for the routers' answers about a token


class AlreadyRunning(RuntimeError):
    """Another process holds the token this one must hold alone."""


def token_alive(session: zenoh.Session, key: str, timeout: float = QUERY_TIMEOUT) -> bool:
    """Is a liveliness token matching ``key`` alive on the bus (as far as ``session`` can see)?"""
    replies = session.liveliness().get(key, timeout=timeout)
    return any(reply.ok is not None for reply in replies)


def claim(session: zenoh.Session, key: str, what: str) -> None:
    """Refuse (``AlreadyRunning``) when ``key``'s token is alive; ``what`` names the holder in the message."""
    if token_alive(session, key):
        raise AlreadyRunning(f"{what} is already running ({key} is alive)")
