"""The lockstep inbox: which tick's inputs have arrived, which tick can be answered, what is stale.

Sans-IO: the agent's loop hands it decoded messages (in any order) and asks for the ticks that
are ready; no Zenoh, no threads, no clock, so every path is unit-tested by feeding messages.

A tick is ready when its odometry and its readings message have both arrived. They are matched
to the tick by their ``tick`` field (the simulator stamps both with the step); a publisher that
does not send the field is matched by time stamp, which holds only while one process stamps all
three from one float. Ticks are served in order; once a newer tick is ready, older ticks whose
inputs never came (lost, or published before this agent subscribed) are skipped and counted, and
inputs of ticks that can no longer be served are dropped and counted. A tick more than
``MAX_TICK_JUMP`` steps past the last one answered is not the simulator's next step (a forged or
corrupt tick): it is refused and counted, so it can neither skip the real ticks nor wait forever.
A tick that repeats the last one answered (a simulator re-sending it after an outage) is reported
to the caller, which answers it again with the same twist.
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.messages import Odometry, RangeBearing, Tick

COUNTERS = ("skipped_ticks", "late_ticks", "repeated_ticks", "out_of_range_ticks", "dropped_inputs", "duplicate_inputs")
MAX_TICK_JUMP = 10_000  # steps (640 s at the paper's dt) past the last tick answered


@dataclass(frozen=True)
class ReadyTick:
    tick: Tick
    odom: Odometry
    obs: RangeBearing


def _key(m: Odometry | RangeBearing) -> tuple[str, float]:
    return ("tick", m.tick) if m.tick is not None else ("t", m.t)


class LockstepInbox:
    """stats: ``skipped_ticks`` (never answered), ``late_ticks`` (times more than one tick was waiting),
    ``repeated_ticks`` (a tick already queued, answered or skipped: not served again), ``out_of_range_ticks``
    (more than ``MAX_TICK_JUMP`` steps ahead of the last answered: refused), ``dropped_inputs``
    (inputs of ticks already passed), ``duplicate_inputs`` (a second message for one tick: the newer kept)."""

    def __init__(self, stats: dict[str, int] | None = None) -> None:
        self.ticks: list[Tick] = []
        self.odom: dict[tuple[str, float], Odometry] = {}
        self.obs: dict[tuple[str, float], RangeBearing] = {}
        self.stats = stats if stats is not None else {}
        for k in COUNTERS:
            self.stats.setdefault(k, 0)
        self._served: Tick | None = None

    def _passed(self, key: tuple[str, float]) -> bool:
        last = self._served
        if last is None:
            return False
        return key[1] <= (last.step if key[0] == "tick" else last.t)

    def _put(self, table: dict, m: Odometry | RangeBearing) -> None:
        key = _key(m)
        if self._passed(key):
            self.stats["dropped_inputs"] += 1
            return
        if key in table:
            self.stats["duplicate_inputs"] += 1
        table[key] = m

    def add_odom(self, m: Odometry) -> None:
        self._put(self.odom, m)

    def add_obs(self, m: RangeBearing) -> None:
        self._put(self.obs, m)

    @property
    def last_served(self) -> Tick | None:
        return self._served

    def is_restart(self, tick: Tick) -> bool:
        """A tick before the last one answered: a new simulator run, not a late tick (one simulator sends them in order)."""
        return self._served is not None and tick.step < self._served.step

    def add_tick(self, tick: Tick) -> bool:
        """Queue a tick. True when it repeats the last tick answered: the caller should answer it again."""
        last = self._served
        if last is not None and tick.step > last.step + MAX_TICK_JUMP:
            self.stats["out_of_range_ticks"] += 1
            return False
        passed = last is not None and tick.step <= last.step
        if passed or any(tk.step == tick.step for tk in self.ticks):
            self.stats["repeated_ticks"] += 1  # a re-delivered or out-of-order tick: its step is queued, answered or skipped
            return last is not None and tick.step == last.step
        self.ticks.append(tick)
        self.ticks.sort(key=lambda tk: tk.step)
        return False

    def _inputs(self, tick: Tick) -> tuple[tuple[str, float] | None, tuple[str, float] | None]:
        def find(table: dict) -> tuple[str, float] | None:
            for key in (("tick", tick.step), ("t", tick.t)):
                if key in table:
                    return key
            return None

        return find(self.odom), find(self.obs)

    @property
    def waiting(self) -> bool:
        """A tick is waiting for inputs that have not arrived."""
        return bool(self.ticks)

    def ready(self) -> list[ReadyTick]:
        """The ticks that can be answered now, oldest first (each returned once); older ticks still
        without inputs when a newer one is complete are skipped."""
        out: list[ReadyTick] = []
        while True:
            found = next(((j, keys) for j, tk in enumerate(self.ticks) if None not in (keys := self._inputs(tk))), None)
            if found is None:
                return out
            j, (k_odom, k_obs) = found
            if j > 0:
                self.stats["skipped_ticks"] += j
                del self.ticks[:j]
            if not out and len(self.ticks) > 1:
                self.stats["late_ticks"] += 1
            tick = self.ticks.pop(0)
            out.append(ReadyTick(tick, self.odom.pop(k_odom), self.obs.pop(k_obs)))  # type: ignore[arg-type]
            self._served = tick
            self._forget_passed()
            beyond = [tk for tk in self.ticks if tk.step > tick.step + MAX_TICK_JUMP]
            if beyond:  # queued before any tick was answered: now known not to be the simulator's
                self.stats["out_of_range_ticks"] += len(beyond)
                self.ticks = [tk for tk in self.ticks if tk.step <= tick.step + MAX_TICK_JUMP]

    def _forget_passed(self) -> None:
        for table in (self.odom, self.obs):
            for key in [key for key in table if self._passed(key)]:
                del table[key]
                self.stats["dropped_inputs"] += 1
