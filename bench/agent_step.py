"""Benchmark: one robot's filter + control step (Bayesian, 512 particles per neighbour).

Prints the median time of ``AgentCore.step`` (batch of one agent) beside a straightforward
per-neighbour-loop numpy implementation of the same algorithm (float64, ``rng.normal``), measured
in the same run, interleaved, for 3 and 50 neighbours. The headline row is a real schedule: a
step every 64 ms and each neighbour observed every 2 s with a random phase (the paper's 0.5 Hz),
so about one step in ten carries a reading; the breakdown rows time steps without and with one.

A second section times 64 hosted robots: one ``AgentCore`` whose batch has 64 rows, stepped with one
generator per row (as ``agents.runtime.AgentRuntime`` does with several robots), on the same schedule, for 3 and 8 neighbours.
Beside it, in the same run and interleaved step by step, the floor no implementation can beat: 64 other
generators of the same kind (PCG64) drawing exactly the random numbers that step drew, each row in one call
(as the step draws a full-width row) -- the prediction's float32 uniforms (2 x neighbours x 512 per row) --
and one more call per row that resampled in that step, for its resampling offsets (one float64 per
resampled cloud). The target (within 3x of the floor) is judged against these draws. A second reference
draws the prediction's count as float32 ``standard_normal`` instead (what the random walk needs, without
Box-Muller). Not in the floor: the normals of a cloud restarted from a reading (rare, and not counted).

    python bench/agent_step.py [--repeats N] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from agents.core import kernel
from agents.core.agent_step import AgentConfig, AgentCore
from agents.core.belief import Observations
from agents.core.kinematics import DEFAULT_DT
from agents.core.range_bearing import RangeBearingNoise
from agents.core.seeding import agent_generator

from procs import cpu_model  # noqa: E402  (bench/procs.py)
from figures import figure  # noqa: E402  (bench/figures.py; bench/ is this script's first path)

NOISE = RangeBearingNoise.diagonal(0.5, 0.14)
P = 512
K_U, K_W = 0.5, 2.0
WALK = 0.1


class LoopFilter:
    """The baseline: a list of per-neighbour particle sets, each processed in its own numpy calls."""

    def __init__(self, k: int, rng: np.random.Generator) -> None:
        self.rng = rng
        self.parts = [np.column_stack([rng.normal(1.0, 0.5, P), rng.normal(0.3, 0.5, P)]) for _ in range(k)]
        self.w = [np.full(P, 1.0 / P) for _ in range(k)]
        self.inv = np.linalg.inv(np.asarray(NOISE.covariance))

    def step(self, u_prev: float, w_prev: float, dt: float, z: dict[int, np.ndarray]) -> tuple[float, float]:
        u = w = 0.0
        c, s = np.cos(w_prev * dt), np.sin(w_prev * dt)
        rot = np.array([[c, s], [-s, c]])  # R(-omega dt)
        for j, (p, wt) in enumerate(zip(self.parts, self.w)):
            # Eq. 11: the robot's own motion, then the random walk
            p[:, 0] -= u_prev * dt
            p[:] = p @ rot.T
            p += self.rng.normal(0.0, WALK * np.sqrt(dt), p.shape)
            if j in z:
                e = np.hypot(p[:, 0], p[:, 1])
                a = np.arctan2(p[:, 1], p[:, 0])
                d = np.column_stack([z[j][0] - e, (z[j][1] - a + np.pi) % (2 * np.pi) - np.pi])
                wt *= np.exp(-0.5 * np.einsum("pi,ij,pj->p", d, self.inv, d))
                wt /= wt.sum()
                if 1.0 / (wt @ wt) < P / 2:
                    idx = np.searchsorted(np.cumsum(wt), (self.rng.random() + np.arange(P)) / P)
                    p[:] = p[np.minimum(idx, P - 1)]
                    wt[:] = 1.0 / P
            e = np.hypot(p[:, 0], p[:, 1])
            u += K_U * (wt @ p[:, 0])
            w += K_W * (wt @ (p[:, 1] / np.maximum(e, 1e-12)))
        return u, w


def bench(k: int, repeats: int, mode: str) -> tuple[float, float]:
    """mode: "schedule" (0.5 Hz per neighbour, random phases), "none" or "one" observation per step."""
    rng = np.random.default_rng(0)
    core = AgentCore(AgentConfig(noise=NOISE, particles=P, walk_sigma=WALK), np.ones((1, k), bool))
    odom = np.zeros((1, 3))
    first = Observations(np.zeros(k, np.intp), np.arange(k), np.tile([1.0, 0.3], (k, 1)))
    core.step(0.0, odom, first, rng)
    loop = LoopFilter(k, np.random.default_rng(1))
    due = np.random.default_rng(2).uniform(0, 2.0, k)
    reading = np.array([1.0, 0.3])
    ours, base = [], []
    for i in range(repeats):
        t = DEFAULT_DT * (i + 1)
        if mode == "schedule":
            seen = np.flatnonzero(due <= t)
            due[seen] += 2.0
        else:
            seen = np.array([0] if mode == "one" else [], dtype=np.intp)
        obs = Observations(np.zeros(len(seen), np.intp), seen, np.tile(reading, (len(seen), 1)))
        t0 = time.perf_counter_ns()
        core.step(t, odom, obs, rng)
        t1 = time.perf_counter_ns()
        loop.step(0.1, 0.2, DEFAULT_DT, {int(j): reading for j in seen})
        t2 = time.perf_counter_ns()
        ours.append(t1 - t0)
        base.append(t2 - t1)
    return float(np.median(ours)) / 1e3, float(np.median(base)) / 1e3


HOSTED = 64


def bench_hosted(k: int, steps: int) -> dict[str, float]:
    """64 hosted robots of ``k`` neighbours each: per-robot median microseconds of the batched step, of its
    random draws alone (the floor) and of the same count of float32 normals, each step and its draws
    timed back to back (interleaved), plus the mean number of resampled clouds per step."""
    a = HOSTED
    cfg = AgentConfig(noise=NOISE, particles=P, walk_sigma=WALK)
    core = AgentCore(cfg, np.ones((a, k), bool), widths=[k] * a)
    rngs = [agent_generator(0, 0, "bayesian", i) for i in range(a)]  # the host's row generators
    floor_rngs = [agent_generator(1, 0, "bayesian", i) for i in range(a)]  # same kind, their own streams
    odom = np.zeros((a, 3))
    agents, slots = np.divmod(np.arange(a * k), k)
    reading = np.array([1.0, 0.3])
    core.step(0.0, odom, Observations(agents, slots, np.tile(reading, (a * k, 1))), rngs)  # every cloud initialised
    due = np.random.default_rng(2).uniform(0, 2.0, (a, k))
    uniforms = np.zeros((a, 2, k, P), np.float32)  # as predict_rows draws a full-width row: its x half, then its y half
    normals = np.zeros((a, 2, k, P), np.float32)
    resamples = core.state.resamples.sum(axis=1)
    step_ns, floor_ns, normal_ns, resampled = [], [], [], 0
    for i in range(steps):
        t = DEFAULT_DT * (i + 1)
        seen = due <= t
        due[seen] += 2.0
        ag, sl = np.nonzero(seen)
        obs = Observations(ag.astype(np.intp), sl.astype(np.intp), np.tile(reading, (len(ag), 1)))
        t0 = time.perf_counter_ns()
        core.step(t, odom, obs, rngs)
        t1 = time.perf_counter_ns()
        now = core.state.resamples.sum(axis=1)
        clouds = now - resamples  # (A,) clouds each row resampled in this step: one offset each (systematic)
        resamples = now
        resampled += int(clouds.sum())
        counts = clouds.tolist()
        t2 = time.perf_counter_ns()
        for r in range(a):  # one call per row for its 2 x k x P uniforms, one for its resampling offsets
            rng = floor_rngs[r]
            rng.random(dtype=np.float32, out=uniforms[r])
            if counts[r]:
                rng.random((counts[r], 1))
        t3 = time.perf_counter_ns()
        for r in range(a):
            floor_rngs[r].standard_normal(dtype=np.float32, out=normals[r])
        t4 = time.perf_counter_ns()
        step_ns.append(t1 - t0)
        floor_ns.append(t3 - t2)
        normal_ns.append(t4 - t3)
    per_robot = lambda ns: float(np.median(ns)) / 1e3 / a  # noqa: E731
    return {"step": per_robot(step_ns), "floor": per_robot(floor_ns), "normal": per_robot(normal_ns), "resampled": resampled / steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3000, help="steps per measurement (default 3000)")
    ap.add_argument("--quick", action="store_true", help="--repeats 600 (a smoke run)")
    args = ap.parse_args()
    if args.quick:
        args.repeats = 600
    print(f"machine: {cpu_model()}, {platform.machine()}, python {platform.python_version()}, numpy {np.__version__}; "
          f"filter kernel {kernel.active()} ({kernel.describe()})")
    print(f"{'neighbours':>10s} {'readings':>16s} {'ours [us]':>10s} {'loop [us]':>10s} {'speed-up':>8s}  target")
    for k, target, speedup in ((3, 60.0, 3.0), (50, 500.0, 3.5)):
        for mode, label in (("schedule", "0.5 Hz schedule"), ("none", "none this step"), ("one", "one this step")):
            o, b = bench(k, args.repeats if k == 3 else max(300, args.repeats // 5), mode)
            verdict = f"<= {target:g} us: {'met' if o <= target else 'MISSED'}; >= {speedup:g}x the loop: {'met' if b / o >= speedup else 'MISSED'}" if mode == "schedule" else ""
            print(f"{k:10d} {label:>16s} {o:10.1f} {b:10.1f} {b / o:7.1f}x  {verdict}")
            if mode == "schedule":
                figure(f"one robot's step, {k} neighbours, 0.5 Hz schedule", o, "us", baseline=b, baseline_name="per-neighbour loop",
                       ratio=b / o, ratio_name="speed-up over the loop", target=f">= {speedup:g}x the loop", met=b / o >= speedup)  # fmt: skip
    print()
    print(f"{HOSTED} hosted robots, one batched step (one generator per row), 0.5 Hz schedule, per robot:")
    print(f"{'neighbours':>10s} {'step [us]':>10s} {'floor [us]':>10s} {'ratio':>6s} {'normals [us]':>12s} {'ratio':>6s} {'resampled':>9s}  target")
    for k in (3, 8):
        r = bench_hosted(k, max(100, args.repeats // 10))
        ratio = r["step"] / r["floor"]
        verdict = f"within 3x of the floor: {'met' if ratio <= 3.0 else 'MISSED'}"
        print(f"{k:10d} {r['step']:10.2f} {r['floor']:10.2f} {ratio:5.2f}x {r['normal']:12.2f} {r['step'] / r['normal']:5.2f}x {r['resampled']:9.1f}  {verdict}")
        figure(f"{HOSTED} hosted robots' step, per robot, {k} neighbours", r["step"], "us", baseline=r["floor"], baseline_name="its random draws alone",
               ratio=ratio, ratio_name="the floor", target="<= 3x the floor", met=ratio <= 3.0)  # fmt: skip
    print("floor (the target's reference): the numbers the step draws, drawn alone -- per row one call for its")
    print("2 x k x 512 float32 uniforms, one more for its resampling offsets when it resampled; normals: the prediction's")
    print("count as float32 standard_normal, for reference only; resampled: clouds resampled per step, all rows")


if __name__ == "__main__":
    main()
