"""Who is on the bus: the liveliness checks behind "a process that must be unique refuses to start twice".

One agent per robot (``swarm/<swarm>/<robot>/alive/agent``) and one simulator per swarm
(``swarm/<swarm>/world/alive/simulator``). A process asks, before declaring its own token, whether
the token is already alive; two processes started in the same instant can both pass (a liveliness
query is not a lock), which the simulator's drop accounting and the access-control rules cover.
"""

from __future__ import annotations

import threading
import time

import zenoh

QUERY_TIMEOUT = 2.0  # [s] how long to wait for the routers' answers about a token
SETTLE = 0.5  # [s] how long a fresh session listens for the tokens already alive before deciding there is none


class AlreadyRunning(RuntimeError):
    """Another process holds the token this one must hold alone."""


def token_alive(session: zenoh.Session, key: str, timeout: float = QUERY_TIMEOUT, settle: float = SETTLE) -> bool:
    """Is a liveliness token matching ``key`` alive on the bus (as far as ``session`` can see)?

    A query alone is not enough: a peer session that has just connected may not have received the
    router's token declarations yet, and a query then finds nothing (measured: 13 misses in 20). A
    liveliness subscriber with ``history`` is sent the tokens that are alive as soon as it is
    declared, so the answer is the query's or, within ``settle`` seconds, the subscriber's.
    """
    seen = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    with session.liveliness().declare_subscriber(key, on_token, history=True):
        if any(reply.ok is not None for reply in session.liveliness().get(key, timeout=timeout)):
            return True
        return seen.wait(settle)


def claim(session: zenoh.Session, key: str, what: str) -> None:
    """Refuse (``AlreadyRunning``) when ``key``'s token is alive; ``what`` names the holder in the message."""
    if token_alive(session, key):
        raise AlreadyRunning(f"{what} is already running ({key} is alive)")


def alive_tokens(session: zenoh.Session, keys: list[str], timeout: float = QUERY_TIMEOUT, settle: float = SETTLE) -> set[str]:
    """Which of ``keys`` have a liveliness token alive (as :func:`token_alive` judges one key), asked for
    all of them at once: every key's own subscriber and query (an access rule that lets a process watch
    its own robots' tokens lets it ask), one ``settle`` wait for the lot rather than one per key."""
    seen: set[str] = set()
    lock = threading.Lock()

    def watcher(key: str):  # type: ignore[no-untyped-def]
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                with lock:
                    seen.add(key)

        return on_token

    subs = [session.liveliness().declare_subscriber(key, watcher(key), history=True) for key in keys]
    try:
        queries = [(key, session.liveliness().get(key, timeout=timeout)) for key in keys]
        for key, replies in queries:
            if any(reply.ok is not None for reply in replies):
                with lock:
                    seen.add(key)
        with lock:
            done = len(seen) == len(keys)
        if not done:
            time.sleep(settle)
        with lock:
            return set(seen)
    finally:
        for sub in subs:
            sub.undeclare()


def claim_all(session: zenoh.Session, keys: dict[str, str]) -> None:
    """Refuse (``AlreadyRunning``) when any of ``keys`` (token key -> what holds it) is alive, naming every one taken."""
    alive = alive_tokens(session, list(keys))
    taken = [key for key in keys if key in alive]
    if taken:
        what = "; ".join(f"{keys[key]} is already running ({key} is alive)" for key in taken)
        raise AlreadyRunning(what)
