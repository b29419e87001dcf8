"""The runnable command blocks of the docs: parse them, run them, compare what they print.

A fenced ``console`` block directly under the line ``<!-- runnable -->`` is run by ``tests/test_docs.py``; every
other ``console`` block says why it is not, on the line above it: ``<!-- not runnable: it needs a SwisTrack -->``.
A runnable block:

- a line ``$ COMMAND`` is run with bash, in one temporary folder per page (the page's blocks in order, so a
  block may use a file an earlier one wrote), with this venv's ``swarm`` first on ``PATH``;
- it must exit 0, or N when the line ends with the comment ``# exit N`` (bash ignores the comment);
- the lines below it, up to the next ``$`` line, are what it prints (stdout and stderr together): each must
  match one printed line, in order, where a number in the docs stands for any number (runs differ in
  their figures, not in what they say); ``...`` within a line stands for any text (a time stamp, a path), a
  line ``...`` for lines left out of the page, and so do lines the command prints between two shown ones.
- every process a page's commands leave running (``&``) is ended with the page (its process group is killed).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

MARK = "<!-- runnable -->"
NOT_RUNNABLE = re.compile(r"<!-- not runnable: .+ -->")  # what it needs that a test here does not have
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
EXIT = re.compile(r"#\s*exit\s+(\d+)\s*$")


@dataclass
class Command:
    line: str  # as on the page, without "$ "
    expected: list[str] = field(default_factory=list)

    @property
    def exit_status(self) -> int:
        m = EXIT.search(self.line)
        return int(m.group(1)) if m else 0


def unmarked_console_blocks(page: Path) -> list[int]:
    """Line numbers (from 1) of the page's ```console blocks marked neither runnable nor not runnable (with why)."""
    lines = page.read_text().splitlines()
    return [i + 1 for i, ln in enumerate(lines) if ln.strip() == "```console"
            and not (i and (lines[i - 1].strip() == MARK or NOT_RUNNABLE.fullmatch(lines[i - 1].strip())))]  # fmt: skip


def runnable_commands(page: Path) -> list[Command]:
    """Every command of the page's runnable blocks, in page order. Raises ValueError on a mark with no block."""
    lines = page.read_text().splitlines()
    commands: list[Command] = []
    i = 0
    while i < len(lines):
        if lines[i].strip() != MARK:
            i += 1
            continue
        if i + 1 >= len(lines) or lines[i + 1].strip() != "```console":
            raise ValueError(f"{page.name}:{i + 1}: {MARK} must be followed by a ```console block")
        i += 2
        while i < len(lines) and lines[i].strip() != "```":
            text = lines[i].rstrip()
            if text.startswith("$ "):
                commands.append(Command(text[2:]))
            elif text.strip():
                if not commands:
                    raise ValueError(f"{page.name}:{i + 1}: output before the block's first $ line")
                commands[-1].expected.append(text)
            i += 1
    return commands


def _pattern(shown: str) -> re.Pattern[str]:
    def words(text: str) -> str:
        return NUMBER.pattern.join(re.escape(p) for p in NUMBER.split(text))

    return re.compile(r"\s*" + ".*".join(words(piece.strip()) for piece in shown.strip().split("...")) + r"\s*$")


def mismatch(expected: list[str], printed: str) -> str | None:
    """None when every shown line matches a printed one in order; else the first shown line that does not."""
    out = [ln for ln in re.split(r"[\r\n]", printed) if ln.strip()]
    j = 0
    for shown in expected:
        if shown.strip() == "...":
            continue
        pat = _pattern(shown)
        while j < len(out) and not pat.match(out[j]):
            j += 1
        if j == len(out):
            return shown
        j += 1
    return None
