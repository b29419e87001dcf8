"""Neighbors: neighbour slots (fixed or met on the fly) and readings -> the core's observations."""

from __future__ import annotations

import numpy as np
import pytest

import agents.neighbors as neighbors_mod
from agents.core.agent_step import AgentConfig
from agents.core.range_bearing import RangeBearingNoise
from agents.neighbors import MAX_NEIGHBORS, Neighbors
from schemas.messages import Reading


def config(**kw) -> AgentConfig:
    return AgentConfig(noise=RangeBearingNoise.diagonal(0.1, 0.1), controller="bayesian", **kw)


def reading(neighbor: str, t: float = 1.0, range: float = 1.0, bearing: float = 0.0) -> Reading:
    return Reading(neighbor=neighbor, t=t, range=range, bearing=bearing)


class Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def __call__(self, reason: str, detail: str) -> None:
        self.calls.append((reason, detail))


# ---------------------------------------------------------------- fixed neighbours


def test_fixed_neighbours_refuse_others_and_the_robot_itself() -> None:
    rec = Recorder()
    nb = Neighbors("r0", config(), ["r1", "r2"], reject=rec)
    assert nb.core.n_slots == 2
    assert nb.names() == {0: "r1", 1: "r2"}
    obs = nb.observations([reading("r3", range=3.0), reading("r2", range=2.0), reading("r0", range=0.5), reading("r1", range=1.0)])
    assert nb.stats["not_neighbor"] == 2
    assert [reason for reason, _ in rec.calls] == ["not-a-neighbour", "not-a-neighbour"]
    assert "r3" in rec.calls[0][1] and "r0" in rec.calls[1][1]
    assert nb.core.n_slots == 2  # no slot added for a stranger
    assert nb.stats["readings"] == 2
    assert sorted(zip(obs.slot.tolist(), obs.z[:, 0].tolist())) == [(0, 1.0), (1, 2.0)]


def test_fixed_neighbour_slot_lookup() -> None:
    nb = Neighbors("r0", config(), ["b", "a"])
    assert nb.slot("b") == 0
    assert nb.slot("a") == 1
    assert nb.slot("c") is None
    assert nb.stats["not_neighbor"] == 1


def test_empty_fixed_list_is_still_fixed() -> None:
    rec = Recorder()
    nb = Neighbors("r0", config(), [], reject=rec)
    assert nb.core.n_slots == 0
    assert len(nb.observations([reading("r1")])) == 0
    assert nb.core.n_slots == 0
    assert rec.calls and rec.calls[0][0] == "not-a-neighbour"


# ---------------------------------------------------------------- neighbours met on the fly


def test_new_neighbours_get_slots_in_order_of_first_sight() -> None:
    nb = Neighbors("r0", config(), None)
    assert nb.core.n_slots == 0
    nb.observations([reading("c")])
    assert nb.core.n_slots == 1
    nb.observations([reading("a"), reading("c"), reading("b")])
    assert nb.core.n_slots == 3
    assert nb.names() == {0: "c", 1: "a", 2: "b"}
    assert nb.slot("a") == 1  # a known name keeps its slot
    assert nb.core.n_slots == 3
    obs = nb.observations([reading("b", range=2.0), reading("c", range=0.5)])
    assert dict(zip(obs.slot.tolist(), obs.z[:, 0].tolist())) == {2: 2.0, 0: 0.5}


def test_robot_itself_never_gets_a_slot_on_the_fly() -> None:
    rec = Recorder()
    nb = Neighbors("r0", config(), None, reject=rec)
    obs = nb.observations([reading("r0")])
    assert len(obs) == 0
    assert nb.core.n_slots == 0
    assert nb.stats["not_neighbor"] == 1
    assert rec.calls[0][0] == "not-a-neighbour"


def test_at_most_max_neighbours_then_too_many() -> None:
    rec = Recorder()
    nb = Neighbors("r0", config(particles=8), None, reject=rec)
    names = [f"n{i}" for i in range(MAX_NEIGHBORS)]
    obs = nb.observations([reading(n) for n in names])
    assert nb.core.n_slots == MAX_NEIGHBORS
    assert sorted(obs.slot.tolist()) == list(range(MAX_NEIGHBORS))
    assert rec.calls == []
    obs = nb.observations([reading("extra"), reading("n5", range=2.5)])
    assert nb.core.n_slots == MAX_NEIGHBORS
    assert nb.stats["too_many_neighbors"] == 1
    assert [reason for reason, _ in rec.calls] == ["too-many-neighbours"]
    assert "extra" in rec.calls[0][1]
    assert obs.slot.tolist() == [5] and obs.z.tolist() == [[2.5, 0.0]]  # known neighbours still fine
    assert nb.slot("extra") is None
    assert nb.stats["too_many_neighbors"] == 2


def test_limit_is_read_from_the_module_constant(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(neighbors_mod, "MAX_NEIGHBORS", 2)
    nb = Neighbors("r0", config(), None)
    assert [nb.slot(n) for n in ("a", "b", "c")] == [0, 1, None]
    assert nb.core.n_slots == 2
    assert nb.stats["too_many_neighbors"] == 1


# ---------------------------------------------------------------- two readings of one neighbour


@pytest.mark.parametrize("newer_first", [False, True])
def test_newer_of_two_readings_wins_in_either_order(newer_first: bool) -> None:
    nb = Neighbors("r0", config(), ["r1", "r2"])
    old = reading("r1", t=1.0, range=1.0, bearing=0.1)
    new = reading("r1", t=1.5, range=1.7, bearing=-0.2)
    pair = [new, old] if newer_first else [old, new]
    obs = nb.observations([pair[0], reading("r2", range=3.0), pair[1]])
    assert nb.stats["superseded"] == 1
    assert nb.stats["readings"] == 2
    got = dict(zip(obs.slot.tolist(), obs.z.tolist()))
    assert got == {0: [1.7, -0.2], 1: [3.0, 0.0]}


def test_superseded_counts_accumulate_across_calls() -> None:
    nb = Neighbors("r0", config(), None)
    nb.observations([reading("a", t=1.0), reading("a", t=2.0), reading("a", t=0.5)])
    assert nb.stats["superseded"] == 2
    nb.observations([reading("a", t=3.0)])
    assert nb.stats["superseded"] == 2
    assert nb.stats["readings"] == 2


# ---------------------------------------------------------------- the Observations


def test_observations_are_of_agent_zero_with_slots_and_range_bearing() -> None:
    nb = Neighbors("r0", config(), ["r1", "r2", "r3"])
    obs = nb.observations([reading("r3", range=0.8, bearing=1.2), reading("r1", range=2.1, bearing=-2.9)])
    assert len(obs) == 2
    assert obs.agent.dtype == np.intp and obs.slot.dtype == np.intp
    assert obs.agent.tolist() == [0, 0]
    assert obs.z.shape == (2, 2)
    got = dict(zip(obs.slot.tolist(), obs.z.tolist()))
    assert got == {2: [0.8, 1.2], 0: [2.1, -2.9]}


def test_no_readings_give_empty_observations_the_core_accepts() -> None:
    nb = Neighbors("r0", config(particles=16), ["r1"])
    obs = nb.observations([])
    assert len(obs) == 0
    assert obs.z.shape == (0, 2)
    out = nb.core.step(0.0, np.zeros((1, 3)), obs, np.random.default_rng(0))
    assert out.u.shape == (1,)


def test_observations_feed_the_core_for_slots_met_on_the_fly() -> None:
    nb = Neighbors("r0", config(particles=64), None)
    rng = np.random.default_rng(1)
    obs = nb.observations([reading("a", range=1.0, bearing=0.0), reading("b", range=2.0, bearing=1.0)])
    out = nb.core.step(1.0, np.zeros((1, 3)), obs, rng, want_belief=True)
    assert out.belief is not None
    assert out.belief.valid.shape == (1, 2)
    assert out.belief.valid.all()
    # the belief of slot 0 ("a", seen 1 m straight ahead) is near (1, 0)
    assert np.allclose(out.belief.mean[0, 0], [1.0, 0.0], atol=0.3)


# ---------------------------------------------------------------- construction errors


def test_formation_law_without_distances_raises() -> None:
    with pytest.raises(ValueError):
        Neighbors("r0", config(law="formation"), ["r1"])
    with pytest.raises(ValueError):
        Neighbors("r0", config(law="formation"), None, formation_distance={})


def test_formation_law_with_distances_uses_them_per_neighbour() -> None:
    nb = Neighbors("r0", config(law="formation"), ["r1", "r2"], formation_distance={"r1": 0.5, "r2": 0.7})
    assert nb.core.formation_distance.tolist() == [[0.5, 0.7]]
    nb2 = Neighbors("r0", config(law="formation"), None, formation_distance={"r1": 0.5, "r2": 0.7})
    nb2.observations([reading("r2"), reading("r1")])
    assert nb2.core.formation_distance.tolist() == [[0.7, 0.5]]


def test_robot_as_its_own_neighbour_raises() -> None:
    with pytest.raises(ValueError):
        Neighbors("r0", config(), ["r1", "r0"])


def test_stats_dict_is_shared() -> None:
    stats = {"steps": 3, "readings": 10}
    nb = Neighbors("r0", config(), ["r1"], stats=stats)
    assert nb.stats is stats
    nb.observations([reading("r1"), reading("zz")])
    assert stats["readings"] == 11
    assert stats["not_neighbor"] == 1
    assert stats["steps"] == 3
