"""The live Foxglove bridge (``swarm view --foxglove``) on real sockets: a Zenoh router and two client sessions
on loopback, the bridge's foxglove-sdk server on a free port, and a client speaking the Foxglove WebSocket
protocol (subprotocol ``foxglove.sdk.v1``, the ``foxglove.websocket.v1`` protocol renamed) with the ``websockets`` package: the advertised channels and schemas,
``/tf`` poses equal to the bus's, the scene's robots and belief ellipses, and everything stopped at the end."""

from __future__ import annotations

import base64
import json
import math
import socket
import struct
import time
from collections.abc import Iterator
from contextlib import ExitStack
from typing import Any

import numpy as np
import pytest
import websockets.sync.client as websockets_sync
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from schemas.codec import CODECS, json_schemas
from schemas.messages import Belief, NeighborBelief, Pose
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.record.foxglove import FOXGLOVE_FRAME_TRANSFORMS_SCHEMA
from services.view.foxglove_live import BridgeStartError, FoxgloveBridge
from waiting import wait_until_matched

SWARM = "foxlive"
ROBOTS = ("r0", "r1", "r2")
# foxglove-sdk servers speak the Foxglove WebSocket protocol (the ops and frames of foxglove.websocket.v1) under
# the subprotocol name "foxglove.sdk.v1", and refuse a handshake that offers only "foxglove.websocket.v1" (HTTP 400)
SUBPROTOCOL = "foxglove.sdk.v1"
TIMEOUT = 20.0


@pytest.fixture
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(the bridge's session, a publisher's session): two clients of an embedded router on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ExitStack() as st:
        st.enter_context(zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))))
        def client() -> zenoh.Session:
            return st.enter_context(zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))))

        yield client(), client()


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol: advertised channels by id, subscriptions, message frames."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        assert ws.subprotocol == SUBPROTOCOL
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[tuple[str, int, bytes]] = []  # (topic, log time, payload)

    def topics(self) -> dict[str, dict]:
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, topic: str) -> None:
        sid = len(self.subs) + 1
        self.subs[sid] = self.topics()[topic]["id"]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": self.subs[sid]}]}))

    def pump(self, until, timeout: float = TIMEOUT, what: str = "", fail: bool = True) -> bool:  # type: ignore[no-untyped-def]
        """Read frames until ``until()`` holds (False after ``timeout`` when not ``fail``)."""
        deadline = time.monotonic() + timeout
        while not until():
            remaining = deadline - time.monotonic()
            if remaining <= 0 and not fail:
                return False
            assert remaining > 0, f"timed out waiting for {what}; channels {sorted(self.topics())}, {len(self.messages)} messages"
            try:
                frame = self.ws.recv(timeout=min(remaining, 0.5))
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    self.channels.update({c["id"]: c for c in msg["channels"]})
                elif msg["op"] == "unadvertise":
                    for cid in msg["channelIds"]:
                        self.channels.pop(cid, None)
            else:
                assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]:#x}"
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                topic = self.channels[self.subs[sid]]["topic"]
                self.messages.append((topic, log_time, bytes(frame[13:])))
        return True

    def until_delivered(self, topic: str, publish, what: str) -> None:  # type: ignore[no-untyped-def]
        """``publish()`` again and again until a message arrives on ``topic``: the protocol does not acknowledge
        a subscription, so this is how a client knows the server has taken it."""
        deadline = time.monotonic() + TIMEOUT
        while not self.pump(lambda: bool(self.on(topic)), timeout=0.2, fail=False):
            assert time.monotonic() < deadline, f"nothing delivered on {topic} for {what}"
            publish()

    def on(self, topic: str) -> list[bytes]:
        return [p for t, _, p in self.messages if t == topic]


def protobuf_class(channel: dict) -> type:
    """The message class of a protobuf channel, built from the FileDescriptorSet the server advertises."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # dependencies first, whatever order the set lists them in
        done = [f for f in pending if all(d in {x.name for x in fds.file if x not in pending} for d in f.dependency)]
        assert done, "unresolvable descriptor dependencies"
        for f in done:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def yaw(q: dict) -> float:
    return 2.0 * math.atan2(q["z"], q["w"])


def wrapped(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def arena_belief(pose: Pose, nb: NeighborBelief) -> tuple[np.ndarray, np.ndarray]:
    """Written out here, not taken from the bridge: observer frame (x forward, y left) -> arena."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    rot = np.array([[c, -s], [s, c]])
    mean = np.array([pose.x, pose.y]) + rot @ np.array([nb.x, nb.y])
    return mean, rot @ np.array([[nb.cov_xx, nb.cov_xy], [nb.cov_xy, nb.cov_yy]]) @ rot.T


def test_foxglove_client_sees_the_live_swarm(bus) -> None:  # type: ignore[no-untyped-def]
    bridge_s, pub_s = bus
    rng = np.random.default_rng(7)
    with FoxgloveBridge(bridge_s, SWARM, port=0, scene_period=0.05) as bridge:
        assert bridge.host == "127.0.0.1" and bridge.port > 0 and bridge.url == f"ws://127.0.0.1:{bridge.port}"
        with websockets_sync.connect(bridge.url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:
            fc = FoxgloveClient(ws)
            fc.pump(lambda: {"/tf", "/scene"} <= set(fc.topics()), what="/tf and /scene advertised")
            assert fc.server_info is not None
            tf_ch, scene_ch = fc.topics()["/tf"], fc.topics()["/scene"]
            assert (tf_ch["encoding"], tf_ch["schemaName"], tf_ch["schemaEncoding"]) == ("json", "foxglove.FrameTransforms", "jsonschema")
            assert json.loads(tf_ch["schema"]) == FOXGLOVE_FRAME_TRANSFORMS_SCHEMA  # the recorder's schema
            assert scene_ch["schemaName"] == "foxglove.SceneUpdate"
            SceneUpdate = protobuf_class(scene_ch)
            fc.subscribe("/tf")
            fc.subscribe("/scene")

            pubs = {r: pub_s.declare_publisher(f"swarm/{SWARM}/{r}/pose", congestion_control=zenoh.CongestionControl.BLOCK) for r in ROBOTS}
            belief_pub = pub_s.declare_publisher(f"swarm/{SWARM}/r0/belief", congestion_control=zenoh.CongestionControl.BLOCK)
            for p in [*pubs.values(), belief_pub]:
                wait_until_matched(p)
            warm = iter(range(10**6))  # warm-up poses, t < 1, until the server has taken the subscriptions
            fc.until_delivered("/tf", lambda: pubs["r0"].put(CODECS["pose"].encode(Pose(robot="r0", t=next(warm) * 1e-3, seq=0, x=0.0, y=0.0, theta=0.0))), "the warm-up poses")
            fc.messages.clear()
            pubs["r0"].put(b"\xc1 not msgpack")  # counted, never shown
            sent: list[Pose] = []
            for k in range(5):
                for r in ROBOTS:
                    x, y = rng.uniform(-3, 3, 2)
                    pose = Pose(robot=r, t=10.0 + k * 0.1 + 0.01 * ROBOTS.index(r), seq=k, x=float(x), y=float(y), theta=float(rng.uniform(-math.pi, math.pi)))
                    pubs[r].put(CODECS["pose"].encode(pose))
                    sent.append(pose)
            last = {p.robot: p for p in sent}
            nbs = [NeighborBelief(neighbor="r1", x=0.8, y=-0.3, cov_xx=0.05, cov_xy=0.02, cov_yy=0.11, ess=80.0),
                   NeighborBelief(neighbor="r2", x=-1.2, y=0.6, cov_xx=0.3, cov_xy=-0.05, cov_yy=0.02, ess=40.0)]  # fmt: skip
            belief = Belief(robot="r0", t=10.45, seq=0, neighbors=nbs, controller="bayesian")
            belief_pub.put(CODECS["belief"].encode(belief))

            # /tf: one FrameTransforms per pose on the bus, the same pose
            def tfs_sent() -> list[list[dict]]:  # not the warm-up's, still on their way when the list was cleared
                return [tf for tf in (json.loads(p)["transforms"] for p in fc.on("/tf")) if tf[0]["timestamp"]["sec"] >= 10]

            fc.pump(lambda: len(tfs_sent()) >= len(sent), what="a /tf message per pose")
            tfs = tfs_sent()
            assert len(tfs) == len(sent) and all(len(t) == 1 for t in tfs)
            by_pose = {(t[0]["child_frame_id"], t[0]["timestamp"]["sec"] * 10**9 + t[0]["timestamp"]["nsec"]): t[0] for t in tfs}
            for pose in sent:
                tr = by_pose[(pose.robot, round(pose.t * 1e9))]
                assert (tr["parent_frame_id"], tr["child_frame_id"]) == ("arena", pose.robot)
                assert tr["timestamp"]["sec"] + tr["timestamp"]["nsec"] * 1e-9 == pytest.approx(pose.t, abs=1e-6)
                assert tr["translation"]["x"] == pytest.approx(pose.x, abs=1e-6)
                assert tr["translation"]["y"] == pytest.approx(pose.y, abs=1e-6)
                assert tr["translation"]["z"] == 0.0
                assert wrapped(yaw(tr["rotation"]) - pose.theta) == pytest.approx(0.0, abs=1e-6)

            # /scene: one entity per robot at its latest pose, and r0's belief as ellipses in the arena frame
            def final_scene() -> Any:
                for payload in reversed(fc.on("/scene")):
                    su = SceneUpdate.FromString(payload)
                    ents = {e.id: e for e in su.entities}
                    if "belief/r0" in ents and all(ents[f"robot/{r}"].arrows[0].pose.position.x == last[r].x for r in ROBOTS if f"robot/{r}" in ents):
                        return ents if len(ents) == len(ROBOTS) + 1 else None
                return None

            fc.pump(lambda: final_scene() is not None, what="a SceneUpdate with every robot and the belief")
            ents = final_scene()
            assert set(ents) == {"robot/r0", "robot/r1", "robot/r2", "belief/r0"}
            for r in ROBOTS:
                e = ents[f"robot/{r}"]
                assert e.frame_id == "arena" and len(e.arrows) == 1 and len(e.cubes) == 1
                pos, q = e.arrows[0].pose.position, e.arrows[0].pose.orientation
                assert (pos.x, pos.y) == pytest.approx((last[r].x, last[r].y), abs=1e-6)
                assert wrapped(2 * math.atan2(q.z, q.w) - last[r].theta) == pytest.approx(0.0, abs=1e-6)
            b = ents["belief/r0"]
            assert b.frame_id == "arena" and len(b.lines) == len(nbs)
            for line, nb in zip(b.lines, nbs):
                mean, cov = arena_belief(last["r0"], nb)
                pts = np.array([[p.x, p.y] for p in line.points])
                d = pts - mean
                assert len(pts) >= 16
                np.testing.assert_allclose(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d), 4.0, atol=1e-6)  # 2 sigma
                np.testing.assert_allclose(pts.mean(axis=0), mean, atol=1e-6)  # evenly spaced: centred on the mean

            # the raw channels, advertised as they appear, with the schemas of `swarm schema`
            topics = fc.topics()
            schemas = json_schemas()
            for key, kind in [*((f"swarm/{SWARM}/{r}/pose", "pose") for r in ROBOTS), (f"swarm/{SWARM}/r0/belief", "belief")]:
                ch = topics[key]
                assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", f"swarm.{schemas[kind]['title']}")
                assert json.loads(ch["schema"]) == schemas[kind]
            fc.subscribe(f"swarm/{SWARM}/r1/pose")
            r1 = Pose(robot="r1", t=11.0, seq=5, x=0.25, y=-0.5, theta=1.0)
            fc.until_delivered(f"swarm/{SWARM}/r1/pose", lambda: pubs["r1"].put(CODECS["pose"].encode(r1)), "a raw pose")
            assert json.loads(fc.on(f"swarm/{SWARM}/r1/pose")[0]) == json.loads(json.dumps({f: getattr(r1, f) for f in r1.__struct_fields__}))
            assert bridge.rejections.by_reason() == {"malformed": 1}
            for p in [*pubs.values(), belief_pub]:
                p.undeclare()
    # stopped: the bridge's thread is gone and the port closed (the SDK closes it a few ms after stop() returns)
    assert bridge._thread is None and bridge._server is None
    wait_port_closed(bridge.port)


def wait_port_closed(port: int, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        except OSError:
            return
        assert time.monotonic() < deadline, f"port {port} still accepts connections {timeout:g} s after the bridge stopped"
        time.sleep(0.02)


def test_a_connection_that_never_handshakes_does_not_hold_the_stop(bus) -> None:  # type: ignore[no-untyped-def]
    """foxglove-sdk's server.stop() waits for every pending handshake: the bridge's stop is bounded."""
    from services.view import foxglove_live

    bridge_s, _ = bus
    bridge = FoxgloveBridge(bridge_s, SWARM, port=0).start()
    with socket.create_connection(("127.0.0.1", bridge.port)):  # TCP only: no HTTP upgrade ever sent
        time.sleep(0.2)
        t0 = time.monotonic()
        bridge.stop()
        assert time.monotonic() - t0 < foxglove_live.STOP_TIMEOUT + 1.0
    wait_port_closed(bridge.port)


def test_a_taken_port_is_refused_before_touching_the_bus(bus) -> None:  # type: ignore[no-untyped-def]
    bridge_s, _ = bus
    with FoxgloveBridge(bridge_s, SWARM, port=0) as first:
        second = FoxgloveBridge(bridge_s, SWARM, port=first.port)
        with pytest.raises(BridgeStartError, match="cannot serve Foxglove"):
            second.start()
        assert second._sub is None and second._thread is None
        second.stop()  # harmless


def test_swarm_view_foxglove_serves_the_live_swarm(procs) -> None:  # type: ignore[no-untyped-def]
    """The command as a user runs it: `swarm view --foxglove` on a router, a pose on the bus -> /tf in Foxglove."""
    import sys

    from services.config.runtime import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([sys.executable, "-m", "services.cli", "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    view = procs.start([sys.executable, "-m", "services.cli", "view", "--connect", endpoint, "--swarm", "fx", "--http", "127.0.0.1:0",
                        "--foxglove", "--foxglove-port", "0"])  # fmt: skip
    url = view.wait_for_line("Foxglove on ws://", timeout=60).split("Foxglove on ", 1)[1].split()[0]
    view.wait_for_line("http://127.0.0.1:", timeout=30)
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, \
            websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:  # fmt: skip
        client = FoxgloveClient(ws)
        pose = Pose(robot="r7", t=1.5, seq=0, x=0.25, y=-0.5, theta=0.3, source="sim")
        put = lambda: s.put("swarm/fx/r7/pose", CODECS["pose"].encode(pose))  # noqa: E731
        put()
        client.pump(lambda: "/tf" in client.topics(), what="/tf advertised")
        client.subscribe("/tf")
        client.until_delivered("/tf", put, "the pose")
        tf = json.loads(client.on("/tf")[-1])["transforms"][0]
        assert tf["translation"]["x"] == pytest.approx(0.25) and tf["translation"]["y"] == pytest.approx(-0.5)
        assert yaw(tf["rotation"]) == pytest.approx(0.3, abs=1e-9)


def test_a_subscribe_to_unknown_channels_logs_a_count_not_a_flood(procs, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Found by a hostile operator: the Foxglove SDK logs one ERROR line per unknown channel id of a subscribe (9 800
    lines from two messages). Now the repeats collapse (services.config.runtime.RepeatFilter): the first line, then
    one that counts the rest, so nothing is dropped unsaid."""
    import re
    import sys
    import time

    from services.config.runtime import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([sys.executable, "-m", "services.cli", "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    view = procs.start([sys.executable, "-m", "services.cli", "view", "--connect", endpoint, "--swarm", "fx", "--http", "127.0.0.1:0",
                        "--foxglove", "--foxglove-port", "0"])  # fmt: skip
    url = view.wait_for_line("Foxglove on ws://", timeout=60).split("Foxglove on ", 1)[1].split()[0]
    sent = 4900
    with websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None) as ws:
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": 100000 + i} for i in range(sent)]}))
        time.sleep(2.0)  # the server's pace: it answers nothing to a subscribe
    view.send_signal(2)
    assert view.wait(timeout=30) == 0, view.output()
    lines = [ln for ln in view.output().splitlines() if "unknown channel" in ln]
    print("\n" + "\n".join(lines))
    held = sum(int(m.group(1)) for ln in lines if (m := re.search(r"(\d+) more log lines like", ln)))
    assert len(lines) <= 4 and held + sum(1 for ln in lines if "more log lines" not in ln) == sent, lines
