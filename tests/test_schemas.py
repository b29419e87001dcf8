import json
import math

import msgspec
import pytest

from schemas.codec import CODECS, Rejections, encode, json_schemas
from schemas.keys import Keys
from schemas.messages import Belief, NeighborBelief, Odometry, Pose, RangeBearing, Reading, Tick, Twist

GOOD = {
    "pose": Pose(robot="r0", t=1.0, seq=0, x=1.0, y=2.0, theta=0.5),
    "obs": RangeBearing(robot="r0", t=1.0, seq=1, readings=[Reading(neighbor="r1", t=1.0, range=0.4, bearing=-3.1)]),
    "odom": Odometry(robot="r0", t=1.0, seq=2, u=0.1, omega=-0.2, x=0.0, y=0.0, theta=math.pi),
    "cmd_vel": Twist(robot="r0", t=1.0, seq=3, u=0.2, omega=1.0, tick=7),
    "belief": Belief(robot="r0", t=1.0, seq=4, neighbors=[NeighborBelief(neighbor="r2", x=1, y=0, cov_xx=0.1, cov_xy=0, cov_yy=0.1, ess=300)]),
    "clock": Tick(t=1.0, seq=5, step=5, dt=0.064),
}


@pytest.mark.parametrize("kind", sorted(GOOD))
def test_round_trip(kind: str) -> None:
    r = Rejections()
    payload = encode(GOOD[kind])
    assert isinstance(msgspec.msgpack.decode(payload), dict)  # named fields: a map, for non-Python clients
    assert CODECS[kind].decode(payload, "k", r, robot=None if kind == "clock" else "r0") == GOOD[kind]
    assert r.total == 0


@pytest.mark.parametrize(
    "kind, fields, reason",
    [
        ("pose", {"robot": "r0", "t": 0.0, "seq": 0, "x": float("inf"), "y": 0.0, "theta": 0.0}, "invalid"),
        ("pose", {"robot": "r0", "t": 0.0, "seq": 0, "x": 0.0, "y": 0.0, "theta": 4.0}, "invalid"),
        ("pose", {"robot": "r/0", "t": 0.0, "seq": 0, "x": 0.0, "y": 0.0, "theta": 0.0}, "invalid"),
        ("obs", {"robot": "r0", "t": 0.0, "seq": -1}, "invalid"),
        ("obs", {"robot": "r0", "t": 0.0, "seq": 0, "readings": [{"neighbor": "r1", "t": 0.0, "range": float("nan"), "bearing": 0.0}]}, "invalid"),
        ("cmd_vel", {"robot": "r0", "t": 0.0, "seq": 0, "u": "fast", "omega": 0.0}, "invalid"),
        ("clock", {"t": 0.0, "seq": 0, "step": 0, "dt": 0.0}, "invalid"),
        ("odom", {"robot": "r9", "t": 0.0, "seq": 0, "u": 0.0, "omega": 0.0, "x": 0.0, "y": 0.0, "theta": 0.0}, "robot-mismatch"),
    ],
)
def test_bad_payloads_are_rejected_and_counted(kind: str, fields: dict, reason: str) -> None:
    r = Rejections(interval=3600)
    assert CODECS[kind].decode(msgspec.msgpack.encode(fields), "swarm/demo/r0/" + kind, r, robot=None if kind == "clock" else "r0") is None
    assert r.by_reason() == {reason: 1}


def test_garbage_never_raises_and_logging_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    import numpy as np

    r = Rejections(interval=3600)
    rng = np.random.default_rng(0)
    for _ in range(500):
        assert CODECS["obs"].decode(rng.bytes(int(rng.integers(0, 64))), "swarm/demo/r0/obs", r, robot="r0") is None
    assert r.total == 500
    assert len([rec for rec in caplog.records if "dropped" in rec.getMessage()]) == 1


def test_unknown_fields_are_tolerated_for_forward_compatibility() -> None:
    payload = msgspec.msgpack.encode({"robot": "r0", "t": 0.0, "seq": 0, "u": 0.1, "omega": 0.0, "covariance": [1, 2]})
    assert CODECS["cmd_vel"].decode(payload, "k", Rejections(), robot="r0") == Twist(robot="r0", t=0.0, seq=0, u=0.1, omega=0.0)


def test_json_schemas_are_self_contained_objects() -> None:
    schemas = json_schemas()
    assert set(schemas) == {"pose", "obs", "odom", "cmd_vel", "belief", "clock"}
    for kind, s in schemas.items():
        assert s["type"] == "object" and "$ref" not in s
        text = json.dumps(s)
        for ref in __import__("re").findall(r'"#/\$defs/([A-Za-z]+)"', text):
            assert ref in s.get("$defs", {}), (kind, ref)
        assert set(s["required"]) >= {"t", "seq"}


def test_keys() -> None:
    k = Keys("lab")
    assert k.obs("r3") == "swarm/lab/r3/obs" and k.clock() == "swarm/lab/clock"
    assert k.alive("r3", "agent") == "swarm/lab/r3/alive/agent"
    assert k.every("pose") == "swarm/lab/*/pose"
    assert k.parse("swarm/lab/r3/cmd_vel") == ("r3", "cmd_vel")
    assert k.parse("swarm/lab/clock") == (None, "clock")
    for bad in ("swarm/other/r3/obs", "swarm/lab/r3/nope", "x"):
        with pytest.raises(ValueError):
            k.parse(bad)
    with pytest.raises(ValueError, match="not a valid name"):
        k.obs("r*")
