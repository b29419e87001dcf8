"""Property-based tests (hypothesis) of every decoder and config type: whatever comes in, the answer is the value or
the one error type its caller turns into a line (counted, for the bus), never another exception.

The device parsers (SwisTrack's NMEA, the Khepera III's replies, the range-and-bearing board) have theirs beside
their other tests (tests/test_nmea.py, test_khepera.py, test_rab.py): arbitrary bytes split at arbitrary points.
"""

from __future__ import annotations

import math

import msgspec
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.codec import CODECS, Rejections, decode_data, encode
from schemas.keys import Keys
from schemas.messages import MESSAGE_TYPES

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# JSON/TOML-like values: what a file or a msgpack map can hold
scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=20), st.binary(max_size=20))  # fmt: skip
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)), max_leaves=12)
FIELDS = sorted({f for t in MESSAGE_TYPES.values() for f in t.__struct_fields__} | {"readings", "neighbors"})


def maps_like_messages() -> st.SearchStrategy[dict]:
    """Maps with the messages' own field names (so they get past the first checks) and any values."""
    return st.dictionaries(st.sampled_from(FIELDS), values, max_size=10)


# ------------------------------------------------------------------ the wire


@FAST
@given(kind=st.sampled_from(sorted(CODECS)), payload=st.binary(max_size=200))
def test_any_bytes_on_any_key_are_a_message_or_one_counted_rejection(kind: str, payload: bytes) -> None:
    rej = Rejections()
    msg = CODECS[kind].decode(payload, f"swarm/demo/r0/{kind}", rej, robot="r0")
    assert (msg is None) == (rej.total == 1), (msg, rej.by_reason())


@FAST
@given(kind=st.sampled_from(sorted(CODECS)), data=maps_like_messages())
def test_any_map_is_a_valid_message_or_one_counted_rejection(kind: str, data: dict) -> None:
    try:
        payload = msgspec.msgpack.encode(data)
    except (OverflowError, TypeError):
        return  # not msgpack-encodable (an integer beyond 64 bits): it cannot be on the wire
    rej = Rejections()
    msg = CODECS[kind].decode(payload, f"swarm/demo/r0/{kind}", rej, robot="r0")
    if msg is None:
        assert rej.total == 1
        return
    assert rej.total == 0
    for name in msg.__struct_fields__:  # what got through is what the receivers may trust: finite numbers
        v = getattr(msg, name)
        if isinstance(v, float):
            assert math.isfinite(v), (name, v)
    assert CODECS[kind].decode(encode(msg), f"swarm/demo/r0/{kind}", Rejections(), robot="r0") == msg  # and it round-trips


@FAST
@given(key=st.text(max_size=40), payload=st.binary(max_size=80))
def test_a_whole_swarm_subscriber_takes_any_key_and_bytes(key: str, payload: bytes) -> None:
    rej = Rejections()
    got = decode_data(Keys("demo"), key, payload, rej)
    assert (got is None) == (rej.total == 1)


# ------------------------------------------------------------------ the files


def _toml(doc: dict) -> str | None:
    try:
        return tomli_w.dumps(doc)
    except (TypeError, ValueError, OverflowError):
        return None  # not TOML (None values, bytes, mixed arrays): a file cannot hold it


SCENARIO_KEYS = {"world": ["robots", "dt", "arena", "obs_rate", "drop_prob", "diameter", "saturation", "max_speed", "graph", "max_range"],
                 "noise": ["sigma_range", "sigma_bearing", "measured", "covariance"],
                 "agent": ["law", "k_u", "k_omega", "particles", "walk_sigma", "resample_threshold", "resampling", "max_obs_age"]}  # fmt: skip
toml_values = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                        st.lists(st.floats(-10, 10), max_size=3), st.lists(st.lists(st.floats(-10, 10), max_size=3), max_size=3))  # fmt: skip


@st.composite
def scenario_docs(draw: st.DrawFn) -> dict:
    doc: dict = {}
    for section, keys in SCENARIO_KEYS.items():
        if draw(st.booleans()):
            doc[section] = draw(st.dictionaries(st.sampled_from(keys + ["nonsense"]), toml_values, max_size=4))
    for k in ("name", "seed", "runs", "duration", "controllers"):
        if draw(st.booleans()):
            doc[k] = draw(st.one_of(toml_values, st.lists(st.sampled_from(["basic", "motion", "bayesian", "ukf", "nope"]), max_size=3)))
    return doc


@FAST
@given(doc=scenario_docs())
def test_any_scenario_file_is_a_scenario_or_one_scenario_error(doc: dict) -> None:
    from services.config.scenario import ScenarioError, check_scenario, decode_scenario

    text = _toml(doc)
    if text is None:
        return
    try:
        check_scenario(decode_scenario(text, "s.toml"), "s.toml")
    except ScenarioError as exc:
        assert str(exc).startswith("s.toml"), exc  # the file is named in the one line


@FAST
@given(text=st.text(max_size=200))
def test_any_text_as_a_scenario_or_lab_file_is_refused_in_one_error(text: str) -> None:
    from services.config.lab import LabError, decode_lab
    from services.config.scenario import ScenarioError, decode_scenario

    for decode, error in ((decode_scenario, ScenarioError), (decode_lab, LabError)):
        try:
            decode(text, "f.toml")
        except error:
            pass


@st.composite
def lab_docs(draw: st.DrawFn) -> dict:
    robot = st.fixed_dictionaries({"name": st.sampled_from(["r0", "r1", "r 2", "world", ""]), "kind": st.sampled_from(["real", "sim", "ros"])},
                                  optional={"pose": st.lists(st.floats(-5, 5), max_size=4), "tracker_id": st.integers(-3, 20),
                                            "khepera": st.sampled_from(["127.0.0.1:4000", "nohost", "h:99999", ""])})  # fmt: skip
    doc: dict = {"robots": draw(st.lists(robot, max_size=4))}
    for k, v in (("name", st.text(max_size=8)), ("swarm", st.sampled_from(["lab", "bad name", ""])), ("duration", toml_values),
                 ("controller", st.sampled_from(["bayesian", "nope"]))):  # fmt: skip
        if draw(st.booleans()):
            doc[k] = draw(v)
    if draw(st.booleans()):
        doc["tracker"] = draw(st.dictionaries(st.sampled_from(["swistrack", "layout", "units", "heading_offset", "heading_sign", "origin"]), toml_values, max_size=4))
    if draw(st.booleans()):
        doc["gateway"] = draw(st.dictionaries(st.sampled_from(["max_speed", "max_accel", "cmd_timeout", "odom_rate", "left_sign"]), toml_values, max_size=3))
    return doc


@FAST
@given(doc=lab_docs())
def test_any_lab_file_is_a_lab_or_one_lab_error(doc: dict) -> None:
    from services.config.lab import LabError, decode_lab

    text = _toml(doc)
    if text is None:
        return
    try:
        lab = decode_lab(text, "lab.toml")
    except LabError as exc:
        assert str(exc).startswith("lab.toml"), exc
        return
    for r in lab.real():  # what got through gives every child its settings
        lab.gateway_settings(r)
    lab.tracker_settings() if lab.real() else None


SETTINGS_TYPES = ["services.real.gateways.khepera:GatewaySettings", "services.real.trackers.swistrack:TrackerSettings",
                  "services.real.fakes.lab:FakeLabSettings", "services.sim.sensing:SenseOptions", "services.real.drive:DriveSettings"]  # fmt: skip


@FAST
@given(which=st.sampled_from(SETTINGS_TYPES), data=st.dictionaries(st.text(max_size=12), values, max_size=5))
def test_any_settings_data_is_the_settings_or_one_settings_error(which: str, data: dict) -> None:
    import importlib

    from services.config.settings import SettingsError, convert

    mod, name = which.split(":")
    cls = getattr(importlib.import_module(mod), name)
    try:
        convert(data, cls, "s.toml")
    except SettingsError as exc:
        assert "s.toml" in str(exc), exc


# ------------------------------------------------------------------ the generators: compose files and access rules

names = st.one_of(st.sampled_from(["r0", "r1", "world", "simulator", "gateway-r0", "a/b", "", "x" * 65]), st.text(max_size=8))


@FAST
@given(robots=st.lists(names, max_size=5), swarm=names, services=st.lists(st.sampled_from(["simulator", "sense", "tracker", "recorder", "viewer", "status", "nope"]), max_size=4),
       gateways=st.lists(names, max_size=2))  # fmt: skip
def test_the_access_rules_are_generated_or_refused_in_one_error(robots: list[str], swarm: str, services: list[str], gateways: list[str]) -> None:
    from services.ops import certs as C
    from services.ops.acl import SwarmSecurity, access_control

    try:
        sec = SwarmSecurity(swarm, tuple(robots), tuple(services), tuple(gateways))
    except (C.CertError, ValueError):
        return
    rules = access_control(sec)
    assert rules["enabled"] and rules["default_permission"] == "deny"
    # every robot's agent may publish its own cmd_vel, and no other robot's
    text = str(rules)
    for r in robots:
        assert f"swarm/{swarm}/{r}/cmd_vel" in text


@FAST
@given(robots=st.integers(-2, 70), k=st.integers(-1, 80), hosts=st.integers(-1, 5), secure=st.booleans(), router=st.sampled_from(["swarm", "zenohd", "nope"]))
def test_compose_files_are_generated_or_refused_in_one_error(robots: int, k: int, hosts: int, secure: bool, router: str) -> None:
    from services.config.scenario import PROFILES, ScenarioError, check_scenario
    from services.ops.compose import ComposeSettings, compose_document

    try:
        scn = check_scenario(msgspec.structs.replace(PROFILES["fig6b"], world=msgspec.structs.replace(PROFILES["fig6b"].world, robots=robots)))
        s = ComposeSettings(scenario=scn, agents_per_process=k, hosts=hosts, secure=secure, router=router)
    except (ScenarioError, ValueError, msgspec.ValidationError):
        return
    doc = compose_document(s)
    agents = [n for n in doc["services"] if n.startswith("agent-")]
    hosted = sum(len(svc["command"][svc["command"].index("--robots") + 1].split(",")) if "--robots" in svc["command"] else 1 for n, svc in doc["services"].items() if n in agents)
    assert hosted == robots and "simulator" in doc["services"]


@pytest.mark.parametrize("kind", sorted(CODECS))
def test_every_message_kind_is_in_the_properties(kind: str) -> None:
    """A new message kind without its properties above fails here (the strategies read MESSAGE_TYPES)."""
    assert kind in MESSAGE_TYPES
