"""A command whose reader leaves (``swarm ... | head``) ends quietly: no BrokenPipeError traceback, status 141
(128 + SIGPIPE, what a shell's own tools give)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


@pytest.mark.parametrize("args", [["schema"], ["controllers"]])
def test_a_reader_that_left_gets_no_traceback(args: list[str]) -> None:
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first line: every write is a broken pipe
    try:
        res = subprocess.run([sys.executable, "-m", "services.cli", *args], stdout=w, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    assert "Traceback" not in res.stderr and "BrokenPipeError" not in res.stderr, res.stderr
    assert res.returncode == 141, (res.returncode, res.stderr)
