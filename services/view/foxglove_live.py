"""The live swarm on a Foxglove WebSocket server (``swarm view --foxglove``), with the ``foxglove-sdk`` package.

:class:`FoxgloveBridge` subscribes to every key of a swarm on an open Zenoh session and serves, on
its own foxglove-sdk server (``127.0.0.1:8765`` by default; port 0: a free port), with no plugin
needed in Foxglove:

- ``/tf``: ``foxglove.FrameTransforms``, frame ``arena`` -> robot, one per Pose: the very message
  (JSON, the same JSON schema) the recorder writes, from :mod:`services.record.foxglove`;
- ``/scene``: ``foxglove.SceneUpdate`` (the SDK's protobuf schema) in the ``arena`` frame: one entity
  ``robot/<robot>`` per robot (a cube, an arrow along its heading, its name) and one entity
  ``belief/<observer>`` per agent with the 2-sigma ellipse of each neighbour's belief. A Belief is in
  its observer's frame (x forward, y left, :class:`schemas.messages.NeighborBelief`): it is drawn
  with the observer's latest pose, mean ``p + R(theta) m`` and covariance ``R(theta) S R(theta)^T``;
  an observer whose pose is not known yet gets no ellipse until its pose arrives. The scene is
  sent whole (every robot, every belief) at most every ``scene_period`` seconds, when something changed;
- every raw channel, topic = its key (``swarm/<swarm>/<robot>/<kind>``, ``swarm/<swarm>/clock``), as
  JSON with the schema of ``swarm schema`` (named ``swarm.Pose``, ... as in the recordings), advertised
  when its first message arrives.

As in the recorder, Zenoh callbacks only queue the sample; the bridge's thread decodes (the validating
codecs: bad payloads are counted in ``rejections``, never shown) and logs. The server has its own
foxglove ``Context``, so nothing else logged in the process reaches it. ``foxglove`` is imported in
:meth:`FoxgloveBridge.start`, never at import time.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import zlib
from collections import Counter
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from schemas.codec import Rejections, decode_data
from schemas.keys import Keys
from schemas.messages import Belief, Pose
from services.record.foxglove import FOXGLOVE_FRAME_TRANSFORMS_SCHEMA, FOXGLOVE_TF, TF_TOPIC, frame_transform
from services.record.mcap_io import schema_bytes, schema_name, to_ns
from services.view.arena import belief_in_arena

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("swarm.view.foxglove")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SCENE_TOPIC = "/scene"
ARENA_FRAME = "arena"
ELLIPSE_SIGMA = 2.0
ELLIPSE_POINTS = 48
QUEUE_LIMIT = 100_000  # samples waiting for the bridge's thread; past it they are counted as overflow
# foxglove-sdk 0.30's WebSocketServer.stop() blocks while a TCP connection has not finished its WebSocket
# handshake (a port probe, a half-open client): the bridge waits for it at most this long [s], then goes on
STOP_TIMEOUT = 2.0
_json = msgspec.json.Encoder()
# robot colours (RGB), chosen by a stable hash of the name: the same robot has the same colour in every run
PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]  # fmt: skip


class BridgeStartError(RuntimeError):
    """The Foxglove server could not start (typically: the port is taken)."""


def ellipse_points(mean: np.ndarray, cov: np.ndarray, sigma: float = ELLIPSE_SIGMA, n: int = ELLIPSE_POINTS) -> np.ndarray:
    """``n`` points (n, 2) on the ``sigma`` ellipse of a 2-D Gaussian: ``(p - mean)^T cov^-1 (p - mean) = sigma^2``."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    half_axes = sigma * np.sqrt(np.maximum(vals, 0.0))
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    circle = np.stack([np.cos(phi), np.sin(phi)])  # (2, n)
    return mean + (vecs @ (half_axes[:, None] * circle)).T


def _color(name: str, alpha: float = 1.0) -> Any:
    from foxglove.messages import Color

    r, g, b = PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]
    return Color(r=r, g=g, b=b, a=alpha)


def _timestamp(t: float) -> Any:
    from foxglove.messages import Timestamp

    ns = to_ns(t)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _fg_pose(x: float, y: float, z: float = 0.0, qz: float = 0.0, qw: float = 1.0) -> Any:
    from foxglove.messages import Pose as FgPose, Quaternion, Vector3

    return FgPose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=qz, w=qw))


def robot_entity(pose: Pose) -> Any:
    """``robot/<robot>``: a cube for the body, an arrow along the heading and the name, placed as ``/tf`` places it."""
    from foxglove.messages import ArrowPrimitive, CubePrimitive, SceneEntity, TextPrimitive, Vector3

    tr = frame_transform(pose.robot, pose.t, pose.x, pose.y, pose.theta)["transforms"][0]
    at = _fg_pose(tr["translation"]["x"], tr["translation"]["y"], 0.0, tr["rotation"]["z"], tr["rotation"]["w"])
    return SceneEntity(
        timestamp=_timestamp(pose.t),
        frame_id=ARENA_FRAME,
        id=f"robot/{pose.robot}",
        cubes=[CubePrimitive(pose=at, size=Vector3(x=0.1, y=0.1, z=0.05), color=_color(pose.robot, 0.8))],
        arrows=[ArrowPrimitive(pose=at, shaft_length=0.12, shaft_diameter=0.02, head_length=0.05, head_diameter=0.05, color=_color(pose.robot))],
        texts=[TextPrimitive(pose=_fg_pose(pose.x, pose.y, 0.15), billboard=True, font_size=14.0, scale_invariant=True, color=_color(pose.robot), text=pose.robot)],
    )


def belief_entity(belief: Belief, pose: Pose) -> Any:
    """``belief/<observer>``: one closed line (the 2-sigma ellipse) and a dot (the mean) per neighbour, in the arena frame."""
    from foxglove.messages import LinePrimitive, LinePrimitiveLineType, Point3, SceneEntity, SpherePrimitive, Vector3

    lines, dots = [], []
    for nb in belief.neighbors:
        mean, cov = belief_in_arena(pose, nb)
        pts = ellipse_points(mean, cov)
        lines.append(
            LinePrimitive(
                type=LinePrimitiveLineType.LineLoop,
                pose=_fg_pose(0.0, 0.0),
                thickness=2.0,
                scale_invariant=True,
                points=[Point3(x=float(px), y=float(py), z=0.0) for px, py in pts],
                color=_color(belief.robot),
            )
        )
        dots.append(SpherePrimitive(pose=_fg_pose(float(mean[0]), float(mean[1])), size=Vector3(x=0.04, y=0.04, z=0.04), color=_color(belief.robot, 0.8)))
    return SceneEntity(timestamp=_timestamp(belief.t), frame_id=ARENA_FRAME, id=f"belief/{belief.robot}", lines=lines, spheres=dots)


class FoxgloveBridge:
    """A foxglove-sdk WebSocket server showing swarm ``swarm`` as heard on ``session`` (see the module).

    ``start()`` (or ``with``) binds ``host:port`` (port 0: a free one; ``port`` then tells which) and
    declares the subscriber; ``stop()`` (idempotent) undeclares it, finishes what is queued and stops the
    server (at most :data:`STOP_TIMEOUT` waiting for it; the SDK closes the listening socket a few
    milliseconds after). Stop it before closing the session. ``start`` raises :class:`BridgeStartError` when the
    server cannot bind, before declaring anything on the bus.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str = "demo",
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        scene_period: float = 0.1,
        name: str | None = None,
    ) -> None:
        self.session = session
        self.keys = Keys(swarm)
        self.host = host
        self.port = port
        self.scene_period = scene_period
        self.name = name or f"swarm {swarm}"
        self.rejections = Rejections()
        self.counts: Counter[str] = Counter()  # messages shown, by kind; "scene": SceneUpdates sent; "overflow"
        self.poses: dict[str, Pose] = {}
        self.beliefs: dict[str, Belief] = {}
        self._q: queue.Queue[tuple[str, bytes, int]] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._sub: Any = None
        self._channels: dict[str, Any] = {}
        self._dirty = False

    @property
    def url(self) -> str:
        """The address to open in Foxglove ("Open connection" -> "Foxglove WebSocket")."""
        return f"ws://{self.host}:{self.port}"

    def __enter__(self) -> FoxgloveBridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> FoxgloveBridge:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self._stop.clear()
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.port, context=self._ctx)
        except RuntimeError as exc:
            raise BridgeStartError(f"cannot serve Foxglove on {self.host}:{self.port}: {exc}") from exc
        self.port = int(self._server.port)
        tf_schema = foxglove.Schema(name=FOXGLOVE_TF, encoding="jsonschema", data=json.dumps(FOXGLOVE_FRAME_TRANSFORMS_SCHEMA).encode())
        self._tf = foxglove.Channel(TF_TOPIC, schema=tf_schema, message_encoding="json", context=self._ctx)
        self._scene = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()
        try:
            self._sub = self.session.declare_subscriber(self.keys.all(), self._on_sample)
        except BaseException:
            self.stop()
            raise
        log.info("Foxglove WebSocket server for swarm %s on %s", self.keys.swarm, self.url)
        return self

    def stop(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception as exc:  # a session already closed: nothing more arrives anyway
                log.debug("undeclare: %s", exc)
            self._sub = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._server is not None:
            for ch in [self._tf, self._scene, *self._channels.values()]:
                ch.close()
            stopper = threading.Thread(target=self._server.stop, name="foxglove-stop", daemon=True)
            stopper.start()
            stopper.join(STOP_TIMEOUT)
            if stopper.is_alive():  # it ends when that connection does; the process can exit meanwhile
                log.warning("Foxglove server on %s: a connection that never finished its handshake holds its stop; not waiting", self.url)
            self._server = None
            self._channels = {}

    # ------------------------------------------------------------------ the bridge's thread

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # a Zenoh callback: queue and return
        if self._q.qsize() >= QUEUE_LIMIT:
            self.counts["overflow"] += 1
            return
        self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _run(self) -> None:
        last_scene = -math.inf
        while True:
            stopping = self._stop.is_set()
            wait = max(0.0, min(0.05, last_scene + self.scene_period - time.monotonic())) if self._dirty else 0.05
            try:
                item = self._q.get(timeout=wait) if not stopping else self._q.get_nowait()
            except queue.Empty:
                item = None
            if item is not None:
                try:
                    self._handle(*item)
                except Exception:  # one bad message must not end the view
                    log.exception("foxglove bridge: %s", item[0])
            now = time.monotonic()
            if self._dirty and (now - last_scene >= self.scene_period or (stopping and item is None)):
                self._publish_scene()
                last_scene = now
            if stopping and item is None:
                return

    def _handle(self, key: str, payload: bytes, log_time: int) -> None:
        data = decode_data(self.keys, key, payload, self.rejections)
        if data is None:
            return
        kind, msg = data
        self._raw_channel(key, kind).log(_json.encode(msg), log_time=log_time)
        self.counts[kind] += 1
        if kind == "pose":
            self._tf.log(_json.encode(frame_transform(msg.robot, msg.t, msg.x, msg.y, msg.theta)), log_time=log_time)
            self.poses[msg.robot] = msg
            self._dirty = True
        elif kind == "belief":
            self.beliefs[msg.robot] = msg
            self._dirty = True

    def _raw_channel(self, key: str, kind: str) -> Any:
        ch = self._channels.get(key)
        if ch is None:
            import foxglove

            schema = foxglove.Schema(name=schema_name(kind), encoding="jsonschema", data=_schema_bytes(kind))
            ch = self._channels[key] = foxglove.Channel(key, schema=schema, message_encoding="json", context=self._ctx)
        return ch

    def _scene_update(self) -> Any:
        """The whole scene as it stands: every robot's latest pose, every belief whose observer's pose is known.
        The bridge's thread only (it alone changes ``poses`` and ``beliefs``)."""
        from foxglove.messages import SceneUpdate

        entities = [robot_entity(p) for _, p in sorted(self.poses.items())]
        entities += [belief_entity(b, self.poses[r]) for r, b in sorted(self.beliefs.items()) if r in self.poses]
        return SceneUpdate(entities=entities)

    def _publish_scene(self) -> None:
        self._dirty = False
        self._scene.log(self._scene_update())
        self.counts["scene"] += 1


_SCHEMAS: dict[str, bytes] = {}


def _schema_bytes(kind: str) -> bytes:
    if kind not in _SCHEMAS:
        _SCHEMAS[kind] = schema_bytes(kind)
    return _SCHEMAS[kind]
