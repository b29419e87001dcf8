"""MCAP files of a run: JSON messages with JSON Schemas, readable by Foxglove and the ``mcap`` CLI with no plugin.

Channels: one per bus key (topic = the key, e.g. ``swarm/demo/r0/pose``; schema = the message's
JSON Schema from :mod:`schemas.codec`, named ``swarm.<Type>``), plus ``/tf`` with Foxglove's
``foxglove.FrameTransforms`` (:mod:`services.record.foxglove`) so the robots appear in Foxglove's 3D panel. ``log_time`` is the
receive time (Unix ns), ``publish_time`` the message's own stamp ``t`` (ns), ``sequence`` its ``seq``.
"""

from __future__ import annotations

import io
import json
import logging
import tempfile
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from schemas.codec import json_schemas
from schemas.messages import MESSAGE_TYPES

log = logging.getLogger("swarm.record")
MANIFEST = "run-manifest"
STATS = "recorder-stats"


def schema_name(kind: str) -> str:
    return f"swarm.{MESSAGE_TYPES[kind].__name__}"


def schema_bytes(kind: str) -> bytes:
    return json.dumps(json_schemas()[kind]).encode()


def to_ns(seconds: float) -> int:
    """Seconds -> non-negative integer nanoseconds (MCAP times are uint64)."""
    return max(0, int(round(seconds * 1e9)))


NOT_JSON = object()  # the data of a message whose bytes are not JSON: yielded as such, for its reader to count


def _json(data: bytes) -> Any:
    try:
        return json.loads(data)
    except ValueError:  # UnicodeDecodeError too: a message, not the file, is broken
        return NOT_JSON


class JsonDecoderFactory(DecoderFactory):
    """The mcap package ships no JSON decoder: ``json`` message encoding -> Python objects (``NOT_JSON`` for a
    message that is not JSON: one bad message is not an unreadable file)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None):
        if message_encoding != "json":
            return None
        return _json


@dataclass
class Record:
    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: Any
    channel: int = 0  # the channel's id (two channels may carry one topic)


def complete_records(f: BinaryIO) -> Iterator[object]:
    """Every complete record of a file in file order (chunks opened), up to a truncated tail.

    The one reader of broken files (a recorder killed before it wrote the summary): recovery,
    ``read_records(recover=True)`` and ``read_metadata(recover=True)`` all go through it.
    """
    try:
        yield from StreamReader(f, skip_magic=False, record_size_limit=None).records
    except Exception as exc:  # the truncated tail: everything before it has been yielded
        log.info("stopped at a truncated record (%s)", type(exc).__name__)


MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """A file that cannot be read as a recording, said in one line (with what to try, where something would help)."""


def check_recording(path: str | Path, recover: bool = False, hint: str = "read it with --recover") -> Path:
    """``path`` if it can be read as an MCAP recording (``recover``: even without its summary); RecordingError otherwise.

    hint: what the message suggests for a file whose recorder was killed (a readable start, no summary).
    """
    from services.config.paths import PathError, readable_file

    p = Path(path)
    try:
        readable_file(p, "recording")
    except PathError as exc:
        raise RecordingError(str(exc)) from None
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise RecordingError(f"recording {p}: not an MCAP file (it does not start with the MCAP magic)")
        if recover:
            return p
        f.seek(-len(MAGIC), 2)
        complete = f.read(len(MAGIC)) == MAGIC
        if complete:
            f.seek(0)
            try:
                complete = make_reader(f).get_summary() is not None
            except Exception:
                complete = False
    if not complete:
        raise RecordingError(f"recording {p}: truncated or without its summary (was its recorder killed?): {hint}")
    return p


def read_records(path: str | Path, topics: Iterable[str] | None = None, recover: bool = False) -> Iterator[Record]:
    """Decoded messages of a file. ``recover``: read records in file order, which tolerates a file whose
    summary (or tail) is missing, e.g. after a recorder was killed; only complete chunks are returned.

    RecordingError (one line) for a file that is not a readable recording; see :func:`check_recording`."""
    wanted = set(topics) if topics is not None else None
    check_recording(path, recover)
    with open(path, "rb") as f:
        if recover:
            yield from _stream(f, wanted)
            return
        reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
        try:
            for schema, channel, message, decoded in reader.iter_decoded_messages(topics=list(wanted) if wanted else None):
                yield Record(channel.topic, schema.name if schema else "", message.log_time, message.publish_time, message.sequence, decoded, channel.id)
        except RecordingError:
            raise
        except Exception as exc:  # a corrupt chunk: McapError, zstd's or struct's errors, a bad record
            raise RecordingError(f"recording {path}: unreadable past some point ({type(exc).__name__}): read it with --recover") from None


def _stream(f: BinaryIO, wanted: set[str] | None) -> Iterator[Record]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in complete_records(f):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message) and rec.channel_id in channels:
            channel = channels[rec.channel_id]
            if wanted is not None and channel.topic not in wanted:
                continue
            schema = schemas.get(channel.schema_id)
            yield Record(channel.topic, schema.name if schema else "", rec.log_time, rec.publish_time, rec.sequence, _json(rec.data), channel.id)


KINDS_BY_SCHEMA = {f"swarm.{t.__name__}": k for k, t in MESSAGE_TYPES.items()}
PROGRESS_FROM = 200_000  # messages: a recording this long shows a progress bar while it is read (on a terminal)


def bus_messages(path: str | Path, rejected: Counter[str], recover: bool = False, kinds: Iterable[str] | None = None,
                 progress: str | None = None) -> Iterator[tuple[Record, str, dict[str, Any]]]:  # fmt: skip
    """The recording's bus messages that are messages today: (record, kind, its fields, validated and complete).

    Counted in ``rejected`` by reason and left out: ``not-json``; ``invalid`` (the message type refuses it: a pose
    without ``x``, ``robot`` a list, a JSON array, ``x`` null); ``robot-mismatch`` (a ``robot`` that contradicts
    its topic); ``duplicate`` (the same message again on a second channel of one topic). Channels that are not
    bus messages (``/tf``, a foreign schema) are not read. ``kinds``: only these (e.g. ``{"pose"}``); ``progress``:
    a label for the progress bar of a long recording."""
    import msgspec
    from tqdm import tqdm

    from schemas.keys import Keys

    wanted = set(kinds) if kinds is not None else None
    total, twice = None, set()
    if not recover:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None:
            total = summary.statistics.message_count if summary.statistics else None
            per_topic: dict[str, int] = {}
            for c in summary.channels.values():
                per_topic[c.topic] = per_topic.get(c.topic, 0) + 1
            twice = {t for t, n in per_topic.items() if n > 1}
    seen: dict[str, set[tuple[int, int]]] = {t: set() for t in twice}
    robot_of: dict[str, str | None] = {}
    records = read_records(path, recover=recover)
    bar = tqdm(records, total=total, desc=progress, unit="msg", disable=None if (progress and (total or 0) >= PROGRESS_FROM) else True)
    for r in bar:
        kind = KINDS_BY_SCHEMA.get(r.schema)
        if kind is None or (wanted is not None and kind not in wanted):
            continue
        if r.data is NOT_JSON:
            rejected["not-json"] += 1
            continue
        try:
            msg = msgspec.convert(r.data, MESSAGE_TYPES[kind])
        except (msgspec.ValidationError, ValueError, TypeError):
            rejected["invalid"] += 1
            continue
        if r.topic not in robot_of:
            parts = r.topic.split("/")
            try:
                robot_of[r.topic] = Keys(parts[1]).parse(r.topic)[0] if len(parts) > 2 else None
            except ValueError:
                robot_of[r.topic] = None
        if getattr(msg, "robot", None) is not None and robot_of[r.topic] is not None and msg.robot != robot_of[r.topic]:
            rejected["robot-mismatch"] += 1
            continue
        if r.topic in seen:
            key = (r.sequence, r.publish_time)
            if key in seen[r.topic]:
                rejected["duplicate"] += 1
                continue
            seen[r.topic].add(key)
        yield r, kind, msgspec.to_builtins(msg)


def say_rejected(rejected: Counter[str]) -> str | None:
    """One line for what :func:`bus_messages` left out, or None."""
    if not rejected:
        return None
    return f"left out {sum(rejected.values())} recorded messages: " + ", ".join(f"{n} {why}" for why, n in sorted(rejected.items()))


def topics(path: str | Path) -> list[str]:
    """Every channel's topic of a complete recording, from its summary (the file's messages are not read)."""
    check_recording(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted({c.topic for c in summary.channels.values()}) if summary is not None else []


def read_metadata(path: str | Path, recover: bool = False) -> dict[str, dict[str, str]]:
    check_recording(path, recover)
    with open(path, "rb") as f:
        if recover:
            return {rec.name: dict(rec.metadata) for rec in complete_records(f) if isinstance(rec, Metadata)}
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except Exception as exc:  # a corrupt summary or metadata record
            raise RecordingError(f"recording {path}: its metadata cannot be read ({type(exc).__name__}): read it with --recover") from None


def recover(broken: Path, fixed: Path) -> tuple[int, int]:
    """Rewrite every complete record of ``broken`` into a well-formed ``fixed``; (messages, channels)."""
    check_recording(broken, recover=True)
    n = 0
    with open(broken, "rb") as src, open(fixed, "wb") as dst:
        w = Writer(dst, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start(profile="", library="bayesian-rendezvous-swarm (recovered)")
        spilled = spill_chunk_indexes(w, fixed.parent)
        schema_map: dict[int, int] = {}
        channel_map: dict[int, int] = {}
        for rec in complete_records(src):
            if isinstance(rec, Schema) and rec.id not in schema_map:
                schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_map:
                channel_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), rec.metadata)
            elif isinstance(rec, Message) and rec.channel_id in channel_map:
                w.add_message(channel_map[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
        w.finish()
        if spilled is not None:
            spilled.close()
    return n, len(channel_map)


class SpilledChunkIndexes:
    """A writer's chunk indexes kept in an unlinked file instead of memory, in order, for the summary.

    An indexed MCAP file's summary holds one chunk index per chunk, each with an offset per channel in
    it; the ``mcap`` writer keeps them all as Python objects until ``finish()``. A swarm of 256 robots
    has ~1 300 channels and a chunk a second or more: ~100 KiB of objects per chunk, a recorder that
    grows by tens of MiB a minute. Here each index is encoded as it is made (~10 bytes per channel)
    and appended to a temporary file that no exit leaves behind (unlinked when made); ``finish()``
    reads them back in order. The file's bytes are the writer's own: the same records, the same order.
    """

    def __init__(self, directory: Path) -> None:
        self._file = tempfile.TemporaryFile(dir=directory, prefix=".mcap-chunk-indexes-")
        self.count = 0
        self.bytes = 0

    def append(self, index: ChunkIndex) -> None:
        b = RecordBuilder()
        index.write(b)
        data = b.end()
        self._file.write(len(data).to_bytes(8, "little"))
        self._file.write(data)
        self.count += 1
        self.bytes += len(data)

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[_EncodedRecord]:
        self._file.flush()
        self._file.seek(0)
        for _ in range(self.count):
            n = int.from_bytes(self._file.read(8), "little")
            yield _EncodedRecord(self._file.read(n))
        self._file.seek(0, io.SEEK_END)

    def close(self) -> None:
        self._file.close()


@dataclass(frozen=True)
class _EncodedRecord:
    """A record already encoded: ``write`` puts its bytes into the writer's builder as they are."""

    data: bytes

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


_spill_refused = False  # said once per process


def spill_chunk_indexes(writer: Writer, directory: Path) -> SpilledChunkIndexes | None:
    """Make ``writer`` keep its chunk indexes on disk (:class:`SpilledChunkIndexes`); None (said once) if this
    version of ``mcap`` keeps them elsewhere: the recording is the same, only the recorder's memory grows."""
    attr = "_Writer__chunk_indices"  # the writer's own list (mcap 1.x); nothing else of it is replaced
    global _spill_refused
    held = getattr(writer, attr, None)
    if not isinstance(held, list) or held:
        if not _spill_refused:
            _spill_refused = True
            log.warning("mcap %s: its writer's chunk indexes are not where this recorder expects them: kept in memory "
                        "(a long recording grows the recorder by its index; --split-duration bounds it)", _mcap_version())  # fmt: skip
        return None
    spilled = SpilledChunkIndexes(directory)
    setattr(writer, attr, spilled)
    return spilled


def _mcap_version() -> str:
    from importlib.metadata import version

    return version("mcap")
