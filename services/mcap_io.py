"""MCAP files of a run: JSON messages with JSON Schemas, readable by Foxglove and the ``mcap`` CLI with no plugin.

Channels: one per bus key (topic = the key, e.g. ``swarm/demo/r0/pose``; schema = the message's
JSON Schema from :mod:`schemas.codec`, named ``swarm.<Type>``), plus ``/tf`` with Foxglove's
``foxglove.FrameTransforms`` so the robots appear in Foxglove's 3D panel. ``log_time`` is the
receive time (Unix ns), ``publish_time`` the message's own stamp ``t`` (ns), ``sequence`` its ``seq``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.decoder import DecoderFactory
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Schema

from schemas.codec import json_schemas
from schemas.messages import MESSAGE_TYPES

TF_TOPIC = "/tf"
FOXGLOVE_TF = "foxglove.FrameTransforms"
MANIFEST = "run-manifest"
STATS = "recorder-stats"


def _vec(names: str) -> dict:
    return {"type": "object", "properties": {n: {"type": "number"} for n in names}, "required": list(names)}


FOXGLOVE_FRAME_TRANSFORMS_SCHEMA: dict = {
    "title": FOXGLOVE_TF,
    "description": "An array of FrameTransform messages (Foxglove schema)",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "type": "object",
                "properties": {
                    "timestamp": {
                        "type": "object",
                        "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
                        "required": ["sec", "nsec"],
                    },
                    "parent_frame_id": {"type": "string"},
                    "child_frame_id": {"type": "string"},
                    "translation": _vec("xyz"),
                    "rotation": _vec("xyzw"),
                },
                "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
            },
        }
    },
    "required": ["transforms"],
}


def schema_name(kind: str) -> str:
    return f"swarm.{MESSAGE_TYPES[kind].__name__}"


def schema_bytes(kind: str) -> bytes:
    return json.dumps(json_schemas()[kind]).encode()


def to_ns(seconds: float) -> int:
    """Seconds -> non-negative integer nanoseconds (MCAP times are uint64)."""
    return max(0, int(round(seconds * 1e9)))


def frame_transform(robot: str, t: float, x: float, y: float, theta: float, frame: str = "arena") -> dict:
    """A Foxglove FrameTransforms message placing ``robot`` at (x, y) with heading theta in ``frame``."""
    ns = to_ns(t)
    return {
        "transforms": [
            {
                "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "parent_frame_id": frame,
                "child_frame_id": robot,
                "translation": {"x": x, "y": y, "z": 0.0},
                "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)},
            }
        ]
    }


class JsonDecoderFactory(DecoderFactory):
    """The mcap package ships no JSON decoder: ``json`` message encoding -> Python objects."""

    def decoder_for(self, message_encoding: str, schema: Schema | None):
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


@dataclass
class Record:
    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: Any


def read_records(path: str | Path, topics: Iterable[str] | None = None, recover: bool = False) -> Iterator[Record]:
    """Decoded messages of a file. ``recover``: read records in file order, which tolerates a file whose
    summary (or tail) is missing, e.g. after a recorder was killed; only complete chunks are returned."""
    wanted = set(topics) if topics is not None else None
    with open(path, "rb") as f:
        if recover:
            yield from _stream(f, wanted)
            return
        reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=list(wanted) if wanted else None):
            yield Record(channel.topic, schema.name if schema else "", message.log_time, message.publish_time, message.sequence, decoded)


def _stream(f: BinaryIO, wanted: set[str] | None) -> Iterator[Record]:
    reader = NonSeekingReader(f, record_size_limit=None)
    try:
        for schema, channel, message in reader.iter_messages(topics=list(wanted) if wanted else None, log_time_order=False):
            try:
                data = json.loads(message.data)
            except ValueError:
                continue
            yield Record(channel.topic, schema.name if schema else "", message.log_time, message.publish_time, message.sequence, data)
    except Exception:
        # a truncated tail: everything up to the last complete record has been yielded
        return


def read_metadata(path: str | Path, recover: bool = False) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        if recover:
            out = {}
            from mcap.records import Metadata
            from mcap.stream_reader import StreamReader

            try:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Metadata):
                        out[rec.name] = dict(rec.metadata)
            except Exception:
                pass
            return out
        reader = make_reader(f)
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
