"""The lab file of ``swarm lab LAB.toml``: which robots are real and which simulated, and how to reach them.

A real robot is a Khepera III behind ``swarm gateway`` (its serial line over TCP); a ``ros2`` robot is a ROS 2
base behind ``swarm ros2 robot`` (its ``cmd_vel`` and ``odom`` topics, over rmw_zenoh or the DDS bridge; the
lab's ``[ros2]`` section and the robot's own ``ros2`` table); both are tracked by the lab's tracker: the overhead
camera (``[tracker]``, ``kind = "swistrack"``, the default: ``swarm tracker``, by tracker id or, with
``tracker.associate``, by starting position) or motion capture on ROS 2 (``kind = "ros2"``: ``swarm ros2 tracker``,
one ``PoseStamped`` per body, the robot's ``body`` topic or the tracker's ``template``). A simulated robot is a
robot of ``swarm simulator`` (real time, sensing off). ``swarm sense`` makes every
robot's readings from the poses with ``[sensing]`` and ``[noise]``, so real and simulated robots observe
each other; every robot runs the same agent. Unknown keys are refused with the key named, as in a
scenario file. Units: m, s, rad, Hz.

From the lab two scenarios are derived (one home for what a run is: :class:`~services.config.scenario.Scenario`):
:meth:`Lab.agent_scenario` for the agents and ``swarm sense`` (every robot, named as in the lab) and
:meth:`Lab.sim_scenario` for the simulator (the simulated robots only, at their starting poses).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from agents.core.kinematics import DEFAULT_DT
from schemas.keys import check_name
from agents.core import plugins
from services.config.scenario import MAX_STEPS, AgentSection, Controller, NoiseSection, Scenario, ScenarioError, WorldSection, encode_toml
from services.config.settings import SettingsError, convert, default
from services.real.fakes.lab import FakeLabSettings, FakeOptions
from services.real.fakes.ros2 import FakeRos2Robot, FakeRos2Settings
from services.real.gateways.khepera import GatewaySettings, KheperaOptions
from services.real.gateways.ros2 import Ros2GatewaySettings, Ros2RobotOptions
from services.real.protocols.ros2 import check_topic
from services.real.gateways.rab_board import BoardSettings
from services.real.protocols.khepera import UNITS_PER_MMS_FIRMWARE3
from services.real.trackers.ros2 import Ros2TrackerOptions, Ros2TrackerSettings
from services.real.trackers.swistrack import TrackerOptions, TrackerSettings
from services.sim.sensing import SenseOptions

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Probability = Annotated[float, msgspec.Meta(ge=0, lt=1)]
# a simulated run needs a whole day before its trajectory gets large; a lab without a duration ends on Ctrl-C
UNTIL_STOPPED = 86_400.0


class LabError(ScenarioError):
    """A lab file that cannot be run, with the offending key in the message."""


class _Base(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    pass


class RobotEntry(_Base):
    """One robot: ``kind = "real"`` (a Khepera III: ``khepera`` endpoint, ``tracker_id``), ``"ros2"`` (a ROS 2 base:
    ``ros2`` options over the lab's ``[ros2]``, ``body``) or ``"sim"`` (``pose``)."""

    name: str
    kind: Literal["real", "ros2", "sim"]
    # real: the robot's serial line over TCP, HOST:PORT
    khepera: str | None = None
    # real: the id SwisTrack reports for it (omit with tracker.associate: blobs are matched by position)
    tracker_id: int | None = None
    # sim: the starting pose; real: where it stands at the start (association's first guess, the fake lab's truth)
    pose: tuple[float, float, float] | None = None
    firmware3: bool = False  # real: firmware >= 3.0 motor units (units_per_mms 218.72)
    # real: this robot's gateway options over the lab's [gateway] (e.g. { left_sign = -1 }): any KheperaOptions key
    gateway: dict[str, Any] = msgspec.field(default_factory=dict)
    # real: its range-and-bearing board, { endpoint = "HOST:PORT", ids = { 3 = "r1" } }: the gateway publishes its obs
    rab: BoardSettings | None = None
    # ros2: this robot's options over the lab's [ros2] (e.g. { namespace = "/tb3_0", twist = "stamped" }): any Ros2RobotOptions key
    ros2: dict[str, Any] = msgspec.field(default_factory=dict)
    # tracked by a ROS 2 tracker: its body's PoseStamped topic (default: the tracker's template with its name)
    body: str | None = None


class SwisTrackSection(TrackerOptions, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="kind", tag="swistrack"):
    """``[tracker]`` with ``kind = "swistrack"`` (the default): the overhead camera (:class:`TrackerOptions`)."""


class Ros2TrackerSection(Ros2TrackerOptions, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="kind", tag="ros2"):
    """``[tracker]`` with ``kind = "ros2"``: motion capture on ROS 2 (:class:`Ros2TrackerOptions`)."""


class SensingSection(SenseOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm sense``: its own options (:class:`SenseOptions`) and the scenario's observation model for it."""

    obs_rate: Positive = default(WorldSection, "obs_rate")  # [Hz] per pair
    max_range: Positive | None = None  # [m]
    drop_prob: Probability = 0.0
    graph: Literal["complete", "range"] = "complete"

    def options(self) -> SenseOptions:
        return SenseOptions(max_pose_age=self.max_pose_age, period=self.period, status_every=self.status_every)


class Lab(_Base):
    name: str = "lab"
    description: str = ""
    swarm: str = "lab"
    controller: Controller = "bayesian"
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    duration: Positive | None = None  # [s]; none: until Ctrl-C
    dt: Positive = DEFAULT_DT  # [s] the agents' and the simulator's period
    arena: Positive = 3.0  # [m] for plots
    robots: list[RobotEntry] = msgspec.field(default_factory=list)
    tracker: SwisTrackSection | Ros2TrackerSection = msgspec.field(default_factory=SwisTrackSection)
    sensing: SensingSection = msgspec.field(default_factory=SensingSection)
    noise: NoiseSection = msgspec.field(default_factory=lambda: NoiseSection(sigma_range=0.15, sigma_bearing=0.14))
    agent: AgentSection = msgspec.field(default_factory=AgentSection)
    gateway: KheperaOptions = msgspec.field(default_factory=KheperaOptions)
    ros2: Ros2RobotOptions = msgspec.field(default_factory=Ros2RobotOptions)
    fake: FakeOptions = msgspec.field(default_factory=FakeOptions)

    def names(self) -> list[str]:
        return [r.name for r in self.robots]

    def real(self) -> list[RobotEntry]:
        return [r for r in self.robots if r.kind == "real"]

    def ros2_robots(self) -> list[RobotEntry]:
        return [r for r in self.robots if r.kind == "ros2"]

    def tracked(self) -> list[RobotEntry]:
        """The robots the tracker sees: every one that is not simulated."""
        return [r for r in self.robots if r.kind != "sim"]

    def simulated(self) -> list[RobotEntry]:
        return [r for r in self.robots if r.kind == "sim"]

    def _world(self, robots: list[RobotEntry], poses: bool, graph: str) -> WorldSection:
        s = self.sensing
        return WorldSection(
            robots=len(robots),
            names=[r.name for r in robots],
            dt=self.dt,
            arena=self.arena,
            obs_rate=s.obs_rate,
            max_range=s.max_range,
            drop_prob=s.drop_prob,
            graph=graph,  # type: ignore[arg-type]
            graph_range=s.max_range if graph == "range" else None,
            max_speed=self.gateway.max_speed,
            axle=self.gateway.axle,
            initial_poses=[r.pose for r in robots] if poses else None,  # type: ignore[misc]
        )

    def _scenario(self, world: WorldSection, duration: float | None) -> Scenario:
        return Scenario(
            name=self.name,
            description=self.description,
            seed=self.seed,
            runs=1,
            duration=duration or UNTIL_STOPPED,
            controllers=[self.controller],
            world=world,
            noise=self.noise,
            agent=self.agent,
        )

    def agent_scenario(self) -> Scenario:
        """Every robot, named as in the lab: the agents' noise model, parameters and graph, and ``swarm sense``'s.

        A range graph is fixed from the starting poses, so it needs every robot's ``pose``."""
        graph = self.sensing.graph
        return self._scenario(self._world(self.robots, poses=graph == "range", graph=graph), self.duration)

    def sim_scenario(self) -> Scenario | None:
        """The simulated robots at their starting poses (None when every robot is real). It runs until the
        lab stops it: the lab's duration counts from when every robot is seen, which the simulator cannot know."""
        sim = self.simulated()
        if not sim:
            return None
        return self._scenario(self._world(sim, poses=True, graph="complete"), None)

    # --- each child's settings, whole (a launcher writes them into files: never flags rendered from them)

    def tracker_settings(self) -> TrackerSettings | Ros2TrackerSettings:
        """The tracker's: ``swarm tracker``'s (SwisTrack: the ``[tracker]`` section, the swarm, and the tracked robots'
        ids, or with ``associate`` their starting positions) or ``swarm ros2 tracker``'s (each tracked robot's body)."""
        t = self.tracker
        if isinstance(t, Ros2TrackerSection):
            bodies = {r.name: r.body or t.template.format(robot=r.name) for r in self.tracked()}
            return convert({**msgspec.structs.asdict(t), "swarm": self.swarm, "bodies": bodies}, Ros2TrackerSettings, "tracker")
        real = self.tracked()
        ids = {} if t.associate else {r.tracker_id: r.name for r in real if r.tracker_id is not None}
        initial = {r.name: (r.pose[0], r.pose[1]) for r in real if r.pose is not None} if t.associate else {}
        return convert({**msgspec.structs.asdict(t), "swarm": self.swarm, "ids": ids, "initial": initial}, TrackerSettings, "tracker")

    def gateway_settings(self, robot: RobotEntry) -> GatewaySettings:
        """Real robot ``robot``'s ``swarm gateway``: the ``[gateway]`` section, the robot's own ``gateway`` table over
        it (``firmware3``: 218.72 motor units per mm/s), its endpoint, its board."""
        options: dict[str, Any] = {**msgspec.to_builtins(self.gateway), **robot.gateway}
        if robot.firmware3:
            options["units_per_mms"] = UNITS_PER_MMS_FIRMWARE3
        rab = None if robot.rab is None else msgspec.to_builtins(robot.rab)
        return convert({**options, "robot": robot.name, "khepera": robot.khepera, "swarm": self.swarm, "rab": rab}, GatewaySettings, robot.name)

    def ros2_gateway_settings(self, robot: RobotEntry) -> Ros2GatewaySettings:
        """ROS 2 robot ``robot``'s ``swarm ros2 robot``: the ``[ros2]`` section with the robot's own ``ros2`` table over it."""
        options: dict[str, Any] = {**msgspec.to_builtins(self.ros2), **robot.ros2}
        return convert({**options, "robot": robot.name, "swarm": self.swarm}, Ros2GatewaySettings, robot.name)

    def fake_ros2_settings(self) -> FakeRos2Settings:
        """``swarm fake-ros2``'s for the dry run: a fake base per ROS 2 robot at its pose, on its topics, with its body
        on the ROS 2 tracker's topic; the wheel limit and axle of ``[ros2]``."""
        t = self.tracker
        if not isinstance(t, Ros2TrackerSection):
            raise LabError('swarm lab --fake fakes ROS 2 robots with their motion-capture bodies: give [tracker] kind = "ros2"')
        robots = [
            FakeRos2Robot(robot=self.ros2_gateway_settings(r), pose=r.pose or (0.0, 0.0, 0.0), body=r.body or t.template.format(robot=r.name),
                          body_transport=t.transport, body_domain=t.domain)  # fmt: skip
            for r in self.ros2_robots()
        ]
        return FakeRos2Settings(robots=robots, max_speed=self.ros2.max_speed, axle=self.ros2.axle)

    def fake_settings(self, host: str, swistrack_port: int, khepera_base: int) -> FakeLabSettings:
        """``swarm fake-lab``'s for the dry run: the real robots at their poses and consecutive Khepera ports, the
        camera in the tracker's layout, units and image scale, the ``[fake]`` section."""
        t, real = self.tracker, self.real()
        assert isinstance(t, SwisTrackSection), "the fake lab's camera is a SwisTrack's"
        data: dict[str, Any] = {
            **msgspec.to_builtins(self.fake),
            "robots": [r.name for r in real],
            "poses": {r.name: list(r.pose) for r in real if r.pose is not None},
            "host": host,
            "swistrack_port": swistrack_port,
            "khepera_ports": {r.name: khepera_base + i for i, r in enumerate(real)},
            "ids": {} if t.associate else {r.name: r.tracker_id for r in real if r.tracker_id is not None},
            "layout": t.layout,
            "units": t.units,
            "arena": self.arena,
            "seed": self.seed,
        }
        if t.pixels_per_meter is not None:
            data["pixels_per_meter"] = t.pixels_per_meter
        return convert(data, FakeLabSettings, "fake")


def _check(lab: Lab, origin: str) -> Lab:
    def fail(key: str, why: str) -> LabError:
        return LabError(f"{origin}: {key}: {why}")

    try:
        check_name(lab.swarm, "swarm")
    except ValueError as exc:
        raise fail("swarm", str(exc)) from None
    if len(lab.robots) < 2:
        raise fail("robots", f"a swarm needs at least 2 robots, the lab lists {len(lab.robots)}")
    seen: set[str] = set()
    ids: dict[int, str] = {}
    for i, r in enumerate(lab.robots):
        key = f"robots[{i}]"
        try:
            check_name(r.name, "robot")
        except ValueError as exc:
            raise fail(f"{key}.name", str(exc)) from None
        if r.name in seen:
            raise fail(f"{key}.name", f"{r.name!r} appears twice")
        seen.add(r.name)
        if r.kind == "sim":
            if r.pose is None:
                raise fail(f"{key}.pose", f"simulated robot {r.name} needs its starting pose [x, y, theta]")
            if r.khepera is not None or r.tracker_id is not None or r.gateway or r.rab is not None or r.firmware3 or r.ros2 or r.body is not None:
                raise fail(key, f"simulated robot {r.name} has no khepera endpoint, tracker id, gateway, board, ros2 options or body")
            continue
        if r.kind == "ros2":
            if r.khepera is not None or r.gateway or r.rab is not None or r.firmware3:
                raise fail(key, f"ROS 2 robot {r.name} has no khepera endpoint, Khepera gateway options or board: its options are its ros2 table")
        else:
            if r.ros2:
                raise fail(f"{key}.ros2", f"real robot {r.name} is a Khepera III: ros2 options are for kind = \"ros2\" robots")
            if r.khepera is None:
                raise fail(f"{key}.khepera", f"real robot {r.name} needs its Khepera endpoint HOST:PORT")
            parse_endpoint(r.khepera, f"{origin}: {key}.khepera")
        what = "ROS 2 robot" if r.kind == "ros2" else "real robot"
        if isinstance(lab.tracker, Ros2TrackerSection):
            if r.tracker_id is not None:
                raise fail(f"{key}.tracker_id", f"a ROS 2 tracker names {r.name} by its body's topic (body), not a tracker id")
            if r.body is not None:
                try:
                    check_topic(r.body)
                except ValueError as exc:
                    raise fail(f"{key}.body", str(exc)) from None
        elif r.body is not None:
            raise fail(f"{key}.body", f'a body topic is for a ROS 2 tracker ([tracker] kind = "ros2"); SwisTrack sees {r.name} by its tracker id')
        elif lab.tracker.associate:
            if r.pose is None:
                raise fail(f"{key}.pose", f"tracker.associate matches blobs to starting positions: give {r.name}'s pose")
        elif r.tracker_id is None:
            raise fail(f"{key}.tracker_id", f"{what} {r.name} needs its tracker id (or set tracker.associate)")
        if r.tracker_id is not None:
            if r.tracker_id in ids:
                raise fail(f"{key}.tracker_id", f"id {r.tracker_id} is also {ids[r.tracker_id]}'s")
            ids[r.tracker_id] = r.name
    if len(lab.simulated()) == 1:
        raise fail("robots", "a lab simulates none or at least 2 robots (the simulator's world needs 2); make it real or add one")
    if lab.sensing.graph == "range":
        if lab.sensing.max_range is None:
            raise fail("sensing.graph", "a range graph needs sensing.max_range")
        missing = [r.name for r in lab.robots if r.pose is None]
        if missing:
            raise fail("sensing.graph", f"a range graph is fixed from the starting poses: give the pose of {', '.join(missing)}")
    if isinstance(lab.tracker, SwisTrackSection):
        parse_endpoint(lab.tracker.swistrack, f"{origin}: tracker.swistrack")
    try:  # what the children will be given, refused now with the key named
        if lab.tracked():
            lab.tracker_settings()
        driven: dict[tuple[str, int, str], str] = {}  # (transport, domain, topic) -> the robot whose gateway uses it
        for i, r in enumerate(lab.robots):
            try:
                if r.kind == "real":
                    lab.gateway_settings(r)
                elif r.kind == "ros2":
                    g = lab.ros2_gateway_settings(r)
                    # two drive models on one base would interleave their commands: no ramp, no deadman of either
                    for topic in g.topics():
                        where = (g.transport, g.domain if g.transport == "rmw_zenoh" else 0, topic)
                        if where in driven:
                            raise fail(f"robots[{i}].ros2", f"{r.name}'s {topic} ({g.transport}) is also {driven[where]}'s: "
                                       "give each ROS 2 robot its own namespace or topics")  # fmt: skip
                        driven[where] = r.name
            except SettingsError as exc:
                raise fail(f"robots[{i}].{'gateway' if r.kind == 'real' else 'ros2'}", str(exc).split(": ", 1)[1]) from None
    except SettingsError as exc:
        raise LabError(f"{origin}: {exc}") from None
    for name in lab.fake.hide:
        if name not in [r.name for r in lab.real()]:
            raise fail("fake.hide", f"{name!r} is not a real robot of the lab: the camera sees only those")
    if lab.duration is not None and lab.duration / lab.dt > MAX_STEPS:
        raise fail("duration", f"{lab.duration:g} s is more than {MAX_STEPS} steps of {lab.dt:g} s")
    for key, name, kind in (("controller", lab.controller, "controller"), ("agent.law", lab.agent.law, "law")):
        try:
            plugins.check_name(name, kind)
        except plugins.UnknownName as exc:
            raise fail(key, str(exc)) from None
    try:
        lab.agent_scenario().world_config()
        sim = lab.sim_scenario()
        if sim is not None:
            sim.world_config()
    except ScenarioError as exc:
        raise LabError(f"{origin}: {exc}") from None
    return lab


def parse_endpoint(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); LabError naming ``what`` otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise LabError(f"{what}: expected HOST:PORT, got {text!r}")
    return host, int(port)


def decode_lab(data: bytes | str, origin: str = "lab") -> Lab:
    try:
        raw = msgspec.toml.decode(data)
    except msgspec.DecodeError as exc:
        raise LabError(f"{origin}: not valid TOML: {exc}") from None
    tracker = raw.get("tracker") if isinstance(raw, dict) else None
    if isinstance(tracker, dict) and "kind" not in tracker:
        tracker["kind"] = "swistrack"  # the lab files from before motion capture: SwisTrack's
        data = msgspec.toml.encode(raw)  # decoded again as TOML with the lab's types (a table's keys are strings there)
    try:
        lab = msgspec.toml.decode(data, type=Lab)
    except msgspec.ValidationError as exc:
        raise LabError(f"{origin}: {exc}") from None
    return _check(lab, origin)


def load_lab(path: str | Path) -> Lab:
    """Read and validate a lab file; LabError names the file and the key."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LabError(f"cannot read lab file {p}: {exc.strerror}") from None
    return decode_lab(data, str(p))


def encode_lab(lab: Lab) -> str:
    return encode_toml(lab)
