"""The simulator's messages of an instant, built from the world's arrays at once, are the ones a robot-by-robot
build gives (the reference below: numpy scalars converted one by one, each observer's readings found by a pass
over every reading), field for field and in order."""

from __future__ import annotations

import msgspec
import numpy as np

from schemas.messages import Odometry, Pose, RangeBearing, Reading
from services.config.scenario import Scenario, WorldSection
from services.sim.simulator import Simulator, SimulatorSettings


def _reference(sim: Simulator, obs, tick: int | None) -> list[tuple[int, str, msgspec.Struct]]:
    w, t, out = sim.world, sim.world.t, []
    for i, name in enumerate(sim.names):
        x, y, th = (float(v) for v in w.pose[0][i])
        u, om = sim.applied[i]
        out.append((i, "odom", Odometry(seq=0, robot=name, t=t, u=float(u), omega=float(om), x=x, y=y, theta=th, tick=tick)))
        readings = [Reading(neighbor=sim.names[int(w.slot_neighbor[i, obs.slot[m]])], t=t, range=float(obs.z[m, 0]), bearing=float(obs.z[m, 1]))
                    for m in np.flatnonzero(obs.agent == i)]  # fmt: skip
        out.append((i, "obs", RangeBearing(seq=0, robot=name, t=t, readings=readings, tick=tick)))
        out.append((i, "pose", Pose(seq=0, robot=name, t=t, x=x, y=y, theta=th, source="sim")))
    return out


def test_the_messages_of_an_instant_are_the_robot_by_robot_ones() -> None:
    scn = Scenario(world=WorldSection(robots=12), seed=3)
    sim = Simulator(None, SimulatorSettings(scenario=scn))  # type: ignore[arg-type]  # messages only: no session
    rng = np.random.default_rng(7)
    readings = 0
    for step in range(40):
        obs = sim.world.sense(sim.rng)
        got = sim.state_messages(obs, step)
        want = _reference(sim, obs, step)
        assert [(i, k) for i, k, _ in got] == [(i, k) for i, k, _ in want]
        for (_, _, g), (_, _, r) in zip(got, want):
            assert g == msgspec.structs.replace(r, seq=g.seq)  # type: ignore[attr-defined]
        readings += sum(len(m.readings) for _, k, m in got if k == "obs")  # type: ignore[attr-defined]
        sim._apply(rng.uniform(-0.1, 0.1, 12), rng.uniform(-1, 1, 12))
    assert readings > 50, "the instants held readings (else the grouping was not tested)"
