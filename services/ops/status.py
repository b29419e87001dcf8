"""``swarm status``: who is alive in the swarm and how recently each robot's keys carried a message.

The swarm's ``ros2 node list``: the liveliness tokens (``swarm/<swarm>/<robot>/alive/<role>``: an agent,
a gateway, the simulator under the robot name ``world``, ...) and, over a short listening window, the
messages per robot and key kind (rate, and the age of the last one). :class:`StatusBoard` is sans-IO
(tokens and samples in, rows out); :func:`survey` is the adapter on an open session.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import zenoh

from schemas.keys import ROBOT_KINDS, ROOT, WORLD

KINDS = (*ROBOT_KINDS, "clock")
# What a healthy process publishes itself, per role (a robot's keys, or for the world services any robot's): an
# agent its twists, a gateway its robot's odometry, the simulator its clock or the poses, sense the readings, a
# tracker the poses. The recorder and the viewer publish nothing: their token is all there is to see.
OWN_OUTPUT = {"agent": ("cmd_vel",), "gateway": ("odom",), "simulator": ("clock", "pose"), "sense": ("obs",), "tracker": ("pose",)}


@dataclass
class RobotStatus:
    swarm: str
    robot: str
    roles: list[str] = field(default_factory=list)  # alive tokens
    messages: dict[str, int] = field(default_factory=dict)  # kind -> count in the window
    last: float | None = None  # [s, monotonic] the last message on any of its keys


class StatusBoard:
    """Tokens and samples of one survey; ``rows`` the result, swarm by swarm, robot by robot."""

    def __init__(self, swarm: str | None = None) -> None:
        self.swarm = swarm
        self.robots: dict[tuple[str, str], RobotStatus] = {}
        self.foreign = 0  # keys under swarm/ that are not swarm keys
        self._lock = threading.Lock()

    def _parse(self, key: str) -> tuple[str, str, str, str | None] | None:
        """(swarm, robot, kind, role) of a swarm key; the clock belongs to robot ``world``."""
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != ROOT or (self.swarm is not None and parts[1] != self.swarm):
            return None
        if len(parts) == 3 and parts[2] == "clock":
            return parts[1], "world", "clock", None
        if len(parts) == 4 and parts[3] in ROBOT_KINDS:
            return parts[1], parts[2], parts[3], None
        if len(parts) == 5 and parts[3] == "alive":
            return parts[1], parts[2], "alive", parts[4]
        return None

    def _robot(self, swarm: str, robot: str) -> RobotStatus:
        r = self.robots.get((swarm, robot))
        if r is None:
            r = self.robots[(swarm, robot)] = RobotStatus(swarm, robot)
        return r

    def token(self, key: str) -> None:
        p = self._parse(key)
        with self._lock:
            if p is None or p[2] != "alive":
                self.foreign += 1
                return
            r = self._robot(p[0], p[1])
            if p[3] not in r.roles:
                r.roles.append(p[3])  # type: ignore[arg-type]
                r.roles.sort()

    def sample(self, key: str, now: float) -> None:
        p = self._parse(key)
        with self._lock:
            if p is None or p[2] == "alive":
                self.foreign += p is None
                return
            r = self._robot(p[0], p[1])
            r.messages[p[2]] = r.messages.get(p[2], 0) + 1
            r.last = now

    def rows(self) -> list[RobotStatus]:
        with self._lock:
            return [self.robots[k] for k in sorted(self.robots, key=lambda k: (k[0], k[1] == "world", len(k[1]), k[1]))]

    def unhealthy(self, expected: list[str], window: float) -> list[tuple[str, str]]:
        """Of ``ROBOT/ROLE`` entries (``SWARM/ROBOT/ROLE``; ROBOT/ROLE in the survey's swarm, or the one swarm that
        has it), those not healthy, with why: no token; a token in several swarms (which one is meant?); or, over a
        listening ``window`` > 0, a token but none of the process's own output (OWN_OUTPUT: a hung or stopped
        agent keeps its token, and the messages *to* its robot are not its)."""
        rows = self.rows()
        out = []
        for entry in expected:
            parts = entry.split("/")
            robot, role = parts[-2], parts[-1]
            swarms = sorted({r.swarm for r in rows if r.robot == robot and role in r.roles and (len(parts) == 2 or r.swarm == parts[0])})
            if not swarms:
                out.append((entry, "no token"))
                continue
            if len(swarms) > 1:
                out.append((entry, f"alive in several swarms ({', '.join(swarms)}): give --swarm, or SWARM/ROBOT/ROLE"))
                continue
            kinds = OWN_OUTPUT.get(role, ())
            if window <= 0 or not kinds:
                continue
            mine = [r for r in rows if r.swarm == swarms[0] and (r.robot == robot or robot == WORLD)]
            if not any(r.messages.get(k) for r in mine for k in kinds):
                out.append((entry, f"its token is alive, but no {' or '.join(kinds)} of its own in {window:g} s"))
        return out


def survey(session: zenoh.Session, board: StatusBoard, window: float, timeout: float = 2.0) -> None:
    """Fill ``board``: the tokens alive now (a liveliness query and a history subscriber, as
    :func:`agents.presence.token_alive` does) and every swarm message for ``window`` seconds."""
    prefix = f"{ROOT}/{board.swarm}" if board.swarm else f"{ROOT}/*"
    tokens = session.liveliness().declare_subscriber(f"{prefix}/*/alive/*", lambda s: board.token(str(s.key_expr)), history=True)
    data = session.declare_subscriber(f"{prefix}/**", lambda s: board.sample(str(s.key_expr), time.monotonic()))
    try:
        for reply in session.liveliness().get(f"{prefix}/*/alive/*", timeout=timeout):
            if reply.ok is not None:
                board.token(str(reply.ok.key_expr))
        time.sleep(window)
    finally:
        data.undeclare()
        tokens.undeclare()


def format_board(board: StatusBoard, window: float, now: float) -> str:
    rows = board.rows()
    if not rows:
        return "nobody alive" + (f" in swarm {board.swarm}" if board.swarm else "") + f"; no message in {window:g} s"
    kinds = [k for k in KINDS if any(k in r.messages for r in rows)]
    head = ["swarm", "robot", "alive", *kinds, "last message"]
    table = [head]
    for r in rows:
        rates = [f"{r.messages[k] / window:.1f} Hz" if k in r.messages and window > 0 else "-" for k in kinds]
        last = "-" if r.last is None else f"{now - r.last:.2f} s ago"
        table.append([r.swarm, r.robot, ",".join(r.roles) or "(no token)", *rates, last])
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table]
    alive = sum(len(r.roles) for r in rows)
    lines.append(f"{alive} processes alive; rates over {window:g} s" + (f"; {board.foreign} keys under swarm/ that are not swarm keys" if board.foreign else ""))
    return "\n".join(lines)
