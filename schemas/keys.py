"""The one module that owns key expressions.

    swarm/<swarm>/<robot>/pose        Pose          simulator / SwisTrack ingest / replay
    swarm/<swarm>/<robot>/obs         RangeBearing  simulator / gateway / replay -> the robot's agent
    swarm/<swarm>/<robot>/odom        Odometry      simulator / gateway / replay -> the robot's agent
    swarm/<swarm>/<robot>/cmd_vel     Twist         the robot's agent -> simulator / gateway
    swarm/<swarm>/<robot>/belief      Belief        the robot's agent -> recorder, viewers
    swarm/<swarm>/clock               Tick          simulator (lockstep) -> agents
    swarm/<swarm>/<robot>/alive/<role>  liveliness token of a robot's process (ROBOT_ROLES: agent, gateway)
    swarm/<swarm>/world/alive/<role>    liveliness token of a world service (WORLD_ROLES: simulator, sense, ...)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"  # robots, swarms and roles: safe inside a key, the same in messages
NAME = re.compile(NAME_PATTERN)
ROBOT_KINDS = ("pose", "obs", "odom", "cmd_vel", "belief")
ROOT = "swarm"
WORLD = "world"  # the robot segment of the world services' tokens
# Liveliness roles: who declares which token. A robot role's token is under the robot's name
# (one agent and one gateway per robot); a world role's under ``world`` (one per swarm, or a watcher).
ROBOT_ROLES = ("agent", "gateway")
WORLD_ROLES = ("simulator", "sense", "tracker", "recorder", "viewer")
ROLES = ROBOT_ROLES + WORLD_ROLES


def check_name(name: str, what: str) -> str:
    if not NAME.match(name):
        raise ValueError(f"{what} {name!r} is not a valid name: use 1-64 letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True)
class Keys:
    """Key expressions of one swarm (default ``demo``)."""

    swarm: str = "demo"

    def __post_init__(self) -> None:
        check_name(self.swarm, "swarm")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    def robot(self, robot: str, kind: str) -> str:
        if kind not in ROBOT_KINDS:
            raise ValueError(f"unknown key kind {kind!r}; one of {', '.join(ROBOT_KINDS)}")
        return f"{self.prefix}/{check_name(robot, 'robot')}/{kind}"

    def pose(self, robot: str) -> str:
        return self.robot(robot, "pose")

    def obs(self, robot: str) -> str:
        return self.robot(robot, "obs")

    def odom(self, robot: str) -> str:
        return self.robot(robot, "odom")

    def cmd_vel(self, robot: str) -> str:
        return self.robot(robot, "cmd_vel")

    def belief(self, robot: str) -> str:
        return self.robot(robot, "belief")

    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def alive(self, robot: str, role: str) -> str:
        return f"{self.prefix}/{check_name(robot, 'robot')}/alive/{check_name(role, 'role')}"

    def world(self, role: str) -> str:
        """The token of a world service (one of :data:`WORLD_ROLES`): ``swarm/<swarm>/world/alive/<role>``."""
        if role not in WORLD_ROLES:
            raise ValueError(f"unknown world role {role!r}; one of {', '.join(WORLD_ROLES)}")
        return self.alive(WORLD, role)

    def every(self, kind: str) -> str:
        """Wildcard over all robots: ``swarm/<swarm>/*/<kind>``."""
        if kind not in ROBOT_KINDS:
            raise ValueError(f"unknown key kind {kind!r}")
        return f"{self.prefix}/*/{kind}"

    def every_alive(self, role: str = "*") -> str:
        return f"{self.prefix}/*/alive/{role}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def parse(self, key: str) -> tuple[str | None, str]:
        """``(robot, kind)`` of a key of this swarm; robot None for the clock. ValueError otherwise."""
        parts = str(key).split("/")
        if len(parts) < 3 or parts[0] != ROOT or parts[1] != self.swarm:
            raise ValueError(f"key {key!r} is not under {self.prefix}/")
        if len(parts) == 3 and parts[2] == "clock":
            return None, "clock"
        if len(parts) == 4 and parts[3] in ROBOT_KINDS:
            return parts[2], parts[3]
        if len(parts) == 5 and parts[3] == "alive":
            return parts[2], "alive"
        raise ValueError(f"key {key!r} is not a swarm key")
