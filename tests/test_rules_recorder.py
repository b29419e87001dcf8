"""Two rules of the recorder, on a real Recorder on Zenoh sessions over loopback, its MCAP file read back with the
mcap library's reader:

1. Sequence gaps: per channel, a message whose ``seq`` skips ahead of the last one adds the number of skipped
   messages (0, 1, 3 -> one gap); the first message of a channel is no gap whatever its number (a recorder
   started mid-run sees seq 5 first). The counts go into the file's ``recorder-stats`` metadata.
2. Nothing is lost in a backlog: samples queued faster than they are written are drained in batches of
   ``DRAIN_BATCH``; a backlog of several batches is written whole, in order.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from schemas.codec import encode
from schemas.messages import Twist
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.record.mcap_io import STATS
from services.record.recorder import DRAIN_BATCH, Recorder, RecorderSettings, format_stats
from waiting import wait_until_matched

SWARM = "rules"
WITHIN = 60.0  # [s] deadline of every wait (a loaded 2-core machine)


@dataclass
class Recording:
    rec: Recorder
    pub: zenoh.Session  # the publishing client session
    stop: threading.Event
    gate: threading.Event  # set: the recorder's loop may start draining
    box: dict[str, object]
    thread: threading.Thread

    def wait_for(self, what: str, ready, timeout: float = WITHIN) -> None:  # type: ignore[no-untyped-def]
        """Poll ``ready()`` (the recorder's counters have no event to wait on) until it holds; fail after ``timeout``,
        or at once if the recorder's thread has ended (it raised: nothing more will be written)."""
        deadline = time.monotonic() + timeout
        while not ready():
            if not self.thread.is_alive():
                raise AssertionError(f"{what}: the recorder's run ended first: {self.box.get('error')!r}") from self.box.get("error")  # type: ignore[misc]
            if time.monotonic() > deadline:
                pytest.fail(f"{what}: not within {timeout:g} s")
            time.sleep(0.01)  # polling a counter until the deadline, not a synchronisation


@contextmanager
def recorder(out: Path, hold: bool = False) -> Iterator[Recording]:
    """A Recorder of the swarm on its own client session, running in a thread; a second client session for the test
    to publish on. ``hold``: the recorder's loop waits (in ``on_ready``, after its subscribers are declared) until
    ``gate`` is set, so what is published meanwhile piles up in its queue: a backlog built on purpose. On exit
    the recording is stopped and its thread joined (the file is complete)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"

    def client() -> zenoh.Session:
        return zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,))))

    with zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))), client() as rec_s, client() as pub_s:
        rec = Recorder(rec_s, RecorderSettings(out=out, swarm=SWARM, foxglove=False))
        stop, gate = threading.Event(), threading.Event()
        if not hold:
            gate.set()
        box: dict[str, object] = {}

        def target() -> None:
            try:
                box["sink"] = rec.run(stop, drain_seconds=1.0, on_ready=lambda: box.setdefault("held", gate.wait(WITHIN)))
            except BaseException as exc:
                box["error"] = exc

        th = threading.Thread(target=target, name="recorder", daemon=True)
        th.start()
        try:
            assert rec.ready.wait(WITHIN), "the recorder never declared its subscribers"
            yield Recording(rec, pub_s, stop, gate, box, th)
        finally:
            gate.set()
            stop.set()
            th.join(WITHIN)
        assert not th.is_alive(), "the recorder did not stop"
        if "error" in box:
            raise AssertionError(f"the recorder raised {box['error']!r}") from box["error"]  # type: ignore[misc]


def publisher(r: Recording, robot: str) -> zenoh.Publisher:
    pub = r.pub.declare_publisher(f"swarm/{SWARM}/{robot}/cmd_vel", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until_matched(pub)  # the recorder's swarm/rules/** subscriber: everything put from now on reaches it
    return pub


def twist(robot: str, seq: int) -> bytes:
    return encode(Twist(robot=robot, t=0.01 * seq, seq=seq, u=0.0, omega=0.0))


def written(r: Recording) -> int:
    """Messages the recorder has written so far, every channel."""
    sink = r.rec.sink
    return 0 if sink is None else sum(st.messages for st in dict(sink.total).values())


def read_back(path: Path) -> tuple[dict[str, list[int]], dict[str, dict[str, int]]]:
    """(sequence numbers per topic in file order, from both the MCAP record and the JSON message; the
    ``recorder-stats`` metadata per topic), read with the mcap library's own reader."""
    seqs: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            data = json.loads(message.data)
            assert data["seq"] == message.sequence, (channel.topic, data, message.sequence)
            seqs.setdefault(channel.topic, []).append(message.sequence)
        stats = [m for m in reader.iter_metadata() if m.name == STATS]
    assert len(stats) == 1, f"{len(stats)} {STATS} metadata records"
    return seqs, {topic: json.loads(v) for topic, v in stats[0].metadata.items()}


def test_sequence_gaps_count_the_skipped_messages_per_channel(tmp_path: Path) -> None:
    sent = {
        "r0": [0, 1, 3],  # one message skipped: one gap
        "r1": [0, 1, 3, 4, 8, 9],  # one, then three skipped: four gaps
        "r2": [5, 6, 7],  # first seen at 5 (a recorder started mid-run): no gap
        "r3": [0, 1, 2, 3],  # none skipped
    }
    out = tmp_path / "gaps.mcap"
    with recorder(out) as r:
        for robot, seqs in sent.items():
            pub = publisher(r, robot)
            for seq in seqs:
                pub.put(twist(robot, seq))
        total = sum(map(len, sent.values()))
        r.wait_for(f"{total} messages written", lambda: written(r) >= total)
    sink = r.box["sink"]
    seqs, stats = read_back(out)
    topic = {robot: f"swarm/{SWARM}/{robot}/cmd_vel" for robot in sent}
    assert seqs == {topic[robot]: s for robot, s in sent.items()}
    expected_gaps = {"r0": 1, "r1": 4, "r2": 0, "r3": 0}
    assert {robot: stats[topic[robot]] for robot in sent} == {
        robot: {"messages": len(sent[robot]), "gaps": expected_gaps[robot]} for robot in sent
    }, stats
    assert {robot: sink.total[topic[robot]].gaps for robot in sent} == expected_gaps  # type: ignore[attr-defined]
    report = format_stats(sink, r.rec.rejections)  # type: ignore[arg-type]
    assert f"{topic['r0']}: 3 messages, 1 sequence gaps" in report, report
    assert f"{topic['r1']}: 6 messages, 4 sequence gaps" in report, report


def test_a_backlog_of_several_drain_batches_is_written_whole_and_in_order(tmp_path: Path) -> None:
    n = 3 * DRAIN_BATCH + 7  # past three batch boundaries, and not a multiple of the batch
    out = tmp_path / "backlog.mcap"
    with recorder(out, hold=True) as r:
        pub = publisher(r, "r0")
        for seq in range(n):
            pub.put(twist("r0", seq))
        # every sample is in the recorder's queue and none written: the loop starts on a backlog of n
        r.wait_for(f"{n} samples queued", lambda: r.rec.q.qsize() >= n)
        assert r.rec.q.qsize() == n and written(r) == 0
        r.gate.set()
        r.wait_for("the backlog drained", lambda: r.rec.q.empty())
    assert r.box["held"] is True, "the recorder's loop was not held: no backlog was built"
    seqs, stats = read_back(out)
    got = seqs.get(f"swarm/{SWARM}/r0/cmd_vel", [])
    missing = sorted(set(range(n)) - set(got))
    assert got == list(range(n)), f"{len(got)} of {n} messages in the file; missing seq {missing[:10]}{' ...' if len(missing) > 10 else ''}"
    assert stats == {f"swarm/{SWARM}/r0/cmd_vel": {"messages": n, "gaps": 0}}
