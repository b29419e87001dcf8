"""``swarm bench``: the runner against bench scripts of a test's own (the figures protocol of ``bench/figures.py``, a
failing bench, a machine's second run, another machine's run kept beside it), then one real bench through it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.ops import bench as runner
from services.ops.bench import BenchSettings, simd_level

HERE = runner.machine_slug(runner.machine())  # this machine's reports folder under runs/

ROOT = Path(__file__).resolve().parents[1]
SWARM = [sys.executable, "-m", "services.cli"]

GOOD = '''
import sys
from figures import figure
print("measuring", flush=True)
figure("step, 3 neighbours", 50.0, "us", baseline=150.0, baseline_name="the loop", ratio=3.0, ratio_name="speed-up over the loop",
       target=">= 3x the loop", met=True)
figure("hosted, per robot", 30.0, "us", baseline=9.0, baseline_name="the floor", ratio=30 / 9, ratio_name="the floor",
       target="<= 3x the floor", met=False)
figure("no target", float("nan"), "ms")
print("quick" if "--quick" in sys.argv else "full")
'''
FAILING = '''
from figures import figure
figure("tick -> twist", 1.5, "ms", target="p50 <= 1 ms", met=False)
raise SystemExit(3)
'''


def bench_dir(tmp_path: Path) -> Path:
    d = tmp_path / "bench"
    d.mkdir()
    shutil.copy(ROOT / "bench" / "figures.py", d / "figures.py")  # the real protocol, not a copy of its format
    (d / "agent_step.py").write_text(GOOD)
    (d / "real.py").write_text(FAILING)
    return d


def test_the_runner_collects_figures_says_which_bench_failed_and_keeps_every_report(tmp_path: Path) -> None:
    d = bench_dir(tmp_path)
    res = subprocess.run([*SWARM, "bench", "agent_step", "real", "--quick", "--bench-dir", str(d), "--kernel", "numpy"], capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)  # fmt: skip
    print(res.stdout[-1500:])
    assert res.returncode == 1, res.stdout + res.stderr  # real.py exited 3
    assert "FAILED real: exit status 3 (its report: " in res.stdout and (d / "runs" / HERE / "real-quick.failed.txt").exists()
    assert "targets missed (2)" in res.stdout and "agent_step: hosted, per robot" in res.stdout
    assert "  agent_step: quick" in res.stdout  # its report streamed, --quick passed on
    assert (d / "runs" / HERE / "agent_step-quick.txt").read_text().splitlines() == ["measuring", "quick"]
    data = json.loads((d / "results.json").read_text())
    (run,) = data["runs"]
    m = run["machine"]
    assert m["cores"] >= 1 and m["cpu"] and m["simd"] in ("AVX-512", "AVX2", "AVX", "SSE4.2", "baseline", "unknown")
    assert m["versions"]["numpy"] and run["mode"] == "quick"
    good, bad = run["benches"]
    assert (good["name"], good["rc"], good["ok"], bad["name"], bad["rc"], bad["ok"]) == ("agent_step", 0, True, "real", 3, False)
    assert [f["name"] for f in good["figures"]] == ["step, 3 neighbours", "hosted, per robot", "no target"]
    assert good["figures"][2]["value"] is None  # NaN is not JSON: an unmeasured figure is null
    md = (d / "results.md").read_text()
    assert "| step, 3 neighbours | >= 3x the loop | 50 us (the loop 150 us; 3.00x speed-up over the loop) | met |" in md
    assert "| hosted, per robot | <= 3x the floor | 30 us (the floor 9 us; 3.33x the floor) | **missed** |" in md
    assert m["cpu"] in next(ln for ln in md.splitlines() if ln.startswith("- **[1]**"))


def test_a_second_run_replaces_its_machines_benches_and_keeps_another_machines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = bench_dir(tmp_path)
    out = tmp_path / "out"
    s = BenchSettings(names=("agent_step",), bench_dir=d, out=out, kernel="numpy")
    log = tmp_path / "log.txt"
    with open(log, "w") as echo:
        assert runner.run(s, echo) == 0
        assert runner.run(BenchSettings(names=("agent_step", "real"), bench_dir=d, out=out, kernel="numpy"), echo) == 1
        first = (out / "runs" / HERE / "agent_step.txt").read_text()
        (d / "agent_step.py").write_text("raise SystemExit(5)\n")  # agent_step now fails: its good figures stay
        assert runner.run(s, echo) == 1
        assert (out / "runs" / HERE / "agent_step.txt").read_text() == first and (out / "runs" / HERE / "agent_step.failed.txt").exists()
        (d / "agent_step.py").write_text(GOOD)
        real = runner.machine()
        monkeypatch.setattr(runner, "machine", lambda kernel=None: {**real, "cpu": "Intel(R) Xeon(R) Test CPU", "simd": "AVX-512"})
        assert runner.run(s, echo) == 0
        assert list((out / "runs" / "intel-r-xeon-r-test-cpu").glob("agent_step*.txt")), "another machine's reports in its own folder"
        assert (out / "runs" / HERE / "agent_step.txt").read_text() == first, "... not over this machine's"
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [b["rc"] for b in runs[0]["benches"]] == [0, 3]  # agent_step's good run, real's failure (it has no good one)
    assert [(r["machine"]["cpu"], [b["name"] for b in r["benches"]]) for r in runs] == [
        (real["cpu"], ["agent_step", "real"]),  # the same machine and mode: one run, its benches replaced (good ones kept)
        ("Intel(R) Xeon(R) Test CPU", ["agent_step"]),  # another machine: beside it
    ]
    md = (out / "results.md").read_text()
    assert "[1] value (baseline; ratio) | [1] verdict | [2] value (baseline; ratio) | [2] verdict" in md
    assert "Intel(R) Xeon(R) Test CPU (AVX-512)" in md


def test_an_unreadable_results_file_is_kept_aside_not_lost(tmp_path: Path) -> None:
    d = bench_dir(tmp_path)
    (d / "results.json").write_text("{not json")
    with open(tmp_path / "log.txt", "w") as echo:
        assert runner.run(BenchSettings(names=("agent_step",), bench_dir=d, out=d), echo) == 0
    aside = list(d.glob("results.unreadable-*.json"))
    assert len(aside) == 1 and aside[0].read_text() == "{not json"
    assert len(json.loads((d / "results.json").read_text())["runs"]) == 1


def test_unknown_benches_and_a_missing_bench_dir_are_refused(tmp_path: Path) -> None:
    res = subprocess.run([*SWARM, "bench", "agent_stpe"], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert res.returncode == 2 and "no bench named 'agent_stpe': the benches are agent_step, real, bus, agent_host" in res.stderr
    res = subprocess.run([*SWARM, "bench", "--quick"], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert res.returncode == 2 and "bench/agent_step.py not found: run swarm bench from the project's checkout" in res.stderr, res.stderr


@pytest.mark.parametrize(("flags", "level"), [({"sse4_2", "avx", "avx2", "avx512f"}, "AVX-512"), ({"sse4_2", "avx", "avx2"}, "AVX2"),
                                               ({"sse4_2"}, "SSE4.2"), ({"fpu"}, "baseline"), (set(), "unknown")])  # fmt: skip
def test_the_simd_level_is_the_widest_extension(flags: set[str], level: str) -> None:
    assert simd_level(flags) == level


ZEN1_VM = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 1
model name\t: AMD EPYC
cpu MHz\t\t: 1996.250
flags\t\t: fpu sse4_2 avx avx2

processor\t: 1
vendor_id\t: AuthenticAMD
model name\t: not the first processor
"""
XEON = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 106
model name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz
flags\t\t: avx2 avx512f
"""


@pytest.mark.parametrize(("text", "name"), [
    (ZEN1_VM, "AMD EPYC (family 23 model 1: Zen/Zen+)"),
    (ZEN1_VM.replace("model\t\t: 1\n", "model\t\t: 49\n"), "AMD EPYC (family 23 model 49: Zen 2)"),
    (ZEN1_VM.replace("cpu family\t: 23", "cpu family\t: 25"), "AMD EPYC (family 25 model 1: Zen 3)"),
    (XEON, "Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz (family 6 model 106)"),
    ("processor\t: 0\nmodel name\t: Some CPU\n", "Some CPU"),
])  # fmt: skip
def test_the_cpu_is_named_by_its_family_and_model_too(text: str, name: str) -> None:
    """Machines that all say "AMD EPYC" differ by a factor 1.5-2 here: a figure names which one it came from."""
    assert runner.cpu_name(text) == name


def test_the_real_agent_step_bench_through_the_runner(tmp_path: Path) -> None:
    """bench/agent_step.py itself, few repeats: its four headline figures land, each beside its baseline and target."""
    s = BenchSettings(names=("agent_step",), bench_dir=ROOT / "bench", out=tmp_path, extra={"agent_step": ("--repeats", "200")})
    with open(tmp_path / "log.txt", "w") as echo:
        assert runner.run(s, echo) == 0, (tmp_path / "log.txt").read_text()
    (run,) = json.loads((tmp_path / "results.json").read_text())["runs"]
    figs = run["benches"][0]["figures"]
    print("\n".join(f"{f['name']}: {f['value']:.1f} {f['unit']} vs {f['baseline']:.1f}, {f['ratio']:.2f}x {f['ratio_name']}" for f in figs))
    assert [f["target"] for f in figs] == [">= 3x the loop", ">= 3.5x the loop", "<= 3x the floor", "<= 3x the floor"]
    for f in figs:
        assert f["value"] > 0 and f["baseline"] > 0 and f["met"] in (True, False)
        want = f["baseline"] / f["value"] if "loop" in f["ratio_name"] else f["value"] / f["baseline"]
        assert f["ratio"] == pytest.approx(want)


def test_a_run_on_the_compiled_kernel_sits_beside_the_numpy_run_of_the_same_machine(tmp_path: Path) -> None:
    from agents.core import kernel

    d = bench_dir(tmp_path)
    with open(tmp_path / "log.txt", "w") as echo:
        assert runner.run(BenchSettings(names=("agent_step",), bench_dir=d, kernel="numpy", out=d), echo) == 0
        if kernel.compiled_module() is None:
            with pytest.raises(runner.BenchError, match="not built"):
                runner.run(BenchSettings(names=("agent_step",), bench_dir=d, kernel="compiled", out=d), echo)
            return
        assert runner.run(BenchSettings(names=("agent_step",), bench_dir=d, kernel="compiled", out=d), echo) == 0
    runs = json.loads((d / "results.json").read_text())["runs"]
    assert [r["machine"]["kernel"] for r in runs] == ["numpy", "compiled"]
    assert (d / "runs" / HERE / "agent_step.txt").exists() and (d / "runs" / HERE / "agent_step-compiled.txt").exists()
    assert "filter kernel numpy" in (d / "results.md").read_text() and "filter kernel compiled" in (d / "results.md").read_text()
