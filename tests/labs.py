"""The example lab file at endpoints a test chose (or free ones), for the tests of ``swarm lab`` and its launcher."""

from __future__ import annotations

from pathlib import Path

import msgspec

from services.config.lab import Lab, encode_lab, load_lab
from services.config.runtime import free_port_run, free_tcp_port  # noqa: F401  (free_port_run: the tests import it from here)

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "labs" / "mixed-2real-2sim.toml"


def example_lab(swistrack_port: int | None = None, khepera_base: int | None = None, **changes: object) -> Lab:
    """The shipped example lab with its SwisTrack and Khepera endpoints at these ports (free ones by default), a
    swarm name of its own, and any top-level field changed."""
    lab = load_lab(EXAMPLE)
    base = free_port_run(len(lab.real())) if khepera_base is None else khepera_base
    robots, i = [], 0
    for r in lab.robots:
        if r.kind == "real":
            r = msgspec.structs.replace(r, khepera=f"127.0.0.1:{base + i}")
            i += 1
        robots.append(r)
    tracker = msgspec.structs.replace(lab.tracker, swistrack=f"127.0.0.1:{free_tcp_port() if swistrack_port is None else swistrack_port}")
    return msgspec.structs.replace(lab, robots=robots, tracker=tracker, swarm=f"lab{free_tcp_port()}", **changes)


def write_lab(tmp_path: Path, lab: Lab) -> Path:
    path = tmp_path / "lab.toml"
    path.write_text(encode_lab(lab))
    return path
