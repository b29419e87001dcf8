"""MCAP recording end to end: a recorded lockstep run read back with the mcap reader, schemas validated,
a recorder killed with SIGKILL and recovered, analysis and replay checked against the live run."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.offline.analysis import analyze_file, poses_from_recording
from services.launch.sim import LaunchSettings, launch
from services.record.mcap_io import MANIFEST, STATS, JsonDecoderFactory, read_metadata, read_records
from services.record.recorder import Recorder, RecorderSettings
from services.record.replay import replay
from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES
from services.config.zenoh_config import ZenohOptions, make_config
from waiting import wait_for, wait_until_matched

TF_TOPIC = "/tf"


def recorded_bus_messages(rec: Recorder) -> int:
    """Bus messages the recorder has written so far (all files of a split recording, not Foxglove's /tf)."""
    sink = rec.sink
    if sink is None:
        return 0
    return sum(st.messages for topic, st in dict(sink.total).items() if topic != TF_TOPIC)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("rec")
    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=12.0)
    res = launch(LaunchSettings(scenario=scn, out=out, record=out / "run.mcap"), threading.Event())
    return out, res


def test_every_published_message_is_in_the_file(recorded) -> None:
    out, res = recorded
    per_topic: dict[str, list[int]] = {}
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "chunk indexes written"
        for schema, channel, message in reader.iter_messages():
            if channel.topic != "/tf":
                per_topic.setdefault(channel.topic, []).append(message.sequence)
    names = res.names
    expected = {f"swarm/demo/{r}/{k}" for r in names for k in ("pose", "obs", "odom", "cmd_vel", "belief")} | {"swarm/demo/clock"}
    assert set(per_topic) == expected
    steps = res.poses.shape[0] - 1
    for topic, seqs in per_topic.items():
        # seq starts at 0 and counts up by one per publication: a complete recording is 0..n-1, in order
        assert seqs == list(range(len(seqs))), topic
    for r in names:
        assert len(per_topic[f"swarm/demo/{r}/pose"]) == steps + 1
        assert len(per_topic[f"swarm/demo/{r}/obs"]) == steps
        assert len(per_topic[f"swarm/demo/{r}/cmd_vel"]) == steps + 1  # one per tick and the zero twist at exit
    assert len(per_topic["swarm/demo/clock"]) == steps + 1  # ticks and the stop tick
    stats = read_metadata(out / "run.mcap")[STATS]
    assert all(json.loads(v)["gaps"] == 0 for v in stats.values())
    assert json.loads(stats["swarm/demo/r0/pose"])["messages"] == steps + 1
    manifest = read_metadata(out / "run.mcap")[MANIFEST]
    assert manifest["seed"] == "0" and "[noise]" in manifest["scenario_toml"] and manifest["controllers"] == "bayesian"


def test_schemas_are_valid_and_every_message_validates(recorded) -> None:
    out, _ = recorded
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        validators = {}
        for sid, schema in summary.schemas.items():
            assert schema.encoding == "jsonschema"
            doc = json.loads(schema.data)
            assert doc["type"] == "object"
            jsonschema.Draft202012Validator.check_schema(doc)
            validators[sid] = jsonschema.Draft202012Validator(doc)
        names = {s.name for s in summary.schemas.values()}
        assert "foxglove.FrameTransforms" in names and "swarm.Pose" in names
        n = 0
        for schema, channel, message in reader.iter_messages():
            validators[schema.id].validate(json.loads(message.data))
            n += 1
        assert n > 1000


def test_analyze_gives_the_live_runs_rmse(recorded, tmp_path: Path) -> None:
    out, res = recorded
    analyze_file(out / "run.mcap", tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "rmse.csv")))
    assert set(rows[0]) == {"time", "controller", "mean", "std"}
    np.testing.assert_allclose([float(r["mean"]) for r in rows], res.rmse, atol=1e-6)
    np.testing.assert_allclose([float(r["time"]) for r in rows], res.times, atol=1e-3)
    _, _, poses = poses_from_recording(out / "run.mcap")
    np.testing.assert_array_equal(poses, res.poses)  # JSON keeps every bit of a float64


def test_replay_into_a_recorder_gives_the_same_messages(recorded, tmp_path: Path) -> None:
    out, _ = recorded
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf = make_config(ZenohOptions(mode="router", listen=(endpoint,)))

    def client() -> zenoh.Session:
        return zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,))))

    with zenoh.open(conf), client() as rec_s, client() as pub_s:
        stop = threading.Event()
        rec = Recorder(rec_s, RecorderSettings(out=tmp_path / "again.mcap"))
        box = {}
        th = threading.Thread(target=lambda: box.setdefault("sink", rec.run(stop, drain_seconds=1.0)))
        th.start()
        assert rec.ready.wait(10), "the recorder never declared its subscribers"
        with pub_s.declare_publisher("swarm/demo/r0/pose") as probe:  # the recorder's swarm/demo/** reaches pub_s
            wait_until_matched(probe)
        n, bad = replay(pub_s, out / "run.mcap", threading.Event(), speed=None)
        assert bad == 0
        wait_for(lambda: recorded_bus_messages(rec) >= n, 30.0, lambda: f"{n} replayed messages in the recorder (it has {recorded_bus_messages(rec)})")
        stop.set()
        th.join()
    original = Counter((r.topic, json.dumps(r.data, sort_keys=True)) for r in read_records(out / "run.mcap") if r.topic != "/tf")
    again = Counter((r.topic, json.dumps(r.data, sort_keys=True)) for r in read_records(tmp_path / "again.mcap") if r.topic != "/tf")
    assert n == sum(original.values())
    assert again == original


def test_recorder_killed_with_sigkill_is_recovered(tmp_path: Path, procs) -> None:
    from schemas.codec import encode
    from schemas.messages import Pose

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = procs.start([sys.executable, "-m", "services.cli", "router", "--listen", endpoint])
    router.wait_for_line("listening")
    broken = tmp_path / "broken.mcap"
    rec = procs.start([sys.executable, "-m", "services.cli", "record", str(broken), "--connect", endpoint, "--mode", "client"])
    rec.wait_for_line("recording")
    sent_at: list[float] = []
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s:
        pub = s.declare_publisher("swarm/demo/r0/pose", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until_matched(pub)  # the recorder's subscriber: "recording" is printed before it is declared
        t_end = time.monotonic() + 3.5
        seq = 0
        while time.monotonic() < t_end:
            pub.put(encode(Pose(robot="r0", t=seq * 0.01, seq=seq, x=float(seq), y=0.0, theta=0.0)))
            sent_at.append(time.monotonic())
            seq += 1
            time.sleep(0.002)  # pacing: the messages span several chunk periods
        kill_at = time.monotonic()
        rec.send_signal(signal.SIGKILL)
        assert rec.wait(timeout=10) == -signal.SIGKILL
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=20) == 0, router.output()
    with pytest.raises(Exception):
        with open(broken, "rb") as f:  # the seeking reader needs the summary a killed writer never wrote
            list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([sys.executable, "-m", "services.cli", "record", "--recover", str(broken), str(fixed)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    seqs = [rec.sequence for rec in read_records(fixed) if rec.topic != "/tf"]
    # a prefix of what was sent, without holes, reaching at least what was sent more than a chunk period
    # (1 s, plus scheduling slack) before the kill
    assert seqs == list(range(len(seqs)))
    before = sum(1 for t in sent_at if t < kill_at - 1.6)
    print(f"sigkill: sent {len(sent_at)}, recovered {len(seqs)}, sent more than 1.6 s before the kill {before}")
    assert len(seqs) >= before, (len(seqs), before, len(sent_at))
    assert [rr.sequence for rr in read_records(broken, recover=True) if rr.topic != "/tf"] == seqs


def test_refilter_reproduces_the_recorded_filter_and_compares_others(recorded, tmp_path: Path) -> None:
    from services.offline.refilter import load_recording, refilter, run_variant

    out, res = recorded
    rec = load_recording(out / "run.mcap")
    same = run_variant(rec, "bayesian", 512, seed=0)
    # the live agents' own filter, stream and slot order: exactly the recorded commands
    assert np.nanmax(np.abs(same.du)) == 0.0 and np.nanmax(np.abs(same.dw)) == 0.0
    other = run_variant(rec, "motion", 512, seed=0)
    assert np.nanmax(np.abs(other.du)) > 0.01
    # estimates are compared with the recorded ground truth: errors are finite, positive and below the arena
    late = same.times > 4.0
    assert np.all(np.isfinite(same.error[late])) and 0 < np.nanmean(same.error) < 1.5
    text = refilter(out / "run.mcap", ["bayesian", "motion", "ukf"], [128, 512], tmp_path)
    assert "bayesian/128" in text and "bayesian/512" in text and "ukf" in text
    rows = list(csv.DictReader(open(tmp_path / "refilter.csv")))
    assert [r["variant"] for r in rows] == ["bayesian/128", "bayesian/512", "motion", "ukf"]
    assert float(rows[1]["rms_du_mps"]) == 0.0
    assert (tmp_path / "refilter.png").stat().st_size > 0


def _rust_reader() -> Path:
    """Foxglove's Rust reader (tests/mcap_rs), built by `make test` outside the clone."""
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bayesian-rendezvous/mcap-check/release/swarm-mcap-check"
    exe = Path(os.environ.get("SWARM_MCAP_CHECK", default))
    assert exe.is_file(), f"{exe} is missing: `make test` (or `make mcap-check`) builds it with cargo"
    return exe


def test_the_rust_reader_counts_the_same_messages_and_schemas(recorded) -> None:
    """A reader that is not our Python dependency: the `mcap` crate, linear and through the chunk indexes."""
    out, _ = recorded
    r = subprocess.run([str(_rust_reader()), str(out / "run.mcap")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    theirs = json.loads(r.stdout)
    ours = Counter(rec.topic for rec in read_records(out / "run.mcap"))
    print(f"rust reader: {sum(theirs['counts'].values())} messages on {len(theirs['counts'])} topics, {theirs['chunks']} chunks; python reader: {sum(ours.values())}")
    assert theirs["footer"] is True
    assert theirs["counts"] == dict(ours)
    assert theirs["indexed_counts"] == dict(ours), "reading through the chunk indexes finds every message"
    assert theirs["chunks"] >= 1 and theirs["chunk_indexes"] == theirs["chunks"]
    with open(out / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    expected = {c.topic: {"name": summary.schemas[c.schema_id].name, "encoding": "jsonschema"} for c in summary.channels.values()}
    assert theirs["schemas"] == expected
    assert set(theirs["message_encodings"].values()) == {"json"}


def test_the_rust_reader_rejects_a_truncated_file(recorded, tmp_path: Path) -> None:
    out, _ = recorded
    data = (out / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = subprocess.run([str(_rust_reader()), str(cut)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "swarm-mcap-check:" in r.stderr, (r.returncode, r.stderr)


def test_split_by_duration_gives_several_complete_files(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"

    from schemas.codec import encode
    from schemas.messages import Pose

    router = make_config(ZenohOptions(mode="router", listen=(endpoint,)))
    with zenoh.open(router), zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as rs, zenoh.open(
        make_config(ZenohOptions(mode="client", connect=(endpoint,)))
    ) as ps:
        stop = threading.Event()
        rec = Recorder(rs, RecorderSettings(out=tmp_path / "split.mcap", split_duration=0.5, chunk_seconds=0.1))
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("sink", rec.run(stop)))
        th.start()
        assert rec.ready.wait(10), "the recorder never declared its subscribers"
        pub = ps.declare_publisher("swarm/demo/r0/pose", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until_matched(pub)
        n = 0
        t_end = time.monotonic() + 1.8
        while time.monotonic() < t_end:
            pub.put(encode(Pose(robot="r0", t=n * 0.01, seq=n, x=0.0, y=0.0, theta=0.0)))
            n += 1
            time.sleep(0.005)  # pacing: the messages span several split periods
        wait_for(lambda: recorded_bus_messages(rec) >= n, 10.0, lambda: f"{n} published messages in the recorder (it has {recorded_bus_messages(rec)})")
        stop.set()
        th.join()
    files = box["sink"].files
    assert len(files) >= 3 and all(f.name.startswith("split_") for f in files)
    seqs = []
    for f in files:  # each part is a complete file with its own summary and stats
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None
        seqs += [r.sequence for r in read_records(f) if r.topic != "/tf"]
        assert STATS in read_metadata(f) and MANIFEST in read_metadata(f)
    assert seqs == list(range(n))  # nothing lost across the splits


def test_values_mcap_cannot_store_are_counted_not_fatal(tmp_path: Path) -> None:
    from schemas.codec import encode
    from schemas.messages import Pose
    from services.record.recorder import McapSink

    rec = Recorder(None, RecorderSettings(out=tmp_path / "x.mcap"))  # type: ignore[arg-type]
    sink = McapSink(rec.s)
    key = "swarm/demo/r0/pose"
    rec._write(sink, key, encode(Pose(robot="r0", t=1.0, seq=2**40, x=0.0, y=0.0, theta=0.0)), time.time_ns())
    rec._write(sink, key, encode(Pose(robot="r0", t=1e300, seq=1, x=0.0, y=0.0, theta=0.0)), time.time_ns())
    rec._write(sink, key, encode(Pose(robot="r0", t=2.0, seq=2, x=0.0, y=0.0, theta=0.0)), time.time_ns())
    rec._write(sink, "swarm/demo/r0/pose", b"\xc1", time.time_ns())
    sink.close()
    assert rec.rejections.by_reason() == {"unrecordable": 2, "malformed": 1}
    assert [r.sequence for r in read_records(tmp_path / "x.mcap") if r.topic == key] == [2]


def test_analyze_explains_unaligned_poses(tmp_path: Path) -> None:
    from schemas.codec import encode
    from schemas.messages import Pose
    from services.cli import main
    from services.record.recorder import McapSink

    rec = Recorder(None, RecorderSettings(out=tmp_path / "u.mcap"))  # type: ignore[arg-type]
    sink = McapSink(rec.s)
    for i, r in enumerate(("r0", "r1")):
        rec._write(sink, f"swarm/demo/{r}/pose", encode(Pose(robot=r, t=0.1 * i + 0.05, seq=0, x=0.0, y=0.0, theta=0.0, source="tracker")), time.time_ns())
    sink.close()
    assert main(["analyze", str(tmp_path / "u.mcap"), "--out", str(tmp_path / "a")]) == 2


# ------------------------------------------------------------------ replay's refusals (found by a hostile operator)

SWARM_CLI = [sys.executable, "-m", "services.cli"]


def test_replay_onto_a_live_swarm_is_refused_unless_asked_for(recorded, procs) -> None:  # type: ignore[no-untyped-def]
    """`swarm replay` of a recording onto the swarm of a running `swarm sim` once ended with both saying `run
    complete`, every rate doubled and the final RMSE 0.336 m instead of 0.074 m. Now it refuses (exit 2) while the
    recorded swarm's own publishers of those keys are alive, naming them; keys nobody live publishes replay;
    --onto-live replays with a warning."""
    out, _ = recorded
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM_CLI, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    bus = ["--connect", endpoint, "--mode", "client", "--as-fast-as-possible"]
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.liveliness().declare_token("swarm/demo/world/alive/simulator"):
        p = subprocess.run([*SWARM_CLI, "replay", str(out / "run.mcap"), *bus], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stdout + p.stderr
        assert "live publishers (swarm/demo/world/alive/simulator)" in p.stderr and "--onto-live" in p.stderr, p.stderr
        p = subprocess.run([*SWARM_CLI, "replay", str(out / "run.mcap"), *bus, "--key", "swarm/demo/*/belief"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and "replayed" in p.stdout, p.stdout + p.stderr  # beliefs: the agents', and none is alive
        p = subprocess.run([*SWARM_CLI, "replay", str(out / "run.mcap"), *bus, "--onto-live"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and "warning: replaying onto live publishers" in p.stderr, p.stdout + p.stderr


def test_replay_loop_over_nothing_and_absurd_speeds_end_with_one_line(recorded, procs) -> None:  # type: ignore[no-untyped-def]
    """`swarm replay --loop --key 'swarm/nothere/**'` spun at 100 % CPU for ever; `--speed 1e-12` raised
    OverflowError. Now the loop ends after a pass that replayed nothing (exit 1, said), and a speed outside
    1e-3..1e6 is refused (exit 2)."""
    out, _ = recorded
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM_CLI, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    bus = ["--connect", endpoint, "--mode", "client"]
    p = subprocess.run([*SWARM_CLI, "replay", str(out / "run.mcap"), *bus, "--loop", "--key", "swarm/nothere/**"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "nothing replayed" in p.stderr, p.stdout + p.stderr
    for bad in ("1e-12", "1e300", "0"):
        p = subprocess.run([*SWARM_CLI, "replay", str(out / "run.mcap"), *bus, "--speed", bad], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "Traceback" not in p.stderr and "a time scale from 0.001 to 1e+06" in p.stderr, p.stderr


# ------------------------------------------------------------------ no recording lost (found by a hostile operator)


def test_a_split_recording_never_overwrites_a_series_and_an_idle_one_writes_no_empty_files(tmp_path: Path, procs) -> None:  # type: ignore[no-untyped-def]
    """`swarm record --split-duration 1 out/rec.mcap` silently overwrote an earlier run's rec_0000.mcap,
    rec_0001.mcap, ..., and an idle split recorder kept writing empty files. Now a series by that name refuses to
    start (exit 2, naming the file), and a file with no message in it is never closed for the next."""
    earlier = tmp_path / "rec_0000.mcap"
    earlier.write_bytes(b"an earlier run's recording")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM_CLI, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    bus = ["--connect", endpoint, "--mode", "client"]
    p = subprocess.run([*SWARM_CLI, "record", str(tmp_path / "rec.mcap"), "--split-duration", "1", *bus], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and f"({earlier}): a new series would overwrite them" in p.stderr, p.stderr
    assert earlier.read_bytes() == b"an earlier run's recording"
    rec = procs.start([*SWARM_CLI, "record", str(tmp_path / "idle.mcap"), "--split-duration", "0.3", *bus])
    rec.wait_for_line("recording", timeout=30)
    time.sleep(2.0)  # idle for six split periods
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=20) == 0, rec.output()
    files = sorted(tmp_path.glob("idle_*.mcap"))
    assert [f.name for f in files] == ["idle_0000.mcap"], files


@pytest.mark.skipif(os.geteuid() != 0, reason="mounts a 1 MiB tmpfs: needs root (CI runs as root)")
def test_a_full_disk_ends_the_recording_with_the_count_and_the_way_back(tmp_path: Path, procs) -> None:  # type: ignore[no-untyped-def]
    """`swarm record` on a full filesystem ended with two chained `OSError: [Errno 28]` tracebacks, no stats, no
    hint that --recover gets the flushed part back. Now: the counts, one RECORDING FAILED line naming the errno and
    `swarm record --recover`, exit 1; and --recover does get the flushed messages back."""
    from schemas.codec import encode
    from schemas.messages import Pose

    disk = tmp_path / "small"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], check=True)
    try:
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        procs.start([*SWARM_CLI, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
        rec = procs.start([*SWARM_CLI, "record", str(disk / "full.mcap"), "--chunk-seconds", "0.1", "--connect", endpoint, "--mode", "client"])
        rec.wait_for_line("recording", timeout=30)
        rng = np.random.default_rng(0)
        with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s:
            pub = s.declare_publisher("swarm/demo/r0/pose", congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until_matched(pub)
            seq = 0
            t_end = time.monotonic() + 60.0
            while rec.poll() is None and time.monotonic() < t_end:  # random poses compress badly: the disk fills
                for _ in range(200):
                    x, y, th = rng.uniform(-1, 1, 3)
                    pub.put(encode(Pose(robot="r0", t=seq * 0.001, seq=seq, x=float(x), y=float(y), theta=float(th))))
                    seq += 1
                time.sleep(0.01)
        if rec.poll() is None:  # the recorder noticed nothing yet: stop it (its closing write fails on the full disk)
            rec.send_signal(signal.SIGINT)
        rc = rec.wait(timeout=30)
        out = rec.output()
        print(f"\n[full disk] sent {seq}; exit {rc}; {[ln for ln in out.splitlines() if 'recorded' in ln or 'FAILED' in ln]}")
        assert rc == 1, out
        assert "Traceback" not in out, out
        assert "RECORDING FAILED" in out and "No space left on device" in out and f"swarm record --recover {disk / 'full.mcap'}" in out, out
        assert re.search(r"recorded \d+ messages on", out), out
        fixed = tmp_path / "fixed.mcap"
        r = subprocess.run([*SWARM_CLI, "record", "--recover", str(disk / "full.mcap"), str(fixed)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        seqs = [rr.sequence for rr in read_records(fixed) if rr.topic != "/tf"]
        assert len(seqs) > 1000 and seqs == list(range(len(seqs))), (len(seqs), seqs[:5])
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_analyze_says_what_the_recording_lost(tmp_path: Path) -> None:
    """Found by a hostile operator: a recorder counted 235 gaps per channel over a 15 s outage, and `swarm analyze`
    said nothing of the hole. Now it reports the recorder's sequence gaps and the longest time without poses (and
    summary.csv has both)."""
    from schemas.messages import Pose
    from services.record.recorder import McapSink, _json

    sink = McapSink(RecorderSettings(out=tmp_path / "hole.mcap"))
    seq = 0
    for k in range(400):  # 2 robots at 15.6 Hz; between 10 s and 25 s nothing reached the recorder
        t = k * 0.064
        if 10.0 < t < 25.0:
            seq += 1  # published, never received: a sequence gap
            continue
        for r, x in (("r0", 0.0), ("r1", 1.0)):
            msg = Pose(robot=r, t=t, seq=seq, x=x, y=0.0, theta=0.0)
            sink.write(f"swarm/demo/{r}/pose", "pose", _json.encode(msg), int(t * 1e9) + 1, int(t * 1e9), seq)
        seq += 1
    sink.close()
    text = analyze_file(tmp_path / "hole.mcap", tmp_path / "a")
    print(text)
    lost = sum(1 for k in range(400) if 10.0 < k * 0.064 < 25.0)
    assert f"recording gaps: {2 * lost} messages never reached the recorder (sequence gaps) on 2 of 2 channels" in text, text
    assert re.search(r"recording hole: no pose for 15\.\d s \(from 9\.98 s to 25\.0\d s\)", text), text
    row = next(csv.DictReader(open(tmp_path / "a" / "summary.csv")))
    assert int(row["sequence_gaps"]) == 2 * lost and 14.9 < float(row["longest_hole_s"]) < 15.2, row


def test_analyze_and_refilter_leave_out_odd_messages_and_say_so(tmp_path: Path) -> None:
    """Found by a hostile operator: on a valid MCAP with odd messages (a pose without x, robot as a list, a JSON
    array, odom without robot, x null, non-JSON bytes) swarm analyze and refilter gave KeyError/TypeError or a
    misleading "--recover" hint; a robot field that contradicts the topic was believed; a duplicated channel doubled
    refilter's steps. Now each is left out, counted by reason and said; the run's own messages give the same result."""
    from mcap.writer import Writer

    from schemas.messages import Odometry, Pose, RangeBearing, Twist
    from services.offline.refilter import load_recording
    from services.record.mcap_io import schema_bytes, schema_name

    path = tmp_path / "odd.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {k: w.register_schema(schema_name(k), "jsonschema", schema_bytes(k)) for k in ("pose", "odom", "obs", "cmd_vel")}
        ch = {(r, k): w.register_channel(f"swarm/demo/{r}/{k}", "json", ids[k]) for r in ("r0", "r1") for k in ids}
        dup = w.register_channel("swarm/demo/r0/odom", "json", ids["odom"])  # a second channel of one topic
        enc = msgspec.json.encode
        for k in range(100):
            t = k * 0.064
            ns = int(t * 1e9)
            for i, r in enumerate(("r0", "r1")):
                w.add_message(ch[(r, "pose")], ns, enc(Pose(robot=r, t=t, seq=k, x=float(i), y=0.0, theta=0.0)), ns, k)
                odom = enc(Odometry(robot=r, t=t, seq=k, u=0.0, omega=0.0, x=0.0, y=0.0, theta=0.0, tick=k))
                w.add_message(ch[(r, "odom")], ns, odom, ns, k)
                if r == "r0":
                    w.add_message(dup, ns, odom, ns, k)
                w.add_message(ch[(r, "obs")], ns, enc(RangeBearing(robot=r, t=t, seq=k, readings=[], tick=k)), ns, k)
                w.add_message(ch[(r, "cmd_vel")], ns, enc(Twist(robot=r, t=t, seq=k, u=0.0, omega=0.0, tick=k)), ns, k)
        odd = [b'{"robot": "r0", "t": 1.0, "seq": 500, "y": 0.0, "theta": 0.0}', b'{"robot": ["r0"], "t": 1.0, "seq": 501, "x": 0, "y": 0, "theta": 0}',
               b"[1, 2, 3]", b'{"robot": "r0", "t": 1.0, "seq": 502, "x": null, "y": 0.0, "theta": 0.0}', b"\xff\xfe not json",
               b'{"robot": "r1", "t": 1.0, "seq": 503, "x": 50.0, "y": 0.0, "theta": 0.0}']  # fmt: skip  (the last: r1's pose on r0's topic)
        for j, data in enumerate(odd):
            w.add_message(ch[("r0", "pose")], 10**9 + j, data, 10**9, 500 + j)
        w.add_message(ch[("r0", "odom")], 10**9, b'{"t": 1.0, "seq": 9, "u": 0, "omega": 0, "x": 0, "y": 0, "theta": 0}', 10**9, 9)
        w.finish()
    text = analyze_file(path, tmp_path / "a")
    print(text)
    assert "left out 6 recorded messages: 4 invalid, 1 not-json, 1 robot-mismatch" in text, text
    assert "RMSE 1.000 -> 1.000 m" in text  # r1's pose of 50 m on r0's topic was not believed
    rec = load_recording(path)
    assert rec.rejected == {"duplicate": 100, "invalid": 5, "not-json": 1, "robot-mismatch": 1}, rec.rejected
    assert len(rec.odom["r0"]) == 100  # the duplicated channel does not double r0's steps
    p = subprocess.run([*SWARM_CLI, "refilter", str(path), "--controller", "basic", "--out", str(tmp_path / "re")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "left out 107 recorded messages: 100 duplicate, 5 invalid, 1 not-json, 1 robot-mismatch" in p.stdout and "Traceback" not in p.stderr, p.stdout + p.stderr
