"""The Docker engine for the tests that need one: the client, the engine check, and the project's images.

Without an engine those tests skip with the reason, except under CI=true, where that is a failure.
The images are built the way ``make image`` / ``make zenohd-image`` build them, once per test session:
a one-time cost per machine (the base image and the wheels are cached outside the clone), then the
engine's layer cache.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGE = "bayesian-rendezvous/swarm:latest"
ZENOHD_IMAGE = "bayesian-rendezvous/zenohd:1.10.2"
BUILD_TIMEOUT = 2400.0  # [s] a cold build here: base image ~2 min, wheels ~1 min, image ~1 min


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def docker(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def engine_or_skip() -> None:
    """Skip without a Docker engine; under CI=true a missing engine fails instead."""
    reason = None
    if shutil.which("docker") is None:
        reason = "no docker client on PATH"
    else:
        try:
            info = docker("info", "--format", "{{.ServerVersion}}")
        except subprocess.TimeoutExpired:
            reason = "the Docker engine did not answer `docker info` within 60 s"
        else:
            if info.returncode != 0 or not info.stdout.strip():
                reason = f"the Docker engine does not answer `docker info`: {info.stderr.strip()[-500:]}"
    if reason is not None:
        if in_ci():
            pytest.fail(f"CI=true and {reason}: the image tests need a Docker engine", pytrace=False)
        pytest.skip(reason)


def make_image(target: str, image: str, *make_vars: str) -> dict[str, object]:
    """``make TARGET [VAR=VALUE ...]`` (the image's build), then ``docker image inspect IMAGE``: its build time, output and inspection."""
    engine_or_skip()
    start = time.monotonic()
    try:
        build = subprocess.run(["make", "--no-print-directory", "-C", str(ROOT), target, *make_vars], capture_output=True, text=True,
                               timeout=BUILD_TIMEOUT, stdin=subprocess.DEVNULL)  # fmt: skip
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"make {target} took more than {BUILD_TIMEOUT:.0f} s:\n{(e.stdout or b'')[-4000:]!r}", pytrace=False)
    seconds = time.monotonic() - start
    out = build.stdout + build.stderr
    if build.returncode != 0:
        pytest.fail(f"make {target} failed ({build.returncode}) after {seconds:.0f} s:\n{out[-6000:]}", pytrace=False)
    inspect = docker("image", "inspect", image)
    assert inspect.returncode == 0, inspect.stderr
    return {"seconds": seconds, "output": out, "inspect": json.loads(inspect.stdout)[0]}
