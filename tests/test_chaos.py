"""The chaos run (bench/chaos.py) at one minute: a mixed swarm (2 fake Khepera IIIs behind cuttable links, 6
simulated robots) under seeded faults of every part, and what it must survive, read from the fake robots' own
logs, the recording and the counters."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from chaos import Chaos, ChaosSettings  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def test_a_mixed_swarm_survives_a_minute_of_chaos_and_says_so(tmp_path: Path) -> None:
    """Seed 2 draws, in 30 s: SIGKILL of r1's agent (r1 is a Khepera), SIGSTOP of r0's gateway, SIGKILL of the
    recorder (a new one, a new file), SIGKILL of the router twice, SIGTERM of the tracker, SIGSTOP of ``swarm
    sense``, r1's link cut; then 35 s without faults. Every check of the chaos report holds: no process left, no wheel command over the limits or
    after a deadman (the fake robots' own logs), every fault a gap in the recording and in the counters, the
    recording read back, every fault recovered, the swarm converged, and ``swarm lab`` exits 1 with its restarts."""
    c = Chaos(ChaosSettings(minutes=0.5, tail=35.0, mean_gap=3.0, seed=2, out=tmp_path, work=tmp_path / "work"))
    rc = c.run()
    report = (tmp_path / "chaos.txt").read_text()
    print(report)
    injected = [f for f in c.faults if not f.skipped]
    kinds = {f"{f.kind} {f.target.split(' ')[0]}" for f in injected}
    assert len(injected) >= 7 and {"SIGKILL agent", "SIGKILL recorder", "SIGKILL router", "cut link"} <= kinds, report
    assert rc == 0 and c.failures == [], report
    assert c.lab_status == 1 and "restarted during the run" in report, report
    # the recorder's own fault: a hole between two files (a successor started while the router was down ends at once,
    # and is started again, as a service manager would)
    assert len(c.recordings) >= 2 and re.search(r"holes between files [1-9]", report), report
    assert "processes left: 0" in report and "wheel commands over the limits: 0; after a deadman: 0" in report, report
    # the fake robots heard commands the whole time and the real robot whose agent was killed was driven again after it
    assert all(len(log) > 100 for log in c.speed_logs.values()), {r: len(v) for r, v in c.speed_logs.items()}
    kill_r1 = next(f for f in injected if f.label == "SIGKILL agent r1")
    assert any(t > kill_r1.end and (left, right) != (0, 0) for t, left, right in c.speed_logs["r1"]), "r1 never driven again"
