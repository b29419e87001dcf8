"""Processes a test started and their children, read from /proc: what is still running, and for how long.

A process counts as gone when its /proc entry is absent, a zombie, or a reused pid (another start time).
"""

from __future__ import annotations

import ctypes
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PR_SET_CHILD_SUBREAPER = 36


def stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time) of a process from /proc/<pid>/stat; None when there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text.rsplit(")", 1)[1].split()  # after the command name, which may hold spaces and parentheses
    return rest[0], int(rest[1]), int(rest[19])  # fields 3, 4 and 22


def children_of(pid: int) -> list[int]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := stat(int(name))) is not None and st[1] == pid:
            out.append(int(name))
    return sorted(out)


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


class ProcessTree:
    """Every process a test started and every child of those seen so far, by (pid, start time)."""

    def __init__(self) -> None:
        self.known: dict[int, int] = {}

    def add_tree(self, pid: int) -> None:
        st = stat(pid)
        if st is None or st[0] in "ZX":
            return
        self.known[pid] = st[2]
        for c in children_of(pid):
            self.add_tree(c)

    def is_running(self, pid: int) -> bool:
        st = stat(pid)
        return st is not None and st[0] not in "ZX" and st[2] == self.known.get(pid, st[2])

    def running(self) -> list[int]:
        return [pid for pid in self.known if self.is_running(pid)]

    def wait_gone(self, pids: list[int], timeout: float) -> dict[int, float]:
        """Seconds until each of ``pids`` was gone (polled every 5 ms); the ones still running are left out."""
        t0 = time.monotonic()
        gone: dict[int, float] = {}
        while len(gone) < len(pids) and time.monotonic() - t0 < timeout:
            for pid in pids:
                if pid not in gone and not self.is_running(pid):
                    gone[pid] = time.monotonic() - t0
            time.sleep(0.005)  # polling for the deadline, not a synchronisation
        return gone

    def describe(self, pids: list[int] | set[int]) -> str:
        return "; ".join(f"{pid}: {cmdline(pid)}" for pid in sorted(pids))


@contextmanager
def subreaper() -> Iterator[None]:
    """This test process adopts the orphans of its descendants meanwhile (so their exit statuses can be read)."""
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    try:
        yield
    finally:
        libc.prctl(PR_SET_CHILD_SUBREAPER, 0, 0, 0, 0)


def reap(pids: list[int], timeout: float) -> dict[int, int]:
    """Exit statuses of ``pids`` (children of this process, e.g. adopted orphans under :func:`subreaper`) as they end."""
    statuses: dict[int, int] = {}
    t0 = time.monotonic()
    while len(statuses) < len(pids) and time.monotonic() - t0 < timeout:
        for pid in pids:
            if pid in statuses:
                continue
            try:
                done, status = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                continue  # not our child (yet): adopted when its parent is gone
            if done:
                statuses[pid] = os.waitstatus_to_exitcode(status)
        time.sleep(0.005)  # polling for the deadline, not a synchronisation
    return statuses


def as_user(uid: int) -> list[str]:
    """The command prefix that runs what follows as ``uid`` (group ``uid``, no supplementary groups): root's way of
    being a lab operator, no account needed. It keeps one capability, CAP_DAC_READ_SEARCH (read and traverse any
    file), as an ambient one: the checkout and its venv may sit in a folder only root can read (a CI clone in a 0700
    temporary folder), and the user must still load the code under test; what it writes is that uid's, as a user's."""
    return ["setpriv", f"--reuid={uid}", f"--regid={uid}", "--clear-groups", "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search"]
