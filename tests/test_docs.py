"""The docs cannot drift from the code: the generated pages equal what the code generates, the site builds
with ``mkdocs build --strict`` (no broken link, no page outside the nav), every runnable command block runs
and prints what the page says (tests/doc_blocks.py), and the README stays a short front page."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from doc_blocks import MARK, Command, mismatch, runnable_commands, unmarked_console_blocks

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md"))
RUNNABLE = [p for p in PAGES if MARK in p.read_text()]


def test_the_generated_pages_equal_what_the_code_generates() -> None:
    p = subprocess.run([sys.executable, str(DOCS / "gen.py"), "--check"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_the_cli_reference_has_every_command_and_its_help() -> None:
    from services.cli import command_modules

    text = (DOCS / "cli.md").read_text()
    for mod in command_modules():
        assert f"## swarm {mod.NAME}\n" in text and f"usage: swarm {mod.NAME} " in text, mod.NAME


@pytest.mark.slow
def test_the_site_builds_strict(tmp_path: Path) -> None:
    """Every page in the nav, every link and anchor resolves (--strict turns mkdocs' warnings into errors)."""
    mkdocs = shutil.which("mkdocs", path=str(Path(sys.executable).parent)) or "mkdocs"
    p = subprocess.run([mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    assert (tmp_path / "site" / "lab" / "index.html").exists()
    assert (tmp_path / "site" / "search" / "search_index.json").exists()


def test_the_doc_block_rules_reject_what_they_should() -> None:
    """The harness itself: numbers are free, words are not, order matters, '...' skips."""
    printed = "simulated 60.0 s in 3.7 s wall\nRMSE 1.701 -> 0.050 m\nwrote out/sim/rmse.csv\n"
    assert mismatch(["simulated 30.0 s in 9.1 s wall", "...", "wrote out/sim/rmse.csv"], printed) is None
    assert mismatch(["RMSE 1.701 -> 0.050 m", "simulated 60.0 s in 3.7 s wall"], printed) == "simulated 60.0 s in 3.7 s wall"
    assert mismatch(["RMSE 1.7 -> 0.05 km"], printed) == "RMSE 1.7 -> 0.05 km"
    assert Command("swarm lab --fake x.toml  # exit 3").exit_status == 3
    assert mismatch(["... wrote out/sim/rmse.csv"], printed) is None and mismatch(["... wrote out/sim/x.csv"], printed) is not None


def test_every_console_block_is_run_or_says_why_not() -> None:
    unmarked = {p.relative_to(DOCS).as_posix(): lines for p in PAGES if (lines := unmarked_console_blocks(p))}
    assert not unmarked, f"console blocks neither <!-- runnable --> nor <!-- not runnable: why -->: {unmarked}"


def _page_commands(page: Path) -> list[Command]:
    cmds = runnable_commands(page)
    assert cmds, f"{page.name} is marked runnable but has no $ line"
    return cmds


@pytest.mark.slow
@pytest.mark.parametrize("page", RUNNABLE, ids=[p.relative_to(DOCS).as_posix() for p in RUNNABLE])
def test_a_pages_runnable_commands_run_and_print_what_it_says(page: Path, tmp_path: Path) -> None:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}", COLUMNS="100",
               MPLBACKEND="Agg", SWARM_DOCS_ROOT=str(ROOT))
    groups: list[int] = []  # each command's process group: what it left running (`&`) is ended with the page
    try:
        for cmd in _page_commands(page):
            p = subprocess.Popen(["bash", "-c", cmd.line], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True, start_new_session=True)  # fmt: skip
            groups.append(p.pid)
            printed, _ = p.communicate(timeout=600)
            assert p.returncode == cmd.exit_status, f"{page.name}: $ {cmd.line}\nexit {p.returncode}\n{printed[-3000:]}"
            bad = mismatch(cmd.expected, printed)
            assert bad is None, f"{page.name}: $ {cmd.line}\nthe page shows {bad!r}; it printed:\n{printed[-3000:]}"
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pgid in groups:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pgid, sig)
            time.sleep(0.5) if sig == signal.SIGTERM and groups else None


def test_the_readme_is_a_short_front_page_whose_links_resolve() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not re.match(r"[a-z]+://", target):
            assert (ROOT / target).exists(), f"README links to {target}, which is not in the repository"
