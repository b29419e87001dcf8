"""Where the tests find the real Zenoh router, ``zenohd`` (built once per machine by ``make zenohd``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DEFAULT = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bayesian-rendezvous" / "zenohd-1.10.2" / "bin" / "zenohd"


def zenohd_or_skip() -> Path:
    """The zenohd binary (``SWARM_ZENOHD``, else the cache's); skip without it, but fail under CI=true."""
    path = Path(os.environ.get("SWARM_ZENOHD") or DEFAULT)
    if path.is_file() and os.access(path, os.X_OK):
        return path
    reason = f"no zenohd at {path}: `make zenohd` builds it (cargo install, about 8 minutes once)"
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)
