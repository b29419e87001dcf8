"""Sensing graphs: who observes whom (Sec. II-A).

A graph over N robots is an adjacency matrix ``A`` (N, N) of bool, ``A[i, j]`` true when robot i
observes robot j (j in N_i). Theorems 1-3 need it symmetric and weakly connected.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray


class GraphError(ValueError):
    """A sensing graph that breaks a condition the control law needs, with the reason."""


def complete(n: int) -> NDArray[np.bool_]:
    """Every robot observes every other one (the paper's experiments)."""
    _check_n(n)
    return ~np.eye(n, dtype=bool)


def cycle(n: int, directed: bool = False) -> NDArray[np.bool_]:
    """Ring i -> i+1 (mod n); undirected adds i+1 -> i. Directed rings drive cyclic pursuit (Fig. 7c)."""
    _check_n(n)
    a = np.zeros((n, n), dtype=bool)
    i = np.arange(n)
    a[i, (i + 1) % n] = True
    if not directed:
        a |= a.T
    np.fill_diagonal(a, False)
    return a


GRAPH_KINDS = ("complete", "cycle", "directed-cycle", "range", "edges")


def make_graph(
    kind: str,
    n: int,
    edges: Iterable[tuple[int, int]] | None = None,
    positions: NDArray | None = None,
    max_range: float | None = None,
) -> NDArray[np.bool_]:
    """The graph of one of :data:`GRAPH_KINDS` over ``n`` robots; ``edges`` for "edges", ``positions`` (N, 2) [m]
    and ``max_range`` [m] for "range" (fixed from the positions given)."""
    if kind == "complete":
        return complete(n)
    if kind in ("cycle", "directed-cycle"):
        return cycle(n, directed=kind == "directed-cycle")
    if kind == "edges":
        if not edges:
            raise GraphError("graph 'edges' needs a list of [i, j] pairs")
        return from_edges(n, edges)
    if kind == "range":
        if max_range is None:
            raise GraphError("graph 'range' needs a range [m]")
        if positions is None:
            raise GraphError("graph 'range' is fixed from the initial positions; give them")
        return range_limited(positions, max_range)
    raise GraphError(f"unknown graph {kind!r}; one of {', '.join(GRAPH_KINDS)}")


def range_limited(positions: NDArray, max_range: float) -> NDArray[np.bool_]:
    """i observes j when they are at most ``max_range`` [m] apart; positions (N, 2) [m]."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise GraphError(f"positions must have shape (N, 2), got {p.shape}")
    if not max_range > 0:
        raise GraphError(f"max_range must be > 0 m, got {max_range}")
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    a = d <= max_range
    np.fill_diagonal(a, False)
    return a


def from_edges(n: int, edges: Iterable[tuple[int, int]], symmetric: bool = True) -> NDArray[np.bool_]:
    """Explicit edge list of (i, j) pairs, i observes j; ``symmetric`` adds (j, i) for each."""
    _check_n(n)
    a = np.zeros((n, n), dtype=bool)
    for k, edge in enumerate(edges):
        try:
            i, j = (int(v) for v in edge)
        except (TypeError, ValueError):
            raise GraphError(f"edge #{k} {edge!r} is not a pair of robot indices") from None
        for v in (i, j):
            if not 0 <= v < n:
                raise GraphError(f"edge #{k} ({i}, {j}) names robot {v}, but robots are 0..{n - 1}")
        if i == j:
            raise GraphError(f"edge #{k} ({i}, {j}) is a self-loop: a robot does not observe itself")
        a[i, j] = True
        if symmetric:
            a[j, i] = True
    return a


def is_symmetric(a: NDArray[np.bool_]) -> bool:
    return bool(np.array_equal(a, a.T))


def is_weakly_connected(a: NDArray[np.bool_]) -> bool:
    """Connected once every edge is made bidirectional (Sec. II-A)."""
    return len(_components(a | a.T)) == 1


def check_graph(a: NDArray[np.bool_], require_symmetric: bool = True) -> None:
    """Raise :class:`GraphError` naming the problem if ``a`` breaks the theorems' conditions."""
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise GraphError(f"adjacency must be square (N, N), got shape {a.shape}")
    if np.any(np.diag(a)):
        i = int(np.flatnonzero(np.diag(a))[0])
        raise GraphError(f"robot {i} observes itself (self-loop)")
    if require_symmetric and not is_symmetric(a):
        i, j = (int(v) for v in np.argwhere(a != a.T)[0])
        who, whom = (i, j) if a[i, j] else (j, i)
        raise GraphError(f"graph is not symmetric: robot {who} observes robot {whom} but not the reverse")
    comps = _components(a | a.T)
    if len(comps) > 1:
        parts = "; ".join("{" + ", ".join(str(v) for v in c) + "}" for c in comps)
        raise GraphError(f"graph is not weakly connected: {len(comps)} separate groups {parts}")


def neighbor_table(a: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """Per-robot neighbour slots: ``(idx (N, K), valid (N, K))`` with K the largest out-degree.

    ``idx[i, k]`` is robot i's k-th neighbour (padding slots point at i itself and are not valid).
    """
    a = np.asarray(a, dtype=bool)
    n = a.shape[0]
    k = max(int(a.sum(axis=1).max(initial=0)), 1)
    idx = np.repeat(np.arange(n)[:, None], k, axis=1)
    valid = np.zeros((n, k), dtype=bool)
    for i in range(n):
        js = np.flatnonzero(a[i])
        idx[i, : len(js)] = js
        valid[i, : len(js)] = True
    return idx, valid


def _check_n(n: int) -> None:
    if int(n) < 2:
        raise GraphError(f"a swarm needs at least 2 robots, got {n}")


def _components(sym: NDArray[np.bool_]) -> list[list[int]]:
    n = sym.shape[0]
    seen = np.zeros(n, dtype=bool)
    comps: list[list[int]] = []
    for s in range(n):
        if seen[s]:
            continue
        stack, comp = [s], []
        seen[s] = True
        while stack:
            v = stack.pop()
            comp.append(v)
            for w in np.flatnonzero(sym[v] & ~seen):
                seen[w] = True
                stack.append(int(w))
        comps.append(sorted(comp))
    return comps
