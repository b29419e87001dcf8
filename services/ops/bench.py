"""``swarm bench``: every benchmark (or a named subset) in one run, its figures in ``bench/results.json`` and
the markdown tables of ``bench/results.md``, each figure beside its baseline and target, under the machine it
was measured on.

A benchmark is a script ``bench/<name>.py`` of the project's checkout; each one prints its report and, through
``bench/figures.py``, appends its headline figures as JSON lines to the file named in ``SWARM_BENCH_FIGURES``.
This runner starts each as a fresh interpreter (``--quick`` passed on when asked), streams its report to the
terminal and to ``<out>/runs/<machine>/<name>.txt``, and collects the figures. ``results.json`` holds one run per machine
and mode (CPU model, cores and quick or full): a new run replaces that machine's previous one and keeps the
others', so an AMD and an Intel figure sit side by side in the tables.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import IO, Any

# name -> what it measures; the order they run in. The quick set runs in about two minutes on 2 cores.
BENCHES = {
    "agent_step": "one robot's filter + control step vs the per-neighbour loop; 64 hosted robots vs the random-number floor",
    "real": "SwisTrack step -> pose, tracker throughput, gateway cmd_vel -> D, each beside a raw Zenoh put",
    "bus": "lockstep steps/s and tick -> twist beside a raw Zenoh round trip; missed periods in real time",
    "agent_host": "hosted lockstep at 32/64(/128) robots beside one process per robot",
}
QUICK = ("agent_step", "real", "bus")
VERSIONS = ("numpy", "eclipse-zenoh", "msgspec", "mcap", "filterpy")


class BenchError(Exception):
    """A bench that cannot be run as asked (an unknown name, no bench/ directory)."""


@dataclass(frozen=True)
class BenchSettings:
    """Which benches (names of :data:`BENCHES`; empty: all, or :data:`QUICK` with ``quick``), where the scripts
    are, where the results go, and the seconds after which one bench is stopped."""

    names: tuple[str, ...] = ()
    quick: bool = False
    bench_dir: Path = Path("bench")
    out: Path = Path("bench")
    timeout: float = 3600.0
    strict: bool = False  # a missed target makes the exit status 1
    extra: dict[str, tuple[str, ...]] = field(default_factory=dict)  # name -> more arguments for that bench
    kernel: str | None = None  # the particle filter's kernel the benches run with (SWARM_KERNEL); None: as set, else auto


def simd_level(flags: set[str]) -> str:
    """The widest x86 vector extension of a CPU's ``/proc/cpuinfo`` flags (what numpy's kernels can use)."""
    for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4.2")):
        if flag in flags:
            return name
    return "baseline" if flags else "unknown"


def _cpuinfo(text: str | None = None) -> dict[str, str]:
    """The first processor's fields of ``/proc/cpuinfo`` (or of ``text`` in its format; empty where there is none)."""
    out: dict[str, str] = {}
    try:
        for line in (Path("/proc/cpuinfo").read_text() if text is None else text).splitlines():
            key, sep, value = line.partition(":")
            if not sep:
                if out:
                    break  # the end of the first processor's block
                continue
            out.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return out


def cpu_flags() -> set[str]:
    return set(_cpuinfo().get("flags", "").split())


def _amd_core(family: int, model: int) -> str | None:
    """AMD's core generation from the CPU family and model (a VM's model name is often only "AMD EPYC")."""
    if family == 23:
        return "Zen 2" if model >= 0x30 else "Zen/Zen+"
    if family == 25:
        return "Zen 4" if 0x10 <= model < 0x20 or model >= 0x60 else "Zen 3"
    if family == 26:
        return "Zen 5"
    return None


def cpu_name(cpuinfo: str | None = None) -> str:
    """The CPU as a figure names it: its model name, family and model, which tell two CPUs of one name apart
    (machines that all say "AMD EPYC" here differ: this one is a 2.0 GHz Zen 1, an earlier one ran the same
    benches 1.5-2x faster), e.g. ``AMD EPYC (family 23 model 1: Zen/Zen+)``."""
    info = _cpuinfo(cpuinfo)
    name = info.get("model name") or platform.processor() or "unknown CPU"
    try:
        family, model = int(info["cpu family"]), int(info["model"])
    except (KeyError, ValueError):
        return name
    core = _amd_core(family, model) if info.get("vendor_id") == "AuthenticAMD" else None
    # no clock: it varies from one reading to the next where the CPU scales it, and a machine is one name
    return f"{name} (family {family} model {model}{': ' + core if core else ''})"


def machine(kernel: str | None = None) -> dict[str, Any]:
    """This machine as a figure names it: CPU model, SIMD level, cores, OS, Python and the libraries' versions, and
    the particle filter's kernel the figures were measured with (``kernel``, else ``$SWARM_KERNEL``, else auto: the
    compiled one where built)."""
    from agents.core import kernel as kernels

    model, flags = cpu_name(), cpu_flags()
    versions = {}
    for pkg in VERSIONS:
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = None
    return {"cpu": model, "simd": simd_level(flags), "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "versions": versions,
            "kernel": _kernel_name(kernels, kernel), "kernel_built": kernels.describe()}  # fmt: skip


def _kernel_name(kernels: Any, choice: str | None) -> str:
    """The kernel a bench runs with here (auto resolved), or the asked one when it cannot run (the bench will say)."""
    try:
        return str(kernels.active(choice))
    except (ValueError, RuntimeError):
        return choice or os.environ.get(kernels.ENV, "?")


def machine_slug(m: dict[str, Any]) -> str:
    """A folder name for a machine's reports: its CPU's name, lower case, runs of other characters as one ``-``
    (``AMD EPYC (family 23 model 1: Zen/Zen+)`` -> ``amd-epyc-family-23-model-1-zen-zen``)."""
    return re.sub(r"[^a-z0-9]+", "-", str(m["cpu"]).lower()).strip("-") or "unknown-cpu"


def machine_line(m: dict[str, Any]) -> str:
    v = m["versions"]
    return (f"{m['cpu']} ({m['simd']}), {m['cores']} cores; Python {m['python']}, numpy {v.get('numpy')}, "
            f"zenoh {v.get('eclipse-zenoh')}; filter kernel {m.get('kernel', 'numpy')}")  # fmt: skip


def selected(s: BenchSettings) -> list[str]:
    names = list(s.names) or list(QUICK if s.quick else BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        raise BenchError(f"no bench named {', '.join(map(repr, unknown))}: the benches are {', '.join(BENCHES)}")
    missing = [n for n in names if not (s.bench_dir / f"{n}.py").is_file()]
    if missing:
        raise BenchError(f"{s.bench_dir}/{missing[0]}.py not found: run swarm bench from the project's checkout (or give --bench-dir)")
    return names


def run_one(s: BenchSettings, name: str, log: IO[str], echo: IO[str]) -> dict[str, Any]:
    """Run ``bench/<name>.py``: its report to ``log`` and ``echo`` line by line; its figures, exit status and wall time."""
    args = [sys.executable, str(s.bench_dir / f"{name}.py"), *(["--quick"] if s.quick else []), *s.extra.get(name, ())]
    date = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    with tempfile.TemporaryDirectory(prefix="swarm-bench-") as tmp:
        figures_file = Path(tmp) / "figures.jsonl"
        env = {**os.environ, "SWARM_BENCH_FIGURES": str(figures_file), "PYTHONUNBUFFERED": "1"}
        if s.kernel:
            env["SWARM_KERNEL"] = s.kernel
        t0 = time.monotonic()
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        assert proc.stdout is not None
        timer_done = [False]

        def kill() -> None:
            timer_done[0] = True
            try:
                os.killpg(proc.pid, 9)
            except ProcessLookupError:
                pass

        timer = threading.Timer(s.timeout, kill)
        timer.daemon = True
        timer.start()
        try:
            for line in proc.stdout:
                log.write(line)
                echo.write(f"  {name}: {line}")
                echo.flush()
            rc = proc.wait()
        except BaseException:
            kill()  # Ctrl-C: nothing of the bench is left running
            proc.wait()
            raise
        finally:
            timer.cancel()
        wall = time.monotonic() - t0
        figures = []
        bad = 0
        if figures_file.exists():
            for line in figures_file.read_text().splitlines():
                try:
                    figures.append(json.loads(line))
                except json.JSONDecodeError:
                    bad += 1
    return {"name": name, "date": date, "rc": rc, "timed_out": timer_done[0], "wall_s": round(wall, 1), "figures": figures,
            "bad_figure_lines": bad, "args": args[1:]}  # fmt: skip


def run(s: BenchSettings, echo: IO[str] = sys.stdout) -> int:
    """Run the benches, write ``results.json`` and ``results.md`` under ``s.out``; 1 when a bench failed or
    printed no figures (or, ``strict``, missed a target), else 0."""
    names = selected(s)
    if s.kernel is not None:
        from agents.core.kernel import selected as kernel_selected

        try:
            kernel_selected(s.kernel)
        except (ValueError, RuntimeError) as e:
            raise BenchError(str(e)) from None
    m = machine(s.kernel)
    started = datetime.now(timezone.utc)
    echo.write(f"swarm bench: {', '.join(names)} ({'quick' if s.quick else 'full'}) on {machine_line(m)}\n")
    runs_dir = s.out / "runs" / machine_slug(m)  # one folder per machine: another machine's reports are never replaced
    runs_dir.mkdir(parents=True, exist_ok=True)
    benches = []
    reports: dict[str, Path] = {}
    for name in names:
        echo.write(f"[{len(benches) + 1}/{len(names)}] {name}: {BENCHES[name]}\n")
        echo.flush()
        # a machine's numpy and compiled runs side by side: the compiled kernel's reports are NAME-compiled.txt
        report = runs_dir / f"{name}{'-quick' if s.quick else ''}{'' if m['kernel'] == 'numpy' else '-' + m['kernel']}.txt"
        partial = report.with_suffix(".partial.txt")
        with open(partial, "w", encoding="utf-8") as log:
            b = run_one(s, name, log, echo)
        b["ok"] = b["rc"] == 0 and bool(b["figures"]) and not b["bad_figure_lines"]
        # a failed run's report is kept beside the last good one, never over it
        reports[name] = partial.replace(report if b["ok"] else report.with_suffix(".failed.txt"))
        benches.append(b)
        echo.write(f"[{len(benches)}/{len(names)}] {name}: exit {b['rc']}, {len(b['figures'])} figures, {b['wall_s']:.0f} s\n")
    this = {"machine": m, "mode": "quick" if s.quick else "full", "date": started.strftime("%Y-%m-%d %H:%M UTC"), "benches": benches,
            "reports": str(runs_dir.relative_to(s.out))}  # fmt: skip
    path = s.out / "results.json"
    runs = []
    for r in load_runs(path):
        if (r["machine"]["cpu"], r["machine"]["cores"], r["machine"].get("kernel", "numpy"), r["mode"]) != (
            m["cpu"], m["cores"], m["kernel"], this["mode"]):  # fmt: skip
            runs.append(r)
            continue
        # this machine's previous run: a subset replaces only its own benches in it, and a failed bench does not
        # replace that bench's last good figures (the failure is said below and its report kept)
        ran_ok = {b["name"] for b in benches if b["ok"]}
        kept = [b for b in r["benches"] if b["name"] not in ran_ok and (b["name"] not in names or b.get("ok", True))]
        kept_names = {b["name"] for b in kept}
        this["benches"] = kept + [b for b in benches if b["ok"] or b["name"] not in kept_names]
    this["benches"].sort(key=lambda b: list(BENCHES).index(b["name"]))
    runs.append(this)
    path.write_text(json.dumps({"runs": runs}, indent=1) + "\n", encoding="utf-8")
    (s.out / "results.md").write_text(tables(runs), encoding="utf-8")
    failed = [b["name"] for b in benches if not b["ok"]]
    missed = [f"{b['name']}: {f['name']}" for b in benches for f in b["figures"] if f.get("met") is False]
    echo.write(summary({**this, "benches": benches}))
    echo.write(f"wrote {path} and {s.out / 'results.md'}; reports in {runs_dir}\n")
    for b in benches:
        if b["ok"]:
            continue
        if b["rc"] != 0:
            why = "stopped after the --timeout" if b["timed_out"] else f"exit status {b['rc']}"
        else:
            why = "it printed no figures" if not b["figures"] else f"{b['bad_figure_lines']} unreadable figure lines"
        echo.write(f"FAILED {b['name']}: {why} (its report: {reports[b['name']]}; the table keeps its last good figures, if any)\n")
    if missed:
        echo.write(f"targets missed ({len(missed)}): " + "; ".join(missed) + "\n")
    return 1 if failed or (s.strict and missed) else 0


def load_runs(path: Path) -> list[dict[str, Any]]:
    """The runs of an earlier results.json; none when there is none (an unreadable one is kept aside, not lost)."""
    if not path.exists():
        return []
    try:
        runs = json.loads(path.read_text(encoding="utf-8"))["runs"]
        assert isinstance(runs, list)
        return runs
    except (ValueError, KeyError, TypeError, AssertionError):
        aside = path.with_suffix(f".unreadable-{int(time.time())}.json")
        path.rename(aside)
        return []


def _fmt(v: float | None, unit: str = "") -> str:
    if v is None:
        return "—"
    text = f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
    return f"{text} {unit}".strip()


def verdict(f: dict[str, Any]) -> str:
    if f.get("met") is None:
        return ""
    return "met" if f["met"] else "**missed**"


def summary(run: dict[str, Any]) -> str:
    lines = [f"\n{machine_line(run['machine'])}; {run['date']}; {run['mode']}\n"]
    for b in run["benches"]:
        for f in b["figures"]:
            base = f" (baseline {_fmt(f['baseline'], f['unit'])}: {f['baseline_name']})" if f.get("baseline") is not None else ""
            ratio = f"; {f['ratio']:.2f}x {f['ratio_name']}" if f.get("ratio") is not None else ""
            target = f"; target {f['target']}: {'met' if f['met'] else 'MISSED'}" if f.get("met") is not None else ""
            lines.append(f"  {b['name']:10s} {f['name']}: {_fmt(f['value'], f['unit'])}{base}{ratio}{target}\n")
    return "".join(lines)


def tables(runs: list[dict[str, Any]]) -> str:
    """The markdown the docs include: per bench, a row per figure and a column per machine run."""
    out = ["<!-- written by swarm bench from bench/results.json: do not edit; run swarm bench -->\n\n",
           "Each figure beside its baseline measured in the same run, one column pair per machine:\n\n"]
    for i, r in enumerate(runs, 1):
        dates = sorted(b.get("date", r["date"]) for b in r["benches"]) or [r["date"]]
        when = dates[0] if dates[0] == dates[-1] else f"{dates[0]} to {dates[-1]}"
        out.append(f"- **[{i}]** {machine_line(r['machine'])}; {r['machine']['platform']}; {when}; {r['mode']} run\n")
    names = [n for n in BENCHES if any(b["name"] == n for r in runs for b in r["benches"])]
    for name in names:
        out.append(f"\n**`bench/{name}.py`** — {BENCHES[name]}\n\n")
        rows: dict[str, dict[str, Any]] = {}
        for r in runs:
            for b in r["benches"]:
                if b["name"] == name:
                    for f in b["figures"]:
                        rows.setdefault(f["name"], {"target": f.get("target", "")})
        cols = [i for i, r in enumerate(runs, 1) if any(b["name"] == name for b in r["benches"])]
        out.append("| figure | target | " + " | ".join(f"[{i}] value (baseline; ratio) | [{i}] verdict" for i in cols) + " |\n")
        out.append("|---|---|" + "---|---|" * len(cols) + "\n")
        for fname, row in rows.items():
            cells = []
            for i in cols:
                f = next((f for b in runs[i - 1]["benches"] if b["name"] == name for f in b["figures"] if f["name"] == fname), None)
                if f is None:
                    cells += ["", ""]
                    continue
                extra = []
                if f.get("baseline") is not None:
                    extra.append(f"{f['baseline_name']} {_fmt(f['baseline'], f['unit'])}")
                if f.get("ratio") is not None:
                    extra.append(f"{f['ratio']:.2f}x {f['ratio_name']}")
                cells += [_fmt(f["value"], f["unit"]) + (f" ({'; '.join(extra)})" if extra else ""), verdict(f)]
            out.append(f"| {fname} | {row['target']} | " + " | ".join(cells) + " |\n")
    return "".join(out)
