"""MkDocs hook: the figures the benchmarks and experiments write (bench/results/*.png) become part of the site
as ``results/NAME.png``, so a page shows them without a second copy in docs/ (and a link to one that does not
exist fails the strict build)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

BENCH = Path(__file__).resolve().parents[1] / "bench"


def on_files(files: Files, config: Any) -> Files:
    for png in sorted((BENCH / "results").glob("*.png")):
        files.append(File(f"results/{png.name}", src_dir=str(BENCH), dest_dir=config["site_dir"], use_directory_urls=config["use_directory_urls"]))
    return files
