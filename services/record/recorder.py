"""``swarm record``: every key of a swarm (or the given key expressions) into MCAP.

Samples wait in a Zenoh ring channel (stored without Python: Zenoh's threads never wait for this
process's interpreter, so a busy recorder cannot stall the router it shares a process with, or its own
session's link); a pump thread moves them, with their receive time, into the recorder's queue, and the
recorder's own loop decodes (the same validating codecs as every service), converts to JSON and writes. Bad payloads are
counted and reported, never written as if valid. Chunks are closed on size *and* every
``chunk_seconds`` seconds, so a recorder killed with SIGKILL loses at most that last second
(``swarm record --recover``, :func:`services.record.mcap_io.recover`, rebuilds the file's index). Per-channel message counts and sequence
gaps go into a ``recorder-stats`` metadata record at the end of each file and are printed.
"""

from __future__ import annotations

import contextlib

import json
import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh
from mcap.writer import CompressionType, IndexType, Writer

from schemas.codec import Rejections, decode_data
from schemas.keys import Keys
from services.record.foxglove import FOXGLOVE_FRAME_TRANSFORMS_SCHEMA, FOXGLOVE_TF, TF_TOPIC, frame_transform
from services.record.mcap_io import MANIFEST, STATS, schema_bytes, schema_name, spill_chunk_indexes, to_ns

log = logging.getLogger("swarm.record")
QUEUE_LIMIT = 1_000_000  # samples waiting to be written; past it they are counted as overflow
RING_CAPACITY = 100_000  # samples a subscription holds for the pump; past it the oldest go (seen as sequence gaps)
PUMP_IDLE = 0.002  # [s] the pump's wait when every ring is empty
DRAIN_BATCH = 2_000  # samples written between two looks at the clock (chunk flush, split, stop)
_json = msgspec.json.Encoder()


@dataclass
class ChannelStats:
    messages: int = 0
    gaps: int = 0
    last_seq: int | None = None


@dataclass
class RecorderSettings:
    out: Path
    swarm: str = "demo"
    keys: list[str] = field(default_factory=list)  # key expressions; default: the whole swarm
    manifest: dict[str, str] = field(default_factory=dict)
    chunk_seconds: float = 1.0
    chunk_size: int = 1 << 20
    split_size: int | None = None  # bytes
    split_duration: float | None = None  # seconds
    foxglove: bool = True
    status_every: float = 10.0  # [s] a status line: messages, backlog, bytes written (a long run's progress and health)


def splitting(s: RecorderSettings) -> bool:
    return s.split_size is not None or s.split_duration is not None


def series_path(s: RecorderSettings, index: int) -> Path:
    """File ``index`` of a split recording: OUT's stem, ``_NNNN``, its suffix."""
    return s.out.with_name(f"{s.out.stem}_{index:04d}{s.out.suffix or '.mcap'}")


def existing_series(s: RecorderSettings) -> list[Path]:
    """The files of a split recording named like ``s.out``'s series that exist already (a new one would overwrite them)."""
    if not splitting(s) or not s.out.parent.is_dir():
        return []
    pattern = re.compile(re.escape(s.out.stem) + r"_\d{4}" + re.escape(s.out.suffix or ".mcap") + "$")
    return sorted(p for p in s.out.parent.iterdir() if pattern.match(p.name))


class McapSink:
    """One MCAP file (or a series, when splitting) with lazily registered channels."""

    def __init__(self, s: RecorderSettings) -> None:
        self.s = s
        self.index = 0
        self.files: list[Path] = []
        self.total: dict[str, ChannelStats] = {}
        self._open()

    def _path(self) -> Path:
        if not splitting(self.s):
            return self.s.out
        return series_path(self.s, self.index)

    def _open(self) -> None:
        path = self._path()
        path.parent.mkdir(parents=True, exist_ok=True)
        if splitting(self.s):
            while True:  # a series never overwrites a file: one that appeared meanwhile keeps its number
                try:
                    self.f = open(path, "xb")
                    break
                except FileExistsError:
                    self.index += 1
                    path = self._path()
        else:
            self.f = open(path, "wb")
        self.files.append(path)
        self.w = Writer(self.f, chunk_size=self.s.chunk_size, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        self.spilled = spill_chunk_indexes(self.w, path.parent)  # a long recording's index waits on disk, not in memory
        self.w.start(profile="", library="bayesian-rendezvous-swarm")
        self.w.add_metadata(MANIFEST, {k: str(v) for k, v in self.s.manifest.items()})
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.stats: dict[str, ChannelStats] = {}
        self.opened = time.monotonic()
        self.last_flush = self.opened

    def _channel(self, topic: str, kind: str) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            if kind not in self.schemas:
                if kind == "tf":
                    self.schemas[kind] = self.w.register_schema(FOXGLOVE_TF, "jsonschema", json.dumps(FOXGLOVE_FRAME_TRANSFORMS_SCHEMA).encode())
                else:
                    self.schemas[kind] = self.w.register_schema(schema_name(kind), "jsonschema", schema_bytes(kind))
            cid = self.channels[topic] = self.w.register_channel(topic, "json", self.schemas[kind])
        return cid

    def write(self, topic: str, kind: str, data: bytes, log_time: int, publish_time: int, seq: int) -> None:
        self.w.add_message(self._channel(topic, kind), log_time=log_time, data=data, publish_time=publish_time, sequence=seq)
        for table in (self.stats, self.total):
            st = table.setdefault(topic, ChannelStats())
            st.messages += 1
            if kind != "tf":
                if st.last_seq is not None and seq > st.last_seq + 1:
                    st.gaps += seq - st.last_seq - 1
                st.last_seq = seq

    def tick(self) -> None:
        now = time.monotonic()
        if now - self.last_flush >= self.s.chunk_seconds:
            self.w.flush()  # closes the chunk in progress: what is flushed survives a SIGKILL
            self.last_flush = now
        too_big = self.s.split_size is not None and self.f.tell() >= self.s.split_size
        too_old = self.s.split_duration is not None and now - self.opened >= self.s.split_duration
        if (too_big or too_old) and self.stats:  # an idle recorder keeps its file: no series of empty ones
            self._close()
            self.index += 1
            self._open()

    def _close(self) -> None:
        self.w.add_metadata(STATS, _stats_metadata(self.stats))
        try:
            self.w.finish()
        finally:
            if self.spilled is not None:
                self.spilled.close()
        self.f.close()

    def close(self) -> None:
        self._close()


def _stats_metadata(stats: dict[str, ChannelStats]) -> dict[str, str]:
    return {topic: json.dumps({"messages": st.messages, "gaps": st.gaps}) for topic, st in sorted(stats.items())}


class Recorder:
    def __init__(self, session: zenoh.Session, s: RecorderSettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.q: queue.Queue[tuple[str, bytes, int]] = queue.Queue()
        self.rejections = Rejections()
        self.ready = threading.Event()
        self.sink: McapSink | None = None
        self.overflow = 0
        self.error: str | None = None  # a write that failed (a full disk): the recording ended there
        self.max_backlog = 0  # samples queued but not yet written, at most, since the start
        self._window_backlog = 0  # ... since the last status line

    def _take(self, key: str, payload: bytes) -> None:
        if self.q.qsize() >= QUEUE_LIMIT:
            self.overflow += 1  # reported at exit and in the stats metadata: never silent
            return
        self.q.put_nowait((key, payload, time.time_ns()))

    def _pump(self, subs: list[zenoh.Subscriber], stop: threading.Event) -> None:
        """Move every sample the rings hold into the queue until ``stop``, then once more."""
        while True:
            got = 0
            for sub in subs:
                while got < DRAIN_BATCH and (sample := sub.try_recv()) is not None:
                    self._take(str(sample.key_expr), sample.payload.to_bytes())
                    got += 1
            if stop.is_set() and not got:
                return
            if not got:
                stop.wait(PUMP_IDLE)

    def run(self, stop: threading.Event, drain_seconds: float = 0.3, on_ready: Callable[[], None] | None = None) -> McapSink:
        """Record until ``stop`` is set; ``on_ready()`` once the subscribers are declared (what is published from
        then on is recorded). Returns the sink, closed."""
        exprs = self.s.keys or [self.keys.all()]
        subs = [self.session.declare_subscriber(e, zenoh.handlers.RingChannel(RING_CAPACITY)) for e in exprs]
        pump_stop = threading.Event()
        pump = threading.Thread(target=self._pump, args=(subs, pump_stop), name="recorder-pump", daemon=True)
        pump.start()
        token = self.session.liveliness().declare_token(self.keys.world("recorder"))  # for swarm status
        self.sink = sink = McapSink(self.s)
        self.ready.set()
        if on_ready is not None:
            on_ready()
        next_status = time.monotonic() + self.s.status_every
        try:
            while not stop.is_set():
                self._drain(sink, timeout=0.05)
                sink.tick()
                if time.monotonic() >= next_status:
                    next_status += self.s.status_every
                    log.info("%s", self.status(sink))
            # what is already on its way still counts
            deadline = time.monotonic() + drain_seconds
            while time.monotonic() < deadline:
                self._drain(sink, timeout=0.05)
        except OSError as exc:  # a full disk, a vanished mount: the recording ends here, what was flushed stays readable
            self._failed(sink, exc)
        finally:
            pump_stop.set()
            pump.join()
            for sub in subs:
                sub.undeclare()
            token.undeclare()
            try:
                if self.error is None:
                    while not self.q.empty():
                        self._drain(sink, timeout=0.0)
                if self.overflow:
                    self.rejections.add("recorder", "queue-overflow", f"{self.overflow} samples")
                    sink.stats.setdefault("_queue_overflow", ChannelStats()).messages = self.overflow
                sink.close()
            except OSError as exc:
                self._failed(sink, exc)
                with contextlib.suppress(OSError):
                    sink.f.close()
        return sink

    def _failed(self, sink: McapSink, exc: OSError) -> None:
        if self.error is not None:
            return
        current = sink.files[-1] if sink.files else self.s.out
        self.error = (f"recording {current}: writing failed ({exc.strerror or exc}) after "
                      f"{sum(st.messages for st in sink.total.values())} messages; the rest was not recorded. What was "
                      f"flushed (every chunk closed, at least every {self.s.chunk_seconds:g} s) is readable: "
                      f"swarm record --recover {current} FIXED.mcap")  # fmt: skip
        log.error("%s", self.error)

    def status(self, sink: McapSink) -> str:
        """One line of the recorder's health: messages written, the backlog (samples received, not yet written: now
        and its maximum since the last line), what is on disk, overflow and rejections. Resets the window's maximum."""
        written = sum(st.messages for st in sink.total.values())
        on_disk = sum(p.stat().st_size for p in sink.files if p.exists())
        line = (f"recorder status: messages {written}, backlog {self.q.qsize()} (max {self._window_backlog} since the last status, "
                f"{self.max_backlog} in all), bytes {on_disk}, files {len(sink.files)}, overflow {self.overflow}, "
                f"rejected {self.rejections.total}")  # fmt: skip
        self._window_backlog = 0
        return line

    def _drain(self, sink: McapSink, timeout: float) -> None:
        depth = self.q.qsize()
        if depth > self._window_backlog:
            self._window_backlog = depth
            self.max_backlog = max(self.max_backlog, depth)
        try:
            item = self.q.get(timeout=timeout) if timeout > 0 else self.q.get_nowait()
        except queue.Empty:
            return
        for _ in range(DRAIN_BATCH):
            self._write(sink, *item)
            try:
                item = self.q.get_nowait()
            except queue.Empty:
                return
        self._write(sink, *item)

    def _write(self, sink: McapSink, key: str, payload: bytes, log_time: int) -> None:
        data = decode_data(self.keys, key, payload, self.rejections)
        if data is None:
            return
        kind, msg = data
        if msg.seq >= 1 << 32 or not 0 <= msg.t < 1.8e10:
            # valid on the bus, but MCAP stores sequence as uint32 and times as uint64 nanoseconds
            self.rejections.add(key, "unrecordable", f"seq {msg.seq} or t {msg.t} outside MCAP's ranges")
            return
        sink.write(key, kind, _json.encode(msg), log_time, to_ns(msg.t), msg.seq)
        if kind == "pose" and self.s.foxglove:
            tf = frame_transform(msg.robot, msg.t, msg.x, msg.y, msg.theta)
            sink.write(TF_TOPIC, "tf", _json.encode(tf), log_time, to_ns(msg.t), 0)


def format_stats(sink: McapSink, rejections: Rejections) -> str:
    lines = [f"recorded {sum(s.messages for s in sink.total.values())} messages on {len(sink.total)} channels into {', '.join(map(str, sink.files))}"]
    for topic, st in sorted(sink.total.items()):
        lines.append(f"  {topic}: {st.messages} messages, {st.gaps} sequence gaps")
    rej = rejections.by_reason()
    lines.append(f"rejected payloads: {rej or 0}")
    return "\n".join(lines)


def format_report(rec: "Recorder", sink: McapSink) -> str:
    """The recorder's closing lines: the stats, and the failure with its way back when a write failed."""
    backlog = f"\nbacklog at most {rec.max_backlog} samples waiting to be written (limit {QUEUE_LIMIT})"
    return format_stats(sink, rec.rejections) + backlog + (f"\nRECORDING FAILED: {rec.error}" if rec.error else "")
