"""Foxglove's message schemas the recorder writes beside the swarm's own, so Foxglove shows the swarm with no plugin.

``/tf``: ``foxglove.FrameTransforms``, one transform per pose, frame ``arena`` -> the robot.
"""

from __future__ import annotations

import math

from services.record.mcap_io import to_ns

TF_TOPIC = "/tf"
FOXGLOVE_TF = "foxglove.FrameTransforms"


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
