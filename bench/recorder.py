"""Benchmark: messages per second the recorder takes without loss, beside the raw mcap writer.

A publisher session sends N pose messages as fast as Zenoh's blocking congestion control lets
it, through an embedded router, to a recorder session (both in this process, as in ``swarm sim
--record``); the recorder's rate is messages written / time from first receipt to the last write,
and loss is checked from the file (count and sequence gaps). The baseline is the raw
``mcap.writer.Writer`` adding the same JSON messages, measured in the same run.

    python bench/recorder.py [--messages N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import zenoh
from mcap.writer import CompressionType, Writer

from schemas.codec import encode
from schemas.messages import Pose
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.record.mcap_io import read_metadata, read_records, schema_bytes
from services.record.recorder import Recorder, RecorderSettings


def _conf(mode: str, key: str, ep: str) -> zenoh.Config:
    where = {"listen": (ep,)} if key.startswith("listen") else {"connect": (ep,)}
    return make_config(ZenohOptions(mode=mode, **where))


def raw_writer(msgs: list[Pose], path: Path) -> float:
    enc = msgspec.json.Encoder()
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("swarm.Pose", "jsonschema", schema_bytes("pose"))
        cid = w.register_channel("swarm/demo/r0/pose", "json", sid)
        for m in msgs:
            w.add_message(cid, time.time_ns(), enc.encode(m), int(m.t * 1e9), m.seq)
        w.finish()
    return len(msgs) / (time.perf_counter() - t0)


def recorder_rate(msgs: list[Pose], path: Path, foxglove: bool) -> tuple[float, int, int]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(_conf("router", "listen/endpoints", ep)), zenoh.open(_conf("client", "connect/endpoints", ep)) as rs, zenoh.open(
        _conf("client", "connect/endpoints", ep)
    ) as ps:
        stop = threading.Event()
        rec = Recorder(rs, RecorderSettings(out=path, foxglove=foxglove))
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("sink", rec.run(stop, drain_seconds=0.5)))
        th.start()
        rec.ready.wait(10)
        time.sleep(0.5)
        pub = ps.declare_publisher("swarm/demo/r0/pose", congestion_control=zenoh.CongestionControl.BLOCK)
        payloads = [encode(m) for m in msgs]
        t0 = time.perf_counter()
        for p in payloads:
            pub.put(p)
        # wait until the recorder has written everything it will get
        sink_stats = lambda: rec.sink.total.get("swarm/demo/r0/pose") if rec.sink else None  # noqa: E731
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            st = sink_stats()
            if st is not None and st.messages >= len(msgs):
                break
            time.sleep(0.01)
        elapsed = time.perf_counter() - t0
        stop.set()
        th.join()
    got = sum(1 for r in read_records(path) if r.topic == "swarm/demo/r0/pose")
    gaps = sum(msgspec.json.decode(v)["gaps"] for v in read_metadata(path)["recorder-stats"].values())
    return got / elapsed, got, gaps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=100_000)
    args = ap.parse_args()
    msgs = [Pose(robot="r0", t=i * 0.001, seq=i, x=1.0 + i * 1e-4, y=2.0, theta=0.5) for i in range(args.messages)]
    print(f"machine: {os.cpu_count()} cores; {args.messages} pose messages ({len(encode(msgs[0]))} bytes msgpack)")
    with tempfile.TemporaryDirectory() as d:
        base = raw_writer(msgs, Path(d) / "raw.mcap")
        for fox in (False, True):
            rate, got, gaps = recorder_rate(msgs, Path(d) / f"rec{fox}.mcap", fox)
            lost = args.messages - got
            print(
                f"recorder{' + Foxglove /tf' if fox else ''}: {rate:8.0f} msg/s, {got} of {args.messages} recorded, "
                f"{lost} lost, {gaps} sequence gaps (target >= 20000 msg/s without loss: "
                f"{'met' if rate >= 20000 and lost == 0 else 'MISSED'}); raw mcap writer {base:8.0f} msg/s ({base / rate:.1f}x)"
            )


if __name__ == "__main__":
    main()
