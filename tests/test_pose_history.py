"""A long run's pose history is a mapped file, not the simulator's anonymous memory (the 256-robot soak's
simulator grew by its poses: 256 x 3 float64 at 15.6 Hz, ~330 MiB an hour)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.sim.simulator import pose_history


def _anon() -> int:
    """This process's anonymous resident memory [bytes] (RssAnon)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no RssAnon in /proc/self/status")


def test_the_history_holds_what_is_written_and_leaves_no_file(tmp_path: Path) -> None:
    h = pose_history(99, 5, tmp_path)
    assert h.shape == (100, 5, 3) and h.dtype == np.float64
    assert not h.any(), "rows not yet written read as zeros"
    rows = np.random.default_rng(0).normal(size=(100, 5, 3))
    h[:] = rows
    assert np.array_equal(h[:40], rows[:40]) and np.array_equal(np.asarray(h), rows)
    assert list(tmp_path.iterdir()) == [], "the file has no name: no exit leaves it behind"


def test_writing_the_history_does_not_grow_anonymous_memory(tmp_path: Path) -> None:
    steps, robots = 20_000, 256  # 117 MiB: 21 minutes of a 256-robot swarm at 15.6 Hz
    row = np.arange(robots * 3, dtype=np.float64).reshape(robots, 3)
    before = _anon()
    h = pose_history(steps, robots, tmp_path)
    for s in range(0, steps + 1, 1000):
        h[s : s + 1000] = row  # every page written, as the run writes it
    grown = _anon() - before
    assert float(h[-1, -1, -1]) == row[-1, -1]
    print(f"pose history {h.nbytes / 2**20:.0f} MiB written: anonymous memory grew {grown / 2**20:.1f} MiB")
    assert grown < 32 << 20
    del h
    before = _anon()
    inmem = np.empty((steps + 1, robots, 3))
    inmem[:] = row
    assert _anon() - before > 100 << 20, "the same history in memory is anonymous (else this test measures nothing)"
