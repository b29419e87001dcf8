"""One robot's agent, sans-IO: what a robot's agent is, whichever process hosts it.

A slot holds everything that belongs to one robot (:class:`agents.runtime.AgentRuntime` runs the loops
for N >= 1 slots, one robot per process on a robot, many on a simulation machine): its settings, its
counters (here, not in the settings), its tally of bad payloads, its sequence accounting of what it
receives, its neighbour slots and its row of the numerical core (:class:`agents.neighbors.Neighbors`),
its lockstep inbox (:class:`agents.inbox.LockstepInbox`), its stop-and-go state, and its two numbered
publications (``cmd_vel``, ``belief``: :class:`schemas.codec.Publication`, whose ``put`` the runtime
points at the robot's Zenoh publishers). No Zenoh, no threads, no clock: bytes and messages in,
counters and messages out, so every rule is unit-tested by feeding it.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from agents.core import plugins
from agents.core.agent_step import AgentCore, AgentOutput
from agents.core.belief import BeliefSummary
from agents.inbox import LockstepInbox
from agents.neighbors import Neighbors
from agents.settings import AgentSettings
from schemas.codec import CODECS, Publication, Rejections
from schemas.keys import Keys
from schemas.messages import NeighborBelief, Tick, Twist

log = logging.getLogger("swarm.agent")
MAX_SEQ_JUMP = 100_000  # a sequence number this far ahead is a restarted or foreign publisher, not lost messages
COUNTERS = ("periods", "steps", "missed_periods", "stale_odom_stops", "seq_gaps", "seq_jumps", "readings_without_odom",
            "answers_repeated", "stale_stops", "stale_restarts", "stopped_steps", "controller_faults")  # fmt: skip
# A twist beyond these from a plugin's controller or law is a fault, not a command (no robot this system drives comes
# near: the Khepera III's wheels stop at 0.3 m/s); the built-in laws are not bounded here (a rendezvous law sums over
# its neighbours, so a large complete graph asks for more, and the actuator's saturation clips it).
PLUGIN_MAX_U = 10.0  # [m/s]
PLUGIN_MAX_OMEGA = 100.0  # [rad/s]
FAULT_NOTE_EVERY = 5.0  # [s] a robot's controller faults are reported at most this often


def _discard(data: bytes) -> None:
    raise RuntimeError("a slot's publication was used before the runtime declared its publisher")


class AgentSlot:
    """Robot ``s.robot``'s agent: row ``row`` of ``core`` (a core of its own when None: a batch of one)."""

    def __init__(self, s: AgentSettings, core: AgentCore | None = None, row: int = 0) -> None:
        self.s = s
        self.robot = s.robot
        self.row = row
        self.keys = Keys(s.swarm)
        self.stats: dict[str, int] = {k: 0 for k in COUNTERS}
        self.rejections = Rejections()
        obs_key = self.keys.obs(self.robot)
        self.neighbors = Neighbors(
            self.robot, s.agent, s.neighbors, s.formation_distance, self.stats, lambda reason, detail: self.rejections.add(obs_key, reason, detail),
            core=core, row=row,
        )  # fmt: skip
        self.inbox = LockstepInbox(self.stats)
        self.cmd = Publication("cmd_vel", _discard)
        self.belief = Publication("belief", _discard)
        self.last_twist: Twist | None = None
        self.faults_in_a_row = 0
        self._fault_noted = -float("inf")
        self.bounded = not plugins.is_builtin(s.agent.controller, s.agent.law)  # plugin code: its twists are bounded
        self._last_seq: dict[str, int] = {}
        self._moving: bool | None = None  # stop-and-go: None until a neighbour estimate first drives the robot

    @property
    def core(self) -> AgentCore:
        return self.neighbors.core

    # ------------------------------------------------------------------ in

    def decode(self, kind: str, key: str, payload: bytes, rejections: Rejections | None = None) -> Any:
        """A payload of ``kind`` received on ``key``: the message (its sequence counted), or None (its rejection counted)."""
        msg = CODECS[kind].decode(payload, key, rejections or self.rejections, robot=self.robot if kind != "clock" else None)
        if msg is not None:
            self.count_seq(kind, msg.seq)
        return msg

    def count_seq(self, kind: str, seq: int) -> None:
        """Sequence accounting of one message of ``kind`` (a runtime decodes each tick once and tells every slot)."""
        last = self._last_seq.get(kind)
        if last is not None and seq > last + MAX_SEQ_JUMP:
            self.stats["seq_jumps"] += 1  # not lost messages: a restarted publisher, or a forged number
        elif last is not None and seq > last + 1:
            self.stats["seq_gaps"] += seq - last - 1  # lost or overwritten messages: counted
        self._last_seq[kind] = seq

    # ------------------------------------------------------------------ out

    def wants_belief(self) -> bool:
        """Does this step publish the belief (every ``belief_every`` steps, once the robot has a neighbour slot)?
        Asked after the step's readings are folded into slots (a neighbour first seen counts)."""
        return self.s.belief_every > 0 and self.stats["steps"] % self.s.belief_every == 0 and len(self.neighbors.slots) > 0

    def answer(self, t: float, out: AgentOutput, tick: int | None) -> Twist:
        """This robot's part of a core step's output (its row): counters and its twist (its belief, when
        :meth:`wants_belief` said so, follows with :meth:`publish_belief` once every twist of the step is out).
        A non-finite twist, or one out of range from plugin code, is a fault: a zero twist instead."""
        r = self.row
        u, omega = float(out.u[r]), float(out.omega[r])
        if not (math.isfinite(u) and math.isfinite(omega)):
            return self.fault(t, tick, f"a non-finite twist (u {u!r}, omega {omega!r})")
        if self.bounded and (abs(u) > PLUGIN_MAX_U or abs(omega) > PLUGIN_MAX_OMEGA):
            return self.fault(t, tick, f"a twist out of range (u {u:g} m/s, omega {omega:g} rad/s; at most {PLUGIN_MAX_U:g}, {PLUGIN_MAX_OMEGA:g})")
        self.stats["steps"] += 1
        self.faults_in_a_row = 0
        self._count_stop_and_go(int(out.active[r]) > 0)
        return self.twist(t, u, omega, tick)

    def fault(self, t: float, tick: int | None, what: str, now: float | None = None) -> Twist:
        """The controller failed this robot's step (``what``: it raised, or its twist was unusable): counted, reported
        at most every FAULT_NOTE_EVERY seconds, and a zero twist answers the step."""
        import time

        self.stats["controller_faults"] += 1
        self.faults_in_a_row += 1
        now = time.monotonic() if now is None else now
        if now - self._fault_noted >= FAULT_NOTE_EVERY:
            self._fault_noted = now
            log.warning("%s: the controller (%s, law %s) gave %s: a zero twist (%d faults, %d in a row)", self.robot, self.s.agent.controller,
                        self.s.agent.law, what, self.stats["controller_faults"], self.faults_in_a_row)  # fmt: skip
        return self.zero(t, tick)

    def twist(self, t: float, u: float, omega: float, tick: int | None) -> Twist:
        twist = self.cmd.send(robot=self.robot, t=t, u=u, omega=omega, tick=tick)
        self.last_twist = twist  # type: ignore[assignment]
        return twist  # type: ignore[return-value]

    def zero(self, t: float = 0.0, tick: int | None = None) -> Twist:
        return self.twist(t, 0.0, 0.0, tick)

    def repeat(self, tick: Tick) -> bool:
        """A re-sent tick (the simulator after an outage) this robot has answered: the same answer again."""
        last = self.last_twist
        if last is None or last.tick != tick.step:
            return False
        self.stats["answers_repeated"] += 1
        self.twist(last.t, last.u, last.omega, last.tick)
        return True

    def publish_belief(self, t: float, b: BeliefSummary) -> None:
        """This robot's row of ``b`` on its ``belief`` key (the valid slots, by neighbour name)."""
        r = self.row
        nbs = [
            NeighborBelief(
                neighbor=name,
                x=float(b.mean[r, k, 0]),
                y=float(b.mean[r, k, 1]),
                cov_xx=float(b.cov[r, k, 0, 0]),
                cov_xy=float(b.cov[r, k, 0, 1]),
                cov_yy=float(b.cov[r, k, 1, 1]),
                ess=float(b.ess[r, k]),
            )
            for k, name in sorted(self.neighbors.names().items())
            if b.valid[r, k]
        ]
        self.belief.send(robot=self.robot, t=t, neighbors=nbs, controller=self.s.agent.controller)

    def _count_stop_and_go(self, active: bool) -> None:
        """Stop-and-go as it happens: a robot that had estimates and now has none fresh enough stands
        still (``stale_stops`` once per stop, ``stopped_steps`` per step) until a reading restarts it."""
        if active:
            if self._moving is False:
                self.stats["stale_restarts"] += 1
            self._moving = True
        elif self._moving is not None:  # before the first estimate the robot has not stopped: it never started
            if self._moving:
                self.stats["stale_stops"] += 1
            self._moving = False
            self.stats["stopped_steps"] += 1

    def status_line(self, final: bool = False) -> str:
        st = self.stats
        return (
            f"{self.robot}: {'final' if final else 'status'} periods {st['periods']}, steps {st['steps']}, readings {st['readings']}, "
            f"rejected {self.rejections.by_reason() or 0}, missed periods {st['missed_periods']}, seq gaps {st['seq_gaps']}, "
            f"skipped ticks {st['skipped_ticks']}, dropped inputs {st['dropped_inputs']}, readings without odometry {st['readings_without_odom']}, "
            f"stale stops {st['stale_stops']}, restarts {st['stale_restarts']}, stopped steps {st['stopped_steps']}, "
            f"stale odometry stops {st['stale_odom_stops']}, controller faults {st['controller_faults']}"
        )
