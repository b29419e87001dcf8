"""What the benchmarks read of this machine and its processes from /proc: the CPU's name, a process's resident
memory, every live process with its parent, session and arguments, a process tree."""

from __future__ import annotations

import sys
from pathlib import Path


def cpu_model() -> str:
    """The CPU's name, family and model (:func:`services.ops.bench.cpu_name`: one home for it)."""
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:  # a bench run from anywhere: the project's services beside bench/
        sys.path.insert(0, root)
    from services.ops.bench import cpu_name

    return cpu_name()


def rss(pid: int) -> int | None:
    """Resident memory [bytes] of ``pid``, or None when it is gone (:func:`memory`'s first half)."""
    m = memory(pid)
    return None if m is None else m[0]


def memory(pid: int) -> tuple[int, int] | None:
    """(resident [bytes], of it anonymous [bytes]: RssAnon, what the kernel cannot drop or write back to a file) of
    ``pid``, or None when it is gone. The rest is file pages (the binary's, a mapped file's page cache)."""
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
        return int(fields["VmRSS"].split()[0]) * 1024, int(fields["RssAnon"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def proc_table() -> dict[int, tuple[int, int, list[str]]]:
    """pid -> (parent pid, session id, argument list) of every live process (zombies left out)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            rest = (d / "stat").read_text().rsplit(")", 1)[1].split()  # after the name, which may hold spaces and parentheses
            args = [a.decode(errors="replace") for a in (d / "cmdline").read_bytes().split(b"\0") if a]
        except OSError:
            continue
        if rest[0] not in "ZX":
            out[int(d.name)] = (int(rest[1]), int(rest[3]), args)
    return out


def tree(roots: list[int], table: dict[int, tuple[int, int, list[str]]] | None = None) -> set[int]:
    """The live processes among ``roots`` and every descendant of theirs."""
    table = proc_table() if table is None else table
    keep = {r for r in roots if r in table}
    while new := {pid for pid, (ppid, _, _) in table.items() if ppid in keep} - keep:
        keep |= new
    return keep


def swarm_command(args: list[str]) -> str:
    """The ``swarm`` command of an argument list (``python -m services.cli CMD ...``), or "?"."""
    i = args.index("services.cli") if "services.cli" in args else -1
    return args[i + 1] if 0 <= i < len(args) - 1 else "?"
