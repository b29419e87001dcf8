"""Wire compatibility of the optional ``tick`` field on Odometry and RangeBearing."""

from __future__ import annotations

import msgspec
import pytest

from schemas.codec import CODECS, Rejections, encode, json_schemas
from schemas.messages import Odometry, RangeBearing, Reading

OLD = {
    "odom": {"robot": "r0", "t": 1.25, "seq": 7, "u": 0.1, "omega": -0.2, "x": 0.5, "y": -0.5, "theta": 0.3},
    "obs": {"robot": "r0", "t": 1.25, "seq": 8, "readings": [{"neighbor": "r1", "t": 1.2, "range": 0.9, "bearing": -1.0}]},
}
KEY = "swarm/demo/r0/"


@pytest.mark.parametrize("kind", sorted(OLD))
def test_payload_without_tick_from_an_older_publisher_decodes_with_tick_none(kind: str) -> None:
    r = Rejections(interval=3600)
    payload = msgspec.msgpack.encode(OLD[kind])
    assert "tick" not in msgspec.msgpack.decode(payload)
    msg = CODECS[kind].decode(payload, KEY + kind, r, robot="r0")
    assert msg is not None
    assert msg.tick is None
    assert msg.t == 1.25 and msg.seq == OLD[kind]["seq"]
    assert r.total == 0


def test_old_payload_fields_are_all_kept() -> None:
    r = Rejections()
    o = CODECS["odom"].decode(msgspec.msgpack.encode(OLD["odom"]), KEY + "odom", r, robot="r0")
    assert o == Odometry(**OLD["odom"])
    b = CODECS["obs"].decode(msgspec.msgpack.encode(OLD["obs"]), KEY + "obs", r, robot="r0")
    assert b.readings == [Reading(neighbor="r1", t=1.2, range=0.9, bearing=-1.0)]


@pytest.mark.parametrize("kind", sorted(OLD))
@pytest.mark.parametrize("tick", [0, 1, 123456789])
def test_tick_round_trips(kind: str, tick: int) -> None:
    r = Rejections()
    typ = {"odom": Odometry, "obs": RangeBearing}[kind]
    fields = dict(OLD[kind], tick=tick)
    if kind == "obs":
        fields["readings"] = [Reading(**rd) for rd in fields["readings"]]
    msg = typ(**fields)
    payload = encode(msg)
    assert msgspec.msgpack.decode(payload)["tick"] == tick  # a named field on the wire
    back = CODECS[kind].decode(payload, KEY + kind, r, robot="r0")
    assert back == msg
    assert back.tick == tick
    assert r.total == 0


@pytest.mark.parametrize("kind", sorted(OLD))
def test_explicit_null_tick_decodes_as_none(kind: str) -> None:
    r = Rejections()
    msg = CODECS[kind].decode(msgspec.msgpack.encode(dict(OLD[kind], tick=None)), KEY + kind, r, robot="r0")
    assert msg is not None and msg.tick is None
    assert r.total == 0


@pytest.mark.parametrize("kind", sorted(OLD))
@pytest.mark.parametrize("bad", [-1, -(2**40), 1.5, 2.0, "3", [3], True])
def test_negative_or_non_integer_tick_is_rejected_and_counted(kind: str, bad: object) -> None:
    r = Rejections(interval=3600)
    payload = msgspec.msgpack.encode(dict(OLD[kind], tick=bad))
    assert CODECS[kind].decode(payload, KEY + kind, r, robot="r0") is None
    assert r.by_reason() == {"invalid": 1}
    assert r.counts[(KEY + kind, "invalid")] == 1


@pytest.mark.parametrize("kind", ["odom", "obs"])
def test_json_schema_lists_tick_as_optional(kind: str) -> None:
    schema = json_schemas()[kind]
    assert schema["type"] == "object"
    props = schema["properties"]
    assert "tick" in props
    assert "tick" not in schema.get("required", [])
    for name in ("robot", "t", "seq"):
        assert name in schema["required"]
    # an integer >= 0, or null
    tick = props["tick"]
    options = tick.get("anyOf", [tick])
    types = {o.get("type") for o in options}
    assert types == {"integer", "null"}
    (integer,) = [o for o in options if o.get("type") == "integer"]
    assert integer.get("minimum") == 0
    assert tick.get("default", None) is None
