"""The container image (deploy/Dockerfile), built the way `make image` builds it and run for real.

The build is a one-time cost on a machine: the base image (deploy/base-image.sh) stays in the
engine and the dependency wheels (deploy/wheelhouse.sh) in the cache folder outside the clone; later
builds take the engine's layer cache, and a change of the project reinstalls only its own wheel.
Without a Docker engine the tests skip, except under CI=true, where that is a failure.
Every container is started with --rm and a name of its own, and removed by name afterwards
whatever happened (a timed-out `docker run` leaves its container running)."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.docker_env import IMAGE, docker

pytestmark = pytest.mark.docker  # builds and runs the project's image: needs the Docker engine

ROOT = Path(__file__).resolve().parents[1]
BUILD_TIMEOUT = 2400.0  # [s] a cold build here took 2.5 min (base image ~1-2 min, wheels seconds, image ~1.5 min)
RUN_TIMEOUT = 120.0  # [s] one `docker run`
MAX_SIZE = 700e6  # [bytes] the image is ~460 MB (numpy, scipy, matplotlib); far more means a regression
SCHEMA_KINDS = {"pose", "obs", "odom", "cmd_vel", "belief", "clock"}
PREFIX = f"swarm-test-{uuid.uuid4().hex[:8]}"  # names of this run's containers


class Containers:
    """Runs containers of the image with --rm and a unique name; removes every one it named at the end."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def run(self, *args: str, entrypoint: str | None = None, timeout: float = RUN_TIMEOUT) -> subprocess.CompletedProcess:
        name = f"{PREFIX}-{len(self.names)}"
        self.names.append(name)
        cmd = ["docker", "run", "--rm", "--name", name, "--network", "none"]
        if entrypoint is not None:
            cmd += ["--entrypoint", entrypoint]
        try:
            return subprocess.run([*cmd, IMAGE, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
        finally:
            docker("rm", "--force", name)  # a no-op after --rm; ends one left by a timeout

    def cleanup(self) -> None:
        for name in self.names:
            docker("rm", "--force", name)
        left = docker("ps", "--all", "--quiet", "--filter", f"name={PREFIX}")
        assert left.stdout.strip() == "", f"containers left behind: {left.stdout}"


@pytest.fixture(scope="module")
def containers() -> Iterator[Containers]:
    c = Containers()
    try:
        yield c
    finally:
        c.cleanup()


def test_help(image: dict[str, object], containers: Containers) -> None:
    for args in (["--help"], []):  # [] : the image's CMD, which is --help
        r = containers.run(*args)
        assert r.returncode == 0, f"docker run {IMAGE} {' '.join(args)}: {r.returncode}\n{r.stdout}{r.stderr}"
        assert r.stdout.startswith("usage: swarm"), r.stdout
        for command in ("sim", "agent", "router", "record", "experiment", "schema"):
            assert f"    {command} " in r.stdout, f"{command!r} missing from the image's help:\n{r.stdout}"


def test_schema_is_the_work_tree_s(image: dict[str, object], containers: Containers) -> None:
    r = containers.run("schema")
    assert r.returncode == 0, f"{r.returncode}\n{r.stdout}{r.stderr}"
    schemas = json.loads(r.stdout)
    assert set(schemas) == SCHEMA_KINDS
    assert all(s.get("type") == "object" and s.get("properties") for s in schemas.values()), schemas
    # the image installed the project as the tree has it (same schemas as the tree's own CLI)
    host = subprocess.run([sys.executable, "-m", "services.cli", "schema"], capture_output=True, text=True, cwd=ROOT,
                          timeout=RUN_TIMEOUT, stdin=subprocess.DEVNULL)
    assert host.returncode == 0, host.stderr
    assert schemas == json.loads(host.stdout)
    one = containers.run("schema", "pose")
    assert one.returncode == 0 and set(json.loads(one.stdout)) == {"pose"}, one.stdout + one.stderr


def test_the_image_runs_the_compiled_filter_kernel(image: dict[str, object], containers: Containers) -> None:
    """The project's wheel carries the kernel cargo built on the host (no build tools in the image), and it runs there."""
    code = "from agents.core import kernel; print(kernel.active(), kernel.describe())"
    r = containers.run("-c", code, entrypoint="/opt/swarm/bin/python")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == "compiled", r.stdout


def test_runs_as_a_non_root_user(image: dict[str, object], containers: Containers) -> None:
    r = containers.run("-u", entrypoint="id")
    assert r.returncode == 0, r.stderr
    uid = int(r.stdout.strip())
    assert uid != 0, "the container runs as root"
    config = image["inspect"]["Config"]  # type: ignore[index]
    assert config["User"] not in ("", "0", "root") and not config["User"].startswith(("0:", "root")), config["User"]
    assert config["Entrypoint"] == ["swarm"] and config["Cmd"] == ["--help"], (config["Entrypoint"], config["Cmd"])
    # and it can write where it starts (a run's output folder)
    w = containers.run("-c", "touch probe && pwd", entrypoint="sh")
    assert w.returncode == 0, w.stderr


def test_small_no_build_tools(image: dict[str, object], containers: Containers, capsys: pytest.CaptureFixture[str]) -> None:
    r = containers.run("-c", "for t in pip pip3 gcc cc make git; do command -v $t; done; ls -A /tmp", entrypoint="sh")
    assert r.stdout.strip() == "", f"in the image, not needed to run: {r.stdout}"
    size = int(image["inspect"]["Size"])  # type: ignore[index]
    steps = [line for line in str(image["output"]).splitlines() if line.startswith(("base-image:", "wheelhouse:", "image:"))]
    with capsys.disabled():
        print(f"\nimage {IMAGE}: {size / 1e6:.0f} MB ({size} bytes); make image took {image['seconds']:.0f} s:")
        for line in steps:
            print(f"    {line}")
    assert size < MAX_SIZE, f"the image is {size / 1e6:.0f} MB"
