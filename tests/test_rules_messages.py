"""Every float on the wire must be finite: NaN, +inf and -inf in any float field of any message type are refused
by the codec (counted as ``invalid``, the message dropped), never handed to a service.

The cases are generated from the message Structs themselves (``msgspec.inspect``), nested Structs and optional
floats included, so a field added later is covered without touching this file; a field of a kind of type the
generator does not know fails the test instead of being skipped. (End to end, a NaN twist sent to a running
simulator: tests/test_rules_sim.py.)
"""

from __future__ import annotations

import logging
import math
from typing import Any

import msgspec
import msgspec.inspect as mi
import pytest

from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from schemas.messages import MESSAGE_TYPES

BAD = {"nan": math.nan, "+inf": math.inf, "-inf": -math.inf}
KEYS = Keys("demo")
Path = tuple[str | int, ...]  # a field's place in the message: names, and 0 for a list's first item


def valid_value(t: mi.Type) -> Any:
    """A value of type ``t`` that every check of schemas.messages accepts: 0.5 for a float (a positive range, a
    positive dt, an angle), 1 for an int, a robot name for a string, one item for a list."""
    if isinstance(t, mi.Metadata):
        return valid_value(t.type)
    if isinstance(t, mi.StructType):
        return {f.encode_name: valid_value(f.type) for f in t.fields}
    if isinstance(t, mi.FloatType):
        return 0.5
    if isinstance(t, mi.IntType):
        return 1
    if isinstance(t, mi.BoolType):
        return False
    if isinstance(t, mi.StrType):
        return "r0"  # the robot pattern's alphabet, and as good as any for free text
    if isinstance(t, mi.LiteralType):
        return t.values[0]
    if isinstance(t, mi.ListType):
        return [valid_value(t.item_type)]
    if isinstance(t, mi.UnionType):
        return valid_value(next(u for u in t.types if not isinstance(u, mi.NoneType)))
    pytest.fail(f"the case generator does not know field type {t!r}: extend valid_value and float_paths")


def float_paths(t: mi.Type, at: Path = ()) -> list[Path]:
    """Where the floats of type ``t`` are, in the message :func:`valid_value` builds."""
    if isinstance(t, mi.Metadata):
        return float_paths(t.type, at)
    if isinstance(t, mi.FloatType):
        return [at]
    if isinstance(t, mi.StructType):
        return [p for f in t.fields for p in float_paths(f.type, (*at, f.encode_name))]
    if isinstance(t, mi.ListType):
        return float_paths(t.item_type, (*at, 0))
    if isinstance(t, mi.UnionType):
        return [p for u in t.types for p in float_paths(u, at)]
    return []


def with_value(msg: dict[str, Any], path: Path, value: float) -> dict[str, Any]:
    out = msgspec.convert(msg, dict[str, Any])  # a deep copy of plain builtins
    node: Any = out
    for step in path[:-1]:
        node = node[step]
    node[path[-1]] = value
    return out


def key_of(kind: str) -> str:
    return KEYS.clock() if kind == "clock" else KEYS.robot("r0", kind)


CASES = [(kind, path) for kind, typ in MESSAGE_TYPES.items() for path in float_paths(mi.type_info(typ))]


def label(path: Path) -> str:
    return ".".join(f"[{p}]" if isinstance(p, int) else p for p in path).replace(".[", "[")


def test_the_generated_cases_cover_every_message_type_and_the_fields_named_in_the_rule() -> None:
    """The generator finds the floats: at least one per message type, among them the ones only ``t`` and ``x``
    were tried for before (Twist.u, Twist.omega, Pose.theta), and the nested ones."""
    found = {(kind, label(path)) for kind, path in CASES}
    assert {kind for kind, _ in found} == set(MESSAGE_TYPES)
    for case in [("cmd_vel", "u"), ("cmd_vel", "omega"), ("pose", "theta"), ("odom", "theta"), ("obs", "readings[0].range"),
                 ("obs", "readings[0].bearing"), ("belief", "neighbors[0].ess"), ("clock", "dt")]:  # fmt: skip
        assert case in found, f"{case} is not among the generated cases {sorted(found)}"


@pytest.mark.parametrize("kind", MESSAGE_TYPES)
def test_the_valid_base_message_of_every_type_decodes(kind: str) -> None:
    """The control: the message every bad case starts from is accepted, so a refusal below is the bad float's."""
    rej = Rejections()
    msg = valid_value(mi.type_info(MESSAGE_TYPES[kind]))
    decoded = CODECS[kind].decode(msgspec.msgpack.encode(msg), key_of(kind), rej)
    assert decoded is not None and rej.total == 0, f"{kind}: the base message {msg} was refused: {rej.by_reason()}"
    assert msgspec.to_builtins(decoded) == msg


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize(("kind", "path"), CASES, ids=[f"{k}.{label(p)}" for k, p in CASES])
def test_a_non_finite_float_in_any_field_is_refused_and_counted(kind: str, path: Path, bad: str) -> None:
    base = valid_value(mi.type_info(MESSAGE_TYPES[kind]))
    payload = msgspec.msgpack.encode(with_value(base, path, BAD[bad]))
    key = key_of(kind)
    logger = logging.getLogger(f"test.rules.{kind}")
    lines = _Lines()
    logger.addHandler(lines)
    try:
        rej = Rejections(interval=0.0, logger=logger)
        decoded = CODECS[kind].decode(payload, key, rej)
    finally:
        logger.removeHandler(lines)
    assert decoded is None, f"{kind} with {label(path)} = {bad} was accepted: {decoded!r}"
    assert dict(rej.counts) == {(key, "invalid"): 1}, f"{kind} with {label(path)} = {bad}: rejections {dict(rej.counts)}"
    # the refusal says which field (the reason logged once per key)
    assert len(lines.lines) == 1 and f"`{path[-1]}`" in lines.lines[0], lines.lines
