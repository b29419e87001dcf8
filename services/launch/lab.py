"""``swarm lab LAB.toml``: a real or mixed swarm by one command.

Starts, each as its own process (fresh interpreters, as ``swarm sim`` does) on one Zenoh router
(embedded, or joined with ``connect``): with ``fake``, the fake lab first (fake Khepera IIIs at the
real robots' endpoints, a fake SwisTrack seeing them); the tracker; one gateway per real robot; the
simulator for the simulated robots (real time, sensing off); ``swarm sense``; one agent per robot.
Then it watches every robot's ``pose`` and shows the pairwise RMSE until ``duration`` has passed since
every robot was first seen, or Ctrl-C. Stopping goes in reverse: the simulator first (its robots
freeze), the agents (their last twists are zero), then the gateways (zero wheel speeds), sensing and
tracker, the fake lab.

Faults end honestly: a process that exits during the run, or a robot never seen within
``start_timeout``, ends the run and makes it incomplete (``swarm lab`` exits 1). Every process's
output goes to ``<out>/logs/<process>.log``; the RMSE curve (poses resampled on the camera's frame
period, :func:`services.offline.analysis.align_poses`) and the plots go to ``<out>``.

The run itself (lock, private folder, router or ``connect``, session, recorder, viewer, children that die
with the launcher) is the :class:`~services.launch.context.RunContext`'s. Each child gets its settings
whole, as a file of the run's private folder (``--settings``; the agents and ``swarm sense`` their
scenario): every field a service has is settable from the lab file, none is rendered into flags.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from agents.core.world import CONVERGED_RMSE, pairwise_rmse, time_below
from agents.settings import AgentSettings
from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from services.config.lab import Lab, LabError, RobotEntry, SwisTrackSection, encode_lab, parse_endpoint
from services.config.scenario import encode_scenario
from services.config.settings import default, to_toml
from services.launch.context import ChildProcesses, RunContext, check_run, cli, manifest
from services.real.trackers.swistrack import TrackerSettings

log = logging.getLogger("swarm.lab")
READY_TIMEOUT = 30.0  # [s] for the fake lab to listen
RESTART_AFTER = 1.0  # [s] from a process's exit to its restart (--restart): a process failing at start cannot spin


@dataclass
class LabSettings:
    lab: Lab
    fake: bool = False
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    out: Path = Path("out/lab")
    record: Path | None = None
    log_level: str = "info"  # of the lab's processes (their logs are files)
    force: bool = False
    start_timeout: float = 60.0  # [s] for every robot's first pose
    status_every: float = default(AgentSettings, "status_every")  # [s] of the agents' status lines (the services': the lab file's)
    view: str | None = None  # swarm lab --view HOST:PORT: the browser viewer (services/view) on the lab's session
    restart: int = 0  # a process that exits during the run is started again, up to this many times (0: its exit ends the run)


@dataclass
class LabResult:
    names: list[str]
    times: np.ndarray  # (T,) [s] since every robot was first seen
    poses: np.ndarray  # (T, N, 3)
    ran: float = 0.0  # [s] of wall time since every robot was first seen
    planned: float | None = None
    interrupted: bool = False
    failed: list[str] = field(default_factory=list)  # processes that exited during the run, with their status
    unseen: list[str] = field(default_factory=list)  # robots never seen
    gaps: int = 0  # resampled instants left out (a robot unseen for longer than 1.5 frame periods)
    recording: str | None = None
    recording_failed: bool = False
    rejected_poses: int = 0
    wheels_zeroed: list[str] = field(default_factory=list)  # robots whose gateway died: the launcher sent zero speeds itself
    not_stopped: list[str] = field(default_factory=list)  # ... and those whose serial line did not acknowledge them
    restarts: dict[str, list[str]] = field(default_factory=dict)  # process -> how each of its exits went (--restart)

    @property
    def rmse(self) -> np.ndarray:
        return pairwise_rmse(self.poses) if len(self.times) else np.empty(0)

    def faults(self) -> list[str]:
        out = []
        if self.unseen:
            out.append(f"never seen: {', '.join(self.unseen)}")
        if self.failed:
            out.append("exited during the run: " + "; ".join(self.failed))
        if self.restarts:  # a restart is a fault survived, not a fault undone: the run says so
            out.append("restarted during the run: " + "; ".join(f"{n} {len(v)}x ({', '.join(v)})" for n, v in sorted(self.restarts.items())))
        if self.recording_failed:
            out.append("the recording failed")
        if self.wheels_zeroed:
            out.append(f"wheels zeroed by swarm lab after their gateway died: {', '.join(sorted(set(self.wheels_zeroed)))}")
        if self.not_stopped:
            out.append(f"NOT STOPPED (their gateway died and their serial line did not acknowledge zero speeds; stop them by hand): "
                       f"{', '.join(self.not_stopped)}")  # fmt: skip
        return out

    @property
    def complete(self) -> bool:
        return not self.faults() and not self.interrupted


def check_settings(s: LabSettings) -> None:
    """What can be refused before anything starts (LabError / PathError / ValueError, one line each)."""
    check_run(s.out, s.force, s.connect, s.listen, s.record)
    if s.fake:
        if s.lab.real():
            if not isinstance(s.lab.tracker, SwisTrackSection):
                raise LabError("swarm lab --fake sees fake Khepera IIIs with a fake SwisTrack: a lab with real robots and a ROS 2 tracker cannot be faked")
            fake_ports(s.lab)
        if s.lab.ros2_robots():
            s.lab.fake_ros2_settings()


def fake_ports(lab: Lab) -> tuple[str, int, int]:
    """(host, SwisTrack port, first Khepera port) of the fake lab at the lab file's endpoints (LabError if it cannot)."""
    assert isinstance(lab.tracker, SwisTrackSection)
    host, track_port = parse_endpoint(lab.tracker.swistrack, "tracker.swistrack")
    real = lab.real()
    if not real:
        return host, track_port, 0
    ends = [parse_endpoint(r.khepera or "", f"{r.name}.khepera") for r in real]
    base = ends[0][1]
    for i, (r, (h, port)) in enumerate(zip(real, ends)):
        if h != host or port != base + i:
            raise LabError(
                f"swarm lab --fake starts one fake lab on {host}: the real robots' khepera endpoints must be {host}:{base}, "
                f"{host}:{base + 1}, ... in the file's order ({r.name} is {h}:{port})"
            )
    return host, track_port, base


def _stop_wheels(lab: Lab, robot: RobotEntry, rc: int, result: LabResult, session: zenoh.Session) -> None:
    """Robot ``robot``'s gateway ended with status ``rc`` outside an orderly stop: send its robot zero speeds from
    here (:func:`services.real.gateways.khepera.stop_wheels`, through the drive model; a ROS 2 robot zero twists on
    its cmd_vel, :func:`services.real.gateways.ros2.stop_robot`, from the lab's session), and say which it was."""
    from services.real.gateways.khepera import stop_wheels

    if robot.kind == "ros2":
        from services.real.gateways.ros2 import stop_robot

        r2 = lab.ros2_gateway_settings(robot)
        try:
            heard = stop_robot(session, r2)  # a publish has no acknowledgement: a matched subscriber is what can be known
        except Exception as exc:  # the run's verdict must still be given, whatever the session says
            log.error("%s: zero twists could not be sent: %s", robot.name, exc)
            heard = False
        if heard:
            result.wheels_zeroed.append(robot.name)
            log.warning("%s: its gateway ended with status %d; swarm lab sent zero twists on %s itself", robot.name, rc, r2.topics()[0])
        else:
            result.not_stopped.append(robot.name)
            log.error("%s: its gateway ended with status %d and no subscriber of %s was there for swarm lab's zero twists: "
                      "it may still be driving; STOP IT BY HAND", robot.name, rc, r2.topics()[0])  # fmt: skip
        return
    s = lab.gateway_settings(robot)
    t0 = time.monotonic()
    if stop_wheels(s):
        result.wheels_zeroed.append(robot.name)
        log.warning("%s: its gateway ended with status %d; swarm lab sent the robot at %s zero speeds itself (acknowledged after %.2f s)",
                    robot.name, rc, s.khepera, time.monotonic() - t0)  # fmt: skip
    else:
        result.not_stopped.append(robot.name)
        log.error("%s: its gateway ended with status %d and the robot at %s did not acknowledge zero speeds within %.0f s: "
                  "it may still be driving; STOP IT BY HAND (its power switch)", robot.name, rc, s.khepera, time.monotonic() - t0)  # fmt: skip


def commands(s: LabSettings, run: RunContext, agents_file: Path, sim_file: Path | None) -> list[tuple[str, dict[str, list[str]]]]:
    """The lab's process groups in starting order: (group, {process name: command line}); each service's settings are
    written into the run's private folder here."""
    lab, level = s.lab, s.log_level
    bus = ["--mode", "client", "--connect", run.endpoint, "--log-level", level]
    groups: list[tuple[str, dict[str, list[str]]]] = []
    real = lab.real()
    if s.fake and real:
        fake = run.file("fake-lab.toml", to_toml(lab.fake_settings(*fake_ports(lab))))
        groups.append(("fake lab", {"fake-lab": cli("fake-lab", "--settings", str(fake), "--log-level", level)}))
    if s.fake and lab.ros2_robots():
        fake = run.file("fake-ros2.toml", to_toml(lab.fake_ros2_settings()))
        groups.append(("fake ROS 2 robots", {"fake-ros2": cli("fake-ros2", "--settings", str(fake), *bus)}))
    services: dict[str, list[str]] = {}
    if lab.tracked():
        tracker = lab.tracker_settings()
        command = ("tracker",) if isinstance(tracker, TrackerSettings) else ("ros2", "tracker")
        services["tracker"] = cli(*command, "--settings", str(run.file("tracker.toml", to_toml(tracker))), *bus)
        for r in real:
            gw = to_toml(lab.gateway_settings(r))
            services[f"gateway-{r.name}"] = cli("gateway", "--settings", str(run.file(f"gateway-{r.name}.toml", gw)), *bus)
        for r in lab.ros2_robots():
            gw = to_toml(lab.ros2_gateway_settings(r))
            services[f"gateway-{r.name}"] = cli("ros2", "robot", "--settings", str(run.file(f"gateway-{r.name}.toml", gw)), *bus)
    sense = run.file("sense.toml", to_toml(lab.sensing.options()))
    services["sense"] = cli("sense", "--scenario", str(agents_file), "--settings", str(sense), "--swarm", lab.swarm, *bus)
    groups.append(("service", services))
    agents = {
        r.name: cli("agent", "--robot", r.name, "--scenario", str(agents_file), "--controller", lab.controller, "--clock", "realtime",
                    "--status-every", str(s.status_every), "--swarm", lab.swarm, *bus)  # fmt: skip
        for r in lab.robots
    }
    groups.append(("agent", agents))
    if sim_file is not None:
        # last in, first out: the simulated robots freeze before their agents go, so its log does not call them dropped
        groups.append(("simulator", {"simulator": cli("simulator", "--scenario", str(sim_file), "--realtime", "--sensing", "off", "--swarm", lab.swarm, *bus)}))
    return groups


def _wait_listening(host: str, port: int, timeout: float, procs: ChildProcesses) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(p.poll() is not None for p in procs.procs):
            raise LabError("the fake lab exited at start: see its log")
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise LabError(f"the fake lab did not listen on {host}:{port} within {timeout:g} s")


class PoseLog:
    """Every robot's poses as they arrive (receive time, monotonic): the lab's view of the swarm."""

    def __init__(self, names: list[str], keys: Keys) -> None:
        self.names = names
        self.keys = keys
        self.rows: dict[str, list[tuple[float, float, float, float]]] = {n: [] for n in names}
        self.rejections = Rejections()
        self._lock = threading.Lock()

    def on_pose(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            robot, _ = self.keys.parse(key)
        except ValueError:
            return
        if robot not in self.rows:
            return
        msg = CODECS["pose"].decode(sample.payload.to_bytes(), key, self.rejections, robot=robot)
        if msg is not None:
            with self._lock:
                self.rows[robot].append((time.monotonic(), msg.x, msg.y, msg.theta))  # type: ignore[arg-type]

    def seen(self) -> list[str]:
        with self._lock:
            return [n for n in self.names if self.rows[n]]

    def latest(self) -> np.ndarray | None:
        """(N, 3) the latest pose of every robot, or None until every robot has been seen."""
        with self._lock:
            if not all(self.rows[n] for n in self.names):
                return None
            return np.array([self.rows[n][-1][1:] for n in self.names])

    def aligned(self, t0: float) -> tuple[np.ndarray, np.ndarray, int]:
        """(times (T,) [s] since ``t0``, poses (T, N, 3), instants left out): every robot on one time grid."""
        from services.offline.analysis import align_poses

        with self._lock:
            per = {n: np.array([r for r in self.rows[n] if r[0] >= t0 - 1.0], dtype=float) for n in self.names}
        if any(v.shape[0] < 2 for v in per.values()):
            return np.empty(0), np.empty((0, len(self.names), 3)), 0
        times, poses, dropped, _ = align_poses(per)
        keep = times >= t0
        return times[keep] - t0, poses[keep], dropped


def run_lab(s: LabSettings, stop: threading.Event, progress: Callable[[float, float | None, int], None] | None = None) -> LabResult:
    """Run the lab until its duration or ``stop``; every process is stopped on every exit path.

    progress(seconds since every robot was seen (0 before), RMSE [m] or None, robots seen): twice a second."""
    lab = s.lab
    check_settings(s)
    names = lab.names()
    keys = Keys(lab.swarm)
    poses = PoseLog(names, keys)
    result = LabResult(names=names, times=np.empty(0), poses=np.empty((0, len(names), 3)), planned=lab.duration)
    logs = s.out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    with RunContext(s.out, s.force, s.connect, s.listen, prefix="swarm-lab-") as run:
        agents_scn, sim_scn = lab.agent_scenario(), lab.sim_scenario()
        (s.out / "lab.toml").write_text(encode_lab(lab))
        agents_file = run.file("agents.toml", encode_scenario(agents_scn))
        sim_file = None if sim_scn is None else run.file("sim.toml", encode_scenario(sim_scn))
        run.enter(run.session.declare_subscriber(keys.every("pose"), poses.on_pose))
        if s.record is not None:
            run.record(s.record, lab.swarm, manifest(agents_scn, lab.controller, "realtime", lab.swarm) | {"lab_toml": encode_lab(lab), "fake_lab": str(s.fake)})
        if s.view is not None:  # swarm lab --view: the viewer beside the lab, its URL printed; stopped with the run
            run.view(lab.swarm, s.view)

        opened: set[str] = set()

        def output(name: str):  # type: ignore[no-untyped-def]
            # a restarted process appends to its log: what the one before it said stays
            f = run.enter(open(logs / f"{name}.log", "a" if name in opened else "w"))
            if name in opened:
                f.write(f"--- swarm lab: {name} restarted ---\n")
                f.flush()
            opened.add(name)
            return f

        for what, cmds in commands(s, run, agents_file, sim_file):
            group = run.start(cmds, output, what=f"{what} process")
            if what == "fake lab":
                host, port, _ = fake_ports(lab)
                _wait_listening(host, port, READY_TIMEOUT, group)
        groups = run.groups
        gateways = {f"gateway-{r.name}": r for r in lab.tracked()}
        log.info("lab %s: %d processes started on %s", lab.name, sum(len(g.procs) for g in groups), run.endpoint)
        started = time.monotonic()
        t0: float | None = None
        next_report = started
        pending: dict[str, tuple[ChildProcesses, float]] = {}  # --restart: process -> (its group, when it starts again)
        while not stop.is_set():
            now = time.monotonic()
            for g in groups:
                for name, rc in g.exited():
                    if name in pending:
                        continue
                    if len(result.restarts.get(name, [])) < s.restart:
                        result.restarts.setdefault(name, []).append(f"status {rc} at {now - started:.1f} s")
                        log.warning("%s %s exited during the run with status %d: restarting it in %.0f s (restart %d of %d); see %s",
                                    g.what, name, rc, RESTART_AFTER, len(result.restarts[name]), s.restart, logs / f"{name}.log")  # fmt: skip
                        if name in gateways:
                            _stop_wheels(lab, gateways[name], rc, result, run.session)
                        pending[name] = (g, now + RESTART_AFTER)
                        continue
                    label = f"{name} (status {rc})"
                    if label not in result.failed:
                        result.failed.append(label)
                        log.warning("%s %s exited during the run with status %d: see %s", g.what, name, rc, logs / f"{name}.log")
                        if name in gateways:  # it may not have run its exit (SIGKILL, a crash): its robot drives on
                            _stop_wheels(lab, gateways[name], rc, result, run.session)
            if result.failed:
                break
            for name, (g, at) in list(pending.items()):
                if now >= at:
                    del pending[name]
                    log.info("%s %s started again (pid %d)", g.what, name, g.restart(name).pid)
            latest = poses.latest()
            if t0 is None and latest is not None:
                t0 = now
                log.info("every robot seen after %.1f s", now - started)
            if t0 is None and now - started > s.start_timeout:
                result.unseen = [n for n in names if n not in poses.seen()]
                break
            if t0 is not None and lab.duration is not None and now - t0 >= lab.duration:
                break
            if progress is not None and now >= next_report:
                next_report = now + 0.5
                progress(0.0 if t0 is None else now - t0, None if latest is None else float(pairwise_rmse(latest[None])[0]), len(poses.seen()))
            stop.wait(0.1)
        result.interrupted = stop.is_set()
        end = time.monotonic()
        result.ran = 0.0 if t0 is None else end - t0
        for g in reversed(groups):  # agents first: their last twists are zero; then gateways stop the wheels
            g.terminate(own_exit=0.0)
            for name, rc in g.exited():
                # a gateway that had to be killed, or died in the stopping, may not have sent its last zero
                if name in gateways and rc != 0 and gateways[name].name not in result.wheels_zeroed + result.not_stopped:
                    _stop_wheels(lab, gateways[name], rc, result, run.session)
        result.recording, result.recording_failed = run.finish_recording()
        result.rejected_poses = poses.rejections.total
        if t0 is not None:
            result.times, result.poses, result.gaps = poses.aligned(t0)
    return result


def report(s: LabSettings, res: LabResult) -> str:
    """Write ``rmse.csv``, ``rmse.png`` and ``trajectories.png`` into ``s.out``; the run's summary as text."""
    from services.offline.plots import plot_rmse, plot_trajectories
    from services.offline.results import write_rmse_csv

    lab, out = s.lab, s.out
    lines = []
    c = lab.controller
    kinds = ", ".join(f"{r.name} {r.kind}" for r in lab.robots)
    if len(res.times) >= 2:
        rmse = res.rmse
        write_rmse_csv(out / "rmse.csv", res.times, {c: rmse[None]})
        plot_rmse(res.times, {c: rmse[None]}, out / "rmse.png", title=f"swarm lab {lab.name}: {c}")
        plot_trajectories({c: res.poses}, out / "trajectories.png", lab.arena, title=f"{lab.name}: {len(lab.tracked())} real + {len(lab.simulated())} simulated")
        conv = time_below(rmse, res.times)
        lines.append(
            f"ran {res.ran:.1f} s ({kinds}); RMSE from the poses {rmse[0]:.3f} -> {rmse[-1]:.3f} m; below {CONVERGED_RMSE:g} m "
            + ("never" if not np.isfinite(conv) else f"at {conv:.1f} s")
            + (f"; {res.gaps} instants inside tracking gaps left out" if res.gaps else "")
        )
        lines.append(f"wrote {out / 'rmse.csv'}, {out / 'rmse.png'}, {out / 'trajectories.png'}, {out / 'lab.toml'}; logs in {out / 'logs'}")
    else:
        lines.append(f"no RMSE curve: the robots were not all seen long enough; logs in {out / 'logs'}")
    if res.rejected_poses:
        lines.append(f"rejected pose payloads: {res.rejected_poses}")
    if res.recording is not None:
        lines.append(res.recording)
    faults = res.faults()
    if res.interrupted and not faults:
        lines.append("run interrupted")
    else:
        lines.append("run complete" if not faults else "run INCOMPLETE: " + "; ".join(faults))
    return "\n".join(lines)
