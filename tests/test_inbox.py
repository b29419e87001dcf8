"""LockstepInbox: which tick's inputs have arrived, which tick is served, what is skipped or dropped."""

from __future__ import annotations

import itertools

import pytest

from agents.inbox import LockstepInbox
from schemas.messages import Odometry, RangeBearing, Reading, Tick

DT = 0.064


def tick(step: int, t: float | None = None) -> Tick:
    return Tick(t=step * DT if t is None else t, seq=step, step=step, dt=DT)


def odom(step: int | None, t: float, seq: int = 0, x: float = 0.0) -> Odometry:
    return Odometry(robot="r0", t=t, seq=seq, u=0.1, omega=0.0, x=x, y=0.0, theta=0.0, tick=step)


def obs(step: int | None, t: float, seq: int = 0, rng: float = 1.0) -> RangeBearing:
    return RangeBearing(robot="r0", t=t, seq=seq, readings=[Reading(neighbor="r1", t=t, range=rng, bearing=0.0)], tick=step)


def inputs(step: int, x: float = 0.0, rng: float = 1.0) -> tuple[Odometry, RangeBearing]:
    """Odometry and readings of ``step``, stamped like the simulator does (tick field and the tick's time)."""
    return odom(step, step * DT, seq=step, x=x), obs(step, step * DT, seq=step, rng=rng)


def feed(inbox: LockstepInbox, item) -> None:
    if isinstance(item, Tick):
        inbox.add_tick(item)
    elif isinstance(item, Odometry):
        inbox.add_odom(item)
    else:
        inbox.add_obs(item)


# ---------------------------------------------------------------- readiness in any arrival order


@pytest.mark.parametrize("order", list(itertools.permutations(("tick", "odom", "obs"))))
def test_ready_only_once_both_inputs_arrived_in_any_order(order: tuple[str, ...]) -> None:
    inbox = LockstepInbox()
    tk = tick(4)
    o, r = inputs(4)
    items = {"tick": tk, "odom": o, "obs": r}
    for n, name in enumerate(order):
        feed(inbox, items[name])
        got = inbox.ready()
        if n < 2:
            assert got == [], f"served after only {order[: n + 1]}"
    assert len(got) == 1
    (ready,) = got
    assert ready.tick is tk
    assert ready.odom is o
    assert ready.obs is r
    assert inbox.ready() == []  # returned once
    assert inbox.stats["skipped_ticks"] == 0
    assert inbox.stats["dropped_inputs"] == 0
    assert inbox.stats["duplicate_inputs"] == 0


def test_interleaved_ticks_and_inputs_are_matched_to_their_own_tick() -> None:
    inbox = LockstepInbox()
    o1, r1 = inputs(1, x=1.0, rng=1.0)
    o2, r2 = inputs(2, x=2.0, rng=2.0)
    o3, r3 = inputs(3, x=3.0, rng=3.0)
    served, when = [], []
    for n, item in enumerate((tick(1), o2, o1, tick(2), r1, o3, r2, tick(3), r3)):
        feed(inbox, item)
        got = inbox.ready()
        served += got
        when += [n] * len(got)
    assert [s.tick.step for s in served] == [1, 2, 3]
    assert when == [4, 6, 8]  # each as soon as its last input came, not before
    for s, (o, r) in zip(served, ((o1, r1), (o2, r2), (o3, r3))):
        assert s.odom is o
        assert s.obs is r
    assert inbox.stats["skipped_ticks"] == 0
    assert inbox.stats["dropped_inputs"] == 0


def test_several_ready_ticks_come_in_step_order() -> None:
    inbox = LockstepInbox()
    # ticks arrive out of order, all inputs already there
    for s in (3, 1, 2):
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
    for s in (2, 3, 1):
        inbox.add_tick(tick(s))
    got = inbox.ready()
    assert [g.tick.step for g in got] == [1, 2, 3]
    assert [g.odom.tick for g in got] == [1, 2, 3]
    assert [g.obs.tick for g in got] == [1, 2, 3]
    assert inbox.ready() == []
    assert inbox.stats["skipped_ticks"] == 0
    assert not inbox.waiting


# ---------------------------------------------------------------- skipping and dropping


def test_tick_without_inputs_waits_until_a_newer_tick_is_complete_then_is_skipped() -> None:
    inbox = LockstepInbox()
    inbox.add_tick(tick(1))
    inbox.add_odom(odom(1, DT))  # readings of tick 1 never come
    inbox.add_tick(tick(2))
    o2, r2 = inputs(2)
    inbox.add_odom(o2)
    assert inbox.ready() == []  # tick 2 not complete yet: tick 1 is not given up on
    assert inbox.stats["skipped_ticks"] == 0
    inbox.add_obs(r2)
    got = inbox.ready()
    assert [g.tick.step for g in got] == [2]
    assert got[0].odom is o2 and got[0].obs is r2
    assert inbox.stats["skipped_ticks"] == 1
    assert inbox.stats["dropped_inputs"] == 1  # the odometry of the skipped tick 1
    # the readings of tick 1 arriving now are too late
    inbox.add_obs(obs(1, DT))
    assert inbox.stats["dropped_inputs"] == 2
    assert inbox.ready() == []


def test_incomplete_tick_between_complete_ones_is_skipped_in_the_same_call() -> None:
    """Ticks 1 and 3 complete, tick 2 never gets its inputs: one call answers 1 and 3 (skipping 2),
    so tick 3 does not wait for another wake-up of the agent's loop."""
    inbox = LockstepInbox()
    for s in (1, 2, 3):
        inbox.add_tick(tick(s))
    for s in (1, 3):
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
    got = inbox.ready()
    assert [g.tick.step for g in got] == [1, 3]
    assert inbox.stats["skipped_ticks"] == 1
    assert not inbox.waiting


def test_inputs_of_served_ticks_are_dropped_and_counted() -> None:
    inbox = LockstepInbox()
    for s in (1, 2):
        inbox.add_tick(tick(s))
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
    assert [g.tick.step for g in inbox.ready()] == [1, 2]
    assert inbox.stats["dropped_inputs"] == 0
    inbox.add_odom(odom(1, DT, seq=9))
    inbox.add_obs(obs(2, 2 * DT, seq=9))
    inbox.add_odom(odom(None, 2 * DT, seq=10))  # legacy publisher, time of a served tick
    assert inbox.stats["dropped_inputs"] == 3
    # a later tick's inputs are kept, and not mixed up with the dropped ones
    o3, r3 = inputs(3)
    inbox.add_odom(o3)
    inbox.add_obs(r3)
    assert inbox.stats["dropped_inputs"] == 3
    inbox.add_tick(tick(3))
    (g,) = inbox.ready()
    assert g.odom is o3 and g.obs is r3


def test_second_message_for_a_tick_is_a_duplicate_and_the_newer_is_used() -> None:
    inbox = LockstepInbox()
    old_o, old_r = odom(5, 5 * DT, seq=1, x=1.0), obs(5, 5 * DT, seq=1, rng=1.0)
    new_o, new_r = odom(5, 5 * DT, seq=2, x=2.0), obs(5, 5 * DT, seq=2, rng=2.0)
    inbox.add_odom(old_o)
    inbox.add_obs(old_r)
    inbox.add_odom(new_o)
    assert inbox.stats["duplicate_inputs"] == 1
    inbox.add_obs(new_r)
    assert inbox.stats["duplicate_inputs"] == 2
    inbox.add_tick(tick(5))
    (g,) = inbox.ready()
    assert g.odom is new_o
    assert g.obs is new_r
    assert inbox.stats["dropped_inputs"] == 0


def test_repeated_or_old_tick_is_not_served_again_and_is_counted() -> None:
    inbox = LockstepInbox()
    for s in (1, 2):
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
        inbox.add_tick(tick(s))
    assert [g.tick.step for g in inbox.ready()] == [1, 2]
    before = inbox.stats["repeated_ticks"]
    # a repeat of the last tick and an older one, even with fresh inputs for them
    for s in (2, 1):
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
        inbox.add_tick(tick(s))
    assert inbox.ready() == []
    assert not inbox.waiting
    assert inbox.stats["repeated_ticks"] == before + 2
    assert inbox.stats["skipped_ticks"] == 0


def test_tick_delivered_twice_before_it_is_served_is_served_once_and_leaves_nothing_waiting() -> None:
    inbox = LockstepInbox()
    inbox.add_tick(tick(5))
    inbox.add_tick(tick(5))  # the same tick twice (e.g. a re-delivered sample)
    o, r = inputs(5)
    inbox.add_odom(o)
    inbox.add_obs(r)
    assert [g.tick.step for g in inbox.ready()] == [5]
    assert inbox.ready() == []
    assert not inbox.waiting  # nothing waits for inputs: step 5 was answered
    o, r = inputs(6)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.add_tick(tick(6))
    assert [g.tick.step for g in inbox.ready()] == [6]
    assert inbox.stats["skipped_ticks"] == 0  # every step was answered
    assert inbox.stats["repeated_ticks"] == 1


# ---------------------------------------------------------------- matching: tick field vs time stamp


def test_tick_field_matches_even_when_time_stamps_differ() -> None:
    inbox = LockstepInbox()
    step = 3
    t_tick = 0.1 + 0.2  # 0.30000000000000004
    t_in = 0.3  # the same step's time computed another way
    assert t_tick != t_in
    o = odom(step, t_in)
    r = obs(step, t_in + 1e-9)
    inbox.add_tick(tick(step, t=t_tick))
    inbox.add_odom(o)
    inbox.add_obs(r)
    (g,) = inbox.ready()
    assert g.tick.step == step and g.odom is o and g.obs is r


def test_tick_field_does_not_match_another_step_with_the_same_time() -> None:
    inbox = LockstepInbox()
    inbox.add_tick(tick(3, t=1.0))
    inbox.add_odom(odom(4, 1.0))
    inbox.add_obs(obs(4, 1.0))
    assert inbox.ready() == []
    assert inbox.waiting


def test_legacy_inputs_without_tick_field_match_by_equal_time_stamp() -> None:
    inbox = LockstepInbox()
    o, r = odom(None, 0.5), obs(None, 0.5)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.add_tick(tick(7, t=0.25))  # another time: not its inputs
    assert inbox.ready() == []
    inbox.add_tick(tick(8, t=0.5))
    (g,) = inbox.ready()
    assert g.tick.step == 8 and g.odom is o and g.obs is r
    assert inbox.stats["skipped_ticks"] == 1  # tick 7


def test_legacy_and_tagged_inputs_mix() -> None:
    inbox = LockstepInbox()
    o = odom(None, 0.5)  # old odometry publisher
    r = obs(8, 0.5000001)  # new simulator readings
    inbox.add_tick(tick(8, t=0.5))
    inbox.add_odom(o)
    inbox.add_obs(r)
    (g,) = inbox.ready()
    assert g.odom is o and g.obs is r


# ---------------------------------------------------------------- waiting


def test_waiting_exactly_while_a_tick_waits_for_inputs() -> None:
    inbox = LockstepInbox()
    assert not inbox.waiting
    o, r = inputs(1)
    inbox.add_odom(o)
    inbox.add_obs(r)
    assert not inbox.waiting  # inputs without a tick: nothing waits
    inbox.add_tick(tick(1))
    inbox.ready()
    assert not inbox.waiting  # served
    inbox.add_tick(tick(2))
    assert inbox.ready() == []
    assert inbox.waiting
    o, r = inputs(2)
    inbox.add_odom(o)
    assert inbox.ready() == []
    assert inbox.waiting  # still the readings missing
    inbox.add_obs(r)
    assert len(inbox.ready()) == 1
    assert not inbox.waiting


def test_stats_dict_is_shared_and_preserves_existing_counts() -> None:
    stats = {"steps": 4, "skipped_ticks": 2}
    inbox = LockstepInbox(stats)
    assert inbox.stats is stats
    assert stats["skipped_ticks"] == 2 and stats["steps"] == 4
    for k in ("late_ticks", "dropped_inputs", "duplicate_inputs"):
        assert stats[k] == 0
    inbox.add_tick(tick(1))
    inbox.add_tick(tick(2))
    o, r = inputs(2)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.ready()
    assert stats["skipped_ticks"] == 3


# ---------------------------------------------------------------- forged ticks, re-sent ticks


def test_a_forged_tick_far_ahead_is_refused_and_cannot_skip_the_real_ones() -> None:
    from agents.inbox import MAX_TICK_JUMP

    inbox = LockstepInbox()
    for s in (0, 1):
        o, r = inputs(s)
        inbox.add_odom(o)
        inbox.add_obs(r)
        inbox.add_tick(tick(s))
    assert [g.tick.step for g in inbox.ready()] == [0, 1]
    forged = Tick(t=1.0, seq=10**18, step=10**18, dt=DT)
    assert inbox.add_tick(forged) is False
    assert inbox.stats["out_of_range_ticks"] == 1 and not inbox.waiting
    inbox.add_tick(tick(1 + MAX_TICK_JUMP))  # the edge of the window is still a possible next step
    assert inbox.stats["out_of_range_ticks"] == 1 and inbox.waiting
    o, r = inputs(2)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.add_tick(tick(2))
    assert [g.tick.step for g in inbox.ready()] == [2]
    assert inbox.stats["skipped_ticks"] == 0


def test_a_forged_tick_before_anything_was_answered_is_dropped_once_a_real_one_is() -> None:
    from agents.inbox import MAX_TICK_JUMP

    inbox = LockstepInbox()
    inbox.add_tick(Tick(t=1.0, seq=10**18, step=10**18, dt=DT))  # nothing answered yet: no window to judge by
    o, r = inputs(5)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.add_tick(tick(5))
    assert [g.tick.step for g in inbox.ready()] == [5]
    assert inbox.stats["out_of_range_ticks"] == 1
    assert not inbox.waiting, "the forged tick must not wait for inputs forever"
    assert 10**18 > 5 + MAX_TICK_JUMP


def test_a_tick_resent_after_it_was_answered_asks_for_the_answer_again() -> None:
    inbox = LockstepInbox()
    o, r = inputs(3)
    inbox.add_odom(o)
    inbox.add_obs(r)
    assert inbox.add_tick(tick(3)) is False
    assert [g.tick.step for g in inbox.ready()] == [3]
    assert inbox.add_tick(tick(3)) is True  # the last tick answered, again: answer it again
    assert inbox.add_tick(tick(2)) is False  # an older one: not answered again
    assert inbox.ready() == [] and not inbox.waiting


def test_a_tick_before_the_last_one_answered_is_a_new_run() -> None:
    inbox = LockstepInbox()
    o, r = inputs(7)
    inbox.add_odom(o)
    inbox.add_obs(r)
    inbox.add_tick(tick(7))
    inbox.ready()
    assert inbox.is_restart(tick(0)) and inbox.is_restart(tick(6))
    assert not inbox.is_restart(tick(7)) and not inbox.is_restart(tick(8))
    assert not LockstepInbox().is_restart(tick(0))  # nothing answered yet: any first tick is fine
