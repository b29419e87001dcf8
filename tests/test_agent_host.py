"""The agent host: several robots' agents in one process, one batched core call per step.

1. The numerical core: a batch with one generator per row equals separate batch-of-one cores, bit for
   bit, for every estimator, with padded slots, rows that skip steps, a neighbour met on the fly, a lost
   cloud restarted, and every law.
2. Lockstep with late and lost inputs: a robot's twists are those of its own process.
3. The process: ``swarm agent --robots r0,r1`` refuses when r1 already has an agent; ``swarm sim
   --agents-per-process 2`` runs complete. (The lockstep run over the bus reproducing the in-process run
   with any grouping is in tests/test_bus.py.)
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.core.agent_step import CONTROLLERS, AgentConfig, AgentCore
from agents.core.belief import Observations
from agents.core.range_bearing import RangeBearingNoise

NOISE = RangeBearingNoise.diagonal(0.3, 0.2)
SWARM = [sys.executable, "-m", "services.cli"]


def _batched_and_alone(cfg: AgentConfig, widths: list[int], steps: int, seed: int, grow: dict[int, list[int]], skip: float, lose: dict[int, tuple[int, int]]):
    """Run one batch (one generator per row) and one batch-of-one core per row side by side on the same inputs;
    yield per step (stepping rows, batched output, each row's own output)."""
    a = len(widths)
    k = max(max(widths), 1)
    valid = np.arange(k)[None, :] < np.array(widths)[:, None]
    dist_rows = [np.linspace(0.3, 0.9, w) for w in widths]
    fd = None
    if cfg.law == "formation":
        fd = np.zeros((a, k))
        for i, w in enumerate(widths):
            fd[i, :w] = dist_rows[i]
    batch = AgentCore(cfg, valid, fd, widths=widths)
    alone = [AgentCore(cfg, np.ones((1, w), bool), dist_rows[i][None] if fd is not None else None) for i, w in enumerate(widths)]
    rngs_batch = [np.random.default_rng(1000 + i) for i in range(a)]
    rngs_alone = [np.random.default_rng(1000 + i) for i in range(a)]
    inputs = np.random.default_rng(seed)
    odom = inputs.uniform(-1, 1, (a, 3))
    for n in range(steps):
        t = 0.064 * n
        for i in grow.get(n, []):  # a neighbour met on the fly, before this step's readings
            d = 0.5 if fd is not None else 0.0
            assert batch.grow_row(i, d) == alone[i].n_slots
            alone[i].add_slots(1, d)
        for i, (slot, at) in lose.items():  # every weight of a cloud underflowed: the next reading restarts it
            if at == n and cfg.controller == "bayesian":
                batch.state.w[i, slot] = 0.0
                alone[i].state.w[0, slot] = 0.0
        rows = inputs.random(a) >= skip if n > 0 else np.ones(a, bool)
        restart = {i: slot for i, (slot, at) in lose.items() if n == at + 1 and cfg.controller == "bayesian"}
        rows[list(restart)] = True
        odom = odom + inputs.normal(0, 0.01, (a, 3))
        ag, sl, zz = [], [], []
        per_row = []
        for i in range(a):
            w = alone[i].n_slots
            seen = np.flatnonzero(inputs.random(w) < 0.35) if rows[i] else np.zeros(0, np.intp)
            if i in restart and restart[i] not in seen:  # a reading of the lost neighbour
                seen = np.sort(np.append(seen, restart[i]))
            z = np.stack([inputs.uniform(0.05, 3.0, seen.size), inputs.uniform(-np.pi, np.pi, seen.size)], -1).reshape(-1, 2)
            per_row.append(Observations(np.zeros(seen.size, np.intp), seen, z))
            ag.append(np.full(seen.size, i, np.intp))
            sl.append(seen)
            zz.append(z)
        obs = Observations(np.concatenate(ag), np.concatenate(sl), np.concatenate(zz))
        want = n % 4 == 0
        out = batch.step(t, odom, obs, rngs_batch, want_belief=want, rows=None if rows.all() else rows)
        own = {}
        for i in np.flatnonzero(rows):
            own[i] = alone[i].step(t, odom[i : i + 1], per_row[i], rngs_alone[i], want_belief=want)
        for i, slot in restart.items():  # the cloud was drawn again from the reading, in both
            assert batch.state.w[i, slot].sum() > 0.5 and alone[i].state.w[0, slot].sum() > 0.5
        yield n, rows, out, own, batch, alone


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("law", ["rendezvous", "formation", "pursuit"])
def test_a_batch_with_a_generator_per_row_equals_each_agent_alone(controller: str, law: str) -> None:
    cfg = AgentConfig(noise=NOISE, controller=controller, law=law, particles=48)
    # widths 0 .. 10: padding everywhere, and rows wider than 8 (numpy sums 8 or more numbers pairwise)
    widths = [3, 1, 10, 0, 5, 9, 2]
    grow = {7: [3], 20: [2, 3], 33: [1]}  # row 2 is as wide as the batch: the batch widens
    lose = {4: (1, 25)}
    moved = resampled = 0
    for n, rows, out, own, batch, alone in _batched_and_alone(cfg, widths, 60, seed=7, grow=grow, skip=0.15, lose=lose):
        assert not out.u[~rows].any() and not out.active[~rows].any()
        for i, o in own.items():
            w = alone[i].n_slots
            assert batch.widths[i] == w
            assert out.u[i] == o.u[0] and out.omega[i] == o.omega[0], f"step {n}, row {i}: {out.u[i]!r} != {o.u[0]!r}"
            assert out.active[i] == o.active[0]
            moved += bool(o.active[0])
            if o.belief is not None:
                b, ob = out.belief, o.belief
                assert b is not None
                np.testing.assert_array_equal(b.valid[i, :w], ob.valid[0])
                np.testing.assert_array_equal(b.mean[i, :w], ob.mean[0])
                np.testing.assert_array_equal(b.cov[i, :w], ob.cov[0])
                np.testing.assert_array_equal(b.ess[i, :w], ob.ess[0])
                assert not b.valid[i, w:].any()
    for i, core in enumerate(alone):
        w = core.n_slots
        for name, arr in vars(core.state).items():
            if isinstance(arr, np.ndarray) and arr.ndim >= 2:
                np.testing.assert_array_equal(getattr(batch.state, name)[i, :w], arr[0], err_msg=f"row {i}: state {name}")
        if controller == "bayesian":
            resampled += int(core.state.resamples.sum())
    assert moved > 100
    if controller == "bayesian":
        assert resampled > 20  # the resampler ran, per agent from its own generator


def test_robots_meeting_neighbours_on_the_fly_grow_their_own_rows_of_a_shared_core() -> None:
    """No fixed graph (a real robot): each robot's Neighbors adds slots to its own row; the batch widens when a
    row outgrows it; the other rows keep their beliefs and get padding; every twist is the robot's own."""
    from agents.runtime import shared_core
    from agents.neighbors import Neighbors
    from agents.settings import AgentSettings
    from schemas.messages import Reading
    from services.config.scenario import PROFILES

    cfg_scn = PROFILES["fig6b"]
    names = ["kh0", "kh1", "kh2"]

    def settings() -> list[AgentSettings]:
        return [AgentSettings.from_scenario(cfg_scn, r, controller="bayesian") for r in names]

    host_settings = settings()
    assert all(s.neighbors is None for s in host_settings)
    core = shared_core(host_settings)
    assert core.n_slots == 0
    shared = [Neighbors(s.robot, s.agent, None, core=core, row=i) for i, s in enumerate(host_settings)]
    alone_settings = settings()
    alone = [Neighbors(s.robot, s.agent, None) for s in alone_settings]
    rngs = [s.generator for s in host_settings]
    world = np.random.default_rng(2)
    meets = {0: {"kh0": ["kh1"]}, 5: {"kh1": ["kh0", "kh2"], "kh2": ["kh1"]}, 9: {"kh0": ["kh2", "x7", "x8"]}}
    odom = np.zeros((3, 3))
    known: dict[str, list[str]] = {r: [] for r in names}
    for n in range(14):
        t = 0.064 * n
        for r, new in meets.get(n, {}).items():
            known[r] += new
        odom += world.normal(0, 0.01, (3, 3))
        readings = {r: [Reading(neighbor=j, t=t, range=float(world.uniform(0.3, 2)), bearing=float(world.uniform(-3, 3)))
                        for j in known[r] if world.random() < 0.5] for r in names}  # fmt: skip
        parts = [nb.observations(readings[r]) for nb, r in zip(shared, names)]
        obs = Observations(np.concatenate([p.agent for p in parts]), np.concatenate([p.slot for p in parts]), np.concatenate([p.z for p in parts]).reshape(-1, 2))
        out = core.step(t, odom, obs, rngs)
        for i, (nb, r) in enumerate(zip(alone, names)):
            own = nb.core.step(t, odom[i : i + 1], nb.observations(readings[r]), alone_settings[i].generator)
            assert (out.u[i], out.omega[i]) == (own.u[0], own.omega[0]), (n, r)
            assert shared[i].slots == nb.slots and core.widths[i] == nb.core.n_slots
    assert core.widths.tolist() == [4, 2, 1] and core.n_slots == 4
    assert core.slot_valid.tolist() == [[True] * 4, [True, True, False, False], [True, False, False, False]]


def test_one_generator_per_row_refuses_what_it_cannot_honour() -> None:
    cfg = AgentConfig(noise=NOISE, controller="bayesian", particles=16)
    core = AgentCore(cfg, np.array([[True, True], [True, False]]), widths=[2, 1])
    odom = np.zeros((2, 3))
    with pytest.raises(ValueError, match="one generator per agent row"):
        core.step(0.0, odom, Observations.empty(), [np.random.default_rng(0)])
    with pytest.raises(ValueError, match="some rows only"):
        core.step(0.0, odom, Observations.empty(), np.random.default_rng(0), rows=np.array([True, False]))
    obs = Observations(np.array([1]), np.array([0]), np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="does not step"):
        core.step(0.0, odom, obs, [np.random.default_rng(0), np.random.default_rng(1)], rows=np.array([True, False]))
    with pytest.raises(ValueError, match="padding"):
        AgentCore(cfg, np.array([[True, True], [True, True]]), widths=[2, 1])
    with pytest.raises(ValueError, match="grow_row"):
        core.add_slots(1)


# ------------------------------------------------------------------ 2. lockstep with late and lost inputs (sans-IO)


def _twists(slot) -> list[tuple[int, float, float]]:  # type: ignore[no-untyped-def]
    import msgspec

    from schemas.messages import Twist

    out = [msgspec.msgpack.decode(b, type=Twist) for b in slot.sent]
    return [(t.tick, t.u, t.omega) for t in out]


def test_a_late_robot_holds_the_others_at_most_the_gather_time_and_every_twist_is_its_own_process() -> None:
    """Tick by tick, a process of three robots and three processes of one robot get the same messages. r2's inputs
    of tick 5 come late (after the others waited GATHER: they step without it, r2 answers alone); r1's inputs of
    tick 9 are lost (it skips 9, as alone); r0's odometry of tick 12 comes after tick 13 is complete (skipped).
    Every robot's twists are its own process's, bit for bit: one runtime, any number of robots."""
    from collections import deque

    from agents import runtime as runtime_module
    from agents.runtime import AgentRuntime
    from agents.settings import AgentSettings
    from schemas.messages import Odometry, RangeBearing, Reading, Tick
    from services.config.scenario import PROFILES

    scn = PROFILES["fig6b"]
    names = ["r0", "r1", "r2"]

    def settings() -> list[AgentSettings]:
        return [AgentSettings.from_scenario(scn, r, controller="bayesian", clock="lockstep", belief_every=0) for r in names]

    host = AgentRuntime(None, settings())  # type: ignore[arg-type]
    alone = [AgentRuntime(None, [s]) for s in settings()]  # type: ignore[arg-type]
    slots = [*host.slots, *(a.slots[0] for a in alone)]
    for slot in slots:
        slot.sent = []
        slot.cmd.put = slot.sent.append
    world = np.random.default_rng(5)
    runtimes = [host, *alone]
    pending = {id(rt): [deque() for _ in rt.slots] for rt in runtimes}
    first_ready: dict[int, dict[int, float]] = {id(rt): {} for rt in runtimes}
    held: dict[int, list] = {}  # tick -> messages delivered later

    def inputs(step: int, t: float, r: str):  # type: ignore[no-untyped-def]
        x, y, th = world.uniform(-1, 1, 3)
        odom = Odometry(robot=r, t=t, seq=step, u=0.0, omega=0.0, x=float(x), y=float(y), theta=float(th), tick=step)
        seen = [n for n in names if n != r and world.random() < 0.3]
        obs = RangeBearing(robot=r, t=t, seq=step, tick=step,
                           readings=[Reading(neighbor=n, t=t, range=float(world.uniform(0.2, 2)), bearing=float(world.uniform(-3, 3))) for n in seen])  # fmt: skip
        return odom, obs

    def deliver(i: int, msgs) -> None:  # type: ignore[no-untyped-def]
        for slot in (host.slots[i], alone[i].slots[0]):
            for m in msgs:
                (slot.inbox.add_odom if isinstance(m, Odometry) else slot.inbox.add_obs)(m)

    def serve(rt, expire: bool = False) -> None:  # type: ignore[no-untyped-def]
        p, f = pending[id(rt)], first_ready[id(rt)]
        for slot, q in zip(rt.slots, p):
            q.extend(slot.inbox.ready())
        if expire:
            for k in f:
                f[k] -= runtime_module.GATHER
        rt._step_ready(p, f)

    def serve_alone() -> None:
        for rt in alone:
            serve(rt)

    for step in range(20):
        t = step * 0.064
        tick = Tick(t=t, seq=step, step=step, dt=0.064)
        for rt in runtimes:
            assert rt._take_tick(tick)
        for i, r in enumerate(names):
            odom, obs = inputs(step, t, r)
            if (r, step) == ("r2", 5):
                held[5] = [odom, obs]
            elif (r, step) == ("r1", 9):
                pass  # lost
            elif (r, step) == ("r0", 12):
                held[12] = [odom]
                deliver(i, [obs])
            else:
                deliver(i, [odom, obs])
        serve_alone()
        serve(host)
        if step == 5:
            assert [len(_twists(n)) for n in host.slots] == [5, 5, 5], "r0 and r1 wait for r2 (within GATHER)"
            serve(host, expire=True)
            assert [len(_twists(n)) for n in host.slots] == [6, 6, 5], "after GATHER, r0 and r1 step without r2"
            deliver(2, held.pop(5))
            serve_alone()
            serve(host)
            assert [len(_twists(n)) for n in host.slots] == [6, 6, 6]
        if step == 9:
            serve(host, expire=True)  # r1's inputs never come: the others go on after GATHER
        if step == 13:
            deliver(0, held.pop(12))  # too late: tick 13 is complete, 12 was skipped
            serve_alone()
            serve(host)
    for i, r in enumerate(names):
        assert _twists(host.slots[i]) == _twists(alone[i].slots[0]), r
        assert host.slots[i].stats["skipped_ticks"] == alone[i].slots[0].stats["skipped_ticks"]
    assert [n.stats["skipped_ticks"] for n in host.slots] == [1, 1, 0]
    assert [len(_twists(n)) for n in host.slots] == [19, 19, 20]
    assert host.stats["partial_steps"] >= 3


def test_a_re_sent_tick_is_answered_again_only_when_it_is_the_last_one_answered() -> None:
    """After an outage the simulator sends its tick again: a robot that answered it repeats its twist (the same
    numbers); a robot that had not answered it yet (its inputs late) does not invent an answer."""
    from agents.runtime import AgentRuntime
    from agents.settings import AgentSettings
    from schemas.messages import Odometry, RangeBearing, Tick
    from services.config.scenario import PROFILES

    rt = AgentRuntime(None, [AgentSettings.from_scenario(PROFILES["fig6b"], r, clock="lockstep", belief_every=0) for r in ("r0", "r1")])  # type: ignore[arg-type]
    for slot in rt.slots:
        slot.sent = []
        slot.cmd.put = slot.sent.append
    tick = Tick(t=0.0, seq=0, step=0, dt=0.064)
    assert rt._take_tick(tick)
    odom = Odometry(robot="r0", t=0.0, seq=0, u=0.0, omega=0.0, x=0.0, y=0.0, theta=0.0, tick=0)
    rt.slots[0].inbox.add_odom(odom)
    rt.slots[0].inbox.add_obs(RangeBearing(robot="r0", t=0.0, seq=0, tick=0))
    from collections import deque

    pending = [deque(rt.slots[0].inbox.ready()), deque()]
    first: dict[int, float] = {0: -1.0}  # r1 has been late for longer than GATHER
    rt._step_ready(pending, first)
    assert [len(_twists(s)) for s in rt.slots] == [1, 0]
    assert rt._take_tick(tick)  # the same tick again
    assert [len(_twists(s)) for s in rt.slots] == [2, 0] and _twists(rt.slots[0])[0] == _twists(rt.slots[0])[1]
    assert [s.stats["answers_repeated"] for s in rt.slots] == [1, 0]


# ------------------------------------------------------------------ 3. the process


def _endpoint() -> str:
    from services.config.runtime import free_tcp_port

    return f"tcp/127.0.0.1:{free_tcp_port()}"


def _agent_tokens(ep: str) -> set[str]:
    import zenoh

    from services.config.zenoh_config import ZenohOptions, make_config

    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(ep,)))) as s:
        return {str(r.ok.key_expr) for r in s.liveliness().get("swarm/demo/*/alive/agent", timeout=2.0) if r.ok is not None}


def _wait_for_answered_ticks(ep: str, robots: tuple[str, ...], timeout: float = 30.0) -> None:
    """Until each of ``robots`` has published a twist that answers a lockstep tick (seen through a client session of
    the test): its host has had the simulator's ticks, which come after the simulator's token."""
    import threading

    import zenoh

    from schemas.codec import CODECS, Rejections
    from services.config.zenoh_config import ZenohOptions, make_config

    answered: set[str] = set()
    done = threading.Event()
    rejections = Rejections()

    def on_twist(sample: zenoh.Sample) -> None:
        twist = CODECS["cmd_vel"].decode(sample.payload.to_bytes(), str(sample.key_expr), rejections)
        if twist is not None and twist.tick is not None:  # a zero twist on the way out has no tick
            answered.add(twist.robot)
            if answered >= set(robots):
                done.set()

    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(ep,)))) as s, s.declare_subscriber("swarm/demo/*/cmd_vel", on_twist):
        assert done.wait(timeout), f"ticks answered by {sorted(answered)} only, not by each of {robots}, within {timeout:g} s"


def test_a_host_refuses_when_any_of_its_robots_has_an_agent(procs) -> None:  # type: ignore[no-untyped-def]
    ep = _endpoint()
    router = procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")
    r1 = procs.start([*SWARM, "agent", "--robot", "r1", "--connect", ep])
    r1.wait_for_line("agent up", stream="stderr")
    for attempt in range(1, 4):  # a uniqueness check must hold every time, not on a lucky start
        t0 = time.monotonic()
        host = procs.start([*SWARM, "agent", "--robots", "r0,r1", "--connect", ep])
        rc = host.wait(timeout=30)
        took = time.monotonic() - t0
        err = [ln.strip() for ln in host.lines["stderr"] if ln.strip()]
        print(f"\nattempt {attempt}: swarm agent --robots r0,r1 while r1 has an agent: exit {rc} after {took:.1f} s; stderr {err}")
        assert rc == 2 and len(err) == 1 and err[0].startswith("swarm agent: error:"), host.output()
        assert "robot r1" in err[0] and "already running" in err[0] and "r0" not in err[0].replace("swarm/demo/r1", ""), err[0]
        assert _agent_tokens(ep) == {"swarm/demo/r1/alive/agent"}, "the refused host declared a token"
    # robots nobody runs: the host starts, one token per robot, and leaves on SIGINT with status 0
    other = procs.start([*SWARM, "agent", "--robot", "r0", "--robot", "r2", "--connect", ep])
    other.wait_for_line("agent host up: 2 robots (r0, r2)", stream="stderr")
    assert _agent_tokens(ep) == {f"swarm/demo/{r}/alive/agent" for r in ("r0", "r1", "r2")}
    other.send_signal(2)
    assert other.wait(timeout=30) == 0, other.output()
    finals = [ln for ln in other.lines["stderr"] if " final periods " in ln]
    assert sorted(ln.split("swarm.agent INFO ")[1].split(":")[0] for ln in finals) == ["r0", "r2"], other.output()
    assert _agent_tokens(ep) == {"swarm/demo/r1/alive/agent"}
    assert r1.poll() is None


def test_swarm_sim_with_two_agents_per_process_runs_complete(tmp_path: Path) -> None:
    p = subprocess.run([*SWARM, "sim", "--robots", "5", "--agents-per-process", "2", "--duration", "10", "--quiet", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=180)  # fmt: skip
    print(f"\n{p.stdout}")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "5 robots in 3 agent processes (up to 2 each)" in p.stdout
    assert "missing 0" in p.stdout and "agents dropped none" in p.stdout and p.stdout.strip().endswith("run complete")


def test_a_host_killed_mid_run_drops_its_robots_and_the_others_gather(tmp_path: Path) -> None:
    import os
    import signal
    import threading

    import msgspec

    from agents.core.world import pairwise_rmse
    from services.config.scenario import PROFILES
    from services.launch.sim import LaunchSettings, launch

    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=30.0, world=msgspec.structs.replace(PROFILES["fig6b"].world, robots=6))
    holder: dict[str, list] = {}
    killed = {"step": None}

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        if k == 120 and killed["step"] is None:
            os.kill(holder["procs"][1].pid, signal.SIGKILL)  # the host of r2 and r3
            killed["step"] = k

    t0 = time.monotonic()
    res = launch(LaunchSettings(scenario=scn, out=tmp_path, tick_timeout=5.0, agents_per_process=2), threading.Event(), progress=progress,
                 on_agents=lambda procs: holder.__setitem__("procs", procs))  # fmt: skip
    print(f"\nhost of r2, r3 SIGKILLed at step 120: dropped {res.dropped_agents}, missing twists {res.stats['missing_twists']}, {time.monotonic() - t0:.1f} s")
    assert killed["step"] == 120 and res.poses.shape[0] == scn.steps + 1
    assert res.dropped_agents == ["r2", "r3"]
    for i in (2, 3):  # they stand still once their agents are gone
        still = res.poses[140:, i]
        np.testing.assert_array_equal(still, np.broadcast_to(still[0], still.shape))
    assert pairwise_rmse(res.poses[-1][[0, 1, 4, 5]][None])[0] < 0.4


@pytest.mark.realtime
def test_a_lockstep_host_exits_1_once_its_simulator_is_gone(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from services.config.scenario import PROFILES, encode_scenario

    scenario = tmp_path / "s.toml"
    scenario.write_text(encode_scenario(PROFILES["fig6b"]))
    ep = _endpoint()
    router = procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")
    host = procs.start([*SWARM, "agent", "--robots", "r0,r1,r2", "--scenario", str(scenario), "--clock", "lockstep",
                        "--connect", ep, "--mode", "client", "--orphan-timeout", "2"])  # fmt: skip
    host.wait_for_line("agent host up", stream="stderr")
    sim = procs.start([*SWARM, "simulator", "--scenario", str(scenario), "--connect", ep, "--mode", "client", "--duration", "600",
                       "--wait-agents", "2", "--log-level", "info"])  # fmt: skip
    sim.wait_for_line("starting without agents for r3", stream="stderr", timeout=30)
    _wait_for_answered_ticks(ep, ("r0", "r1", "r2"))  # ticks answered: the host has seen the simulator
    sim.send_signal(9)
    t0 = time.monotonic()
    rc = host.wait(timeout=30)
    took = time.monotonic() - t0
    gone = [ln for ln in host.lines["stderr"] if "token has been gone" in ln]
    print(f"\nsimulator SIGKILLed: host exit {rc} after {took:.1f} s; {len(gone)} robots said so")
    # not before its --orphan-timeout of 2 s (a bound of the rule); how soon after is the load's, bounded by the wait above
    assert rc == 1 and took >= 2.0, host.output()
    assert sorted(ln.split("swarm.agent ERROR ")[1].split(":")[0] for ln in gone) == ["r0", "r1", "r2"], host.output()
    assert "Traceback" not in host.output()
