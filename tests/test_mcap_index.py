"""The recorder's chunk indexes wait on disk, not in memory: the same file, bytes for bytes, with a
recorder whose memory does not grow with the recording (the 256-robot soak's recorder grew by
~25 MiB a minute from the ``mcap`` writer's index objects)."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from services.record import mcap_io
from services.record.mcap_io import SpilledChunkIndexes, read_records, spill_chunk_indexes


def _write(path: Path, channels: int, chunks: int, spill: bool, measure: bool = False) -> tuple[int, SpilledChunkIndexes | None]:
    """A recording of ``chunks`` chunks, each with a message on every channel; (bytes traced as still held
    just before ``finish()`` when ``measure``, else 0; the spill)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1 << 30, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        w.start(profile="", library="test")
        spilled = spill_chunk_indexes(w, path.parent) if spill else None
        schema = w.register_schema("s", "jsonschema", b"{}")
        ids = [w.register_channel(f"swarm/t/r{i}/pose", "json", schema) for i in range(channels)]
        w.flush()  # the channels' records out of the way: what is held after this is the index
        if measure:
            gc.collect()
            tracemalloc.start()
            base = tracemalloc.get_traced_memory()[0]
        for c in range(chunks):
            for i, cid in enumerate(ids):
                w.add_message(cid, log_time=c * 10_000 + i, data=b'{"x":1}', publish_time=c * 10_000 + i, sequence=c)
            w.flush()  # one chunk, as the recorder closes one every chunk_seconds
        held = 0
        if measure:
            gc.collect()
            held = tracemalloc.get_traced_memory()[0] - base
            tracemalloc.stop()
        w.finish()
        if spilled is not None:
            spilled.close()
    return held, spilled


def test_a_spilled_index_writes_the_same_bytes_as_the_writers_own(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, none = _write(tmp_path / "a" / "plain.mcap", channels=300, chunks=25, spill=False)
    _, spilled = _write(tmp_path / "b" / "plain.mcap", channels=300, chunks=25, spill=True)
    assert none is None and spilled is not None and spilled.count == 25
    a, b = (tmp_path / "a" / "plain.mcap").read_bytes(), (tmp_path / "b" / "plain.mcap").read_bytes()
    assert a == b
    with open(tmp_path / "b" / "plain.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 25
    assert all(len(ci.message_index_offsets) == 300 for ci in summary.chunk_indexes)
    assert sum(1 for _ in read_records(tmp_path / "b" / "plain.mcap")) == 300 * 25
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["plain.mcap"], "the spill leaves no file behind"


def test_a_spilled_index_is_not_held_in_memory(tmp_path: Path) -> None:
    """1 300 channels (a 256-robot swarm's) and 20 chunks: the writer's own index holds megabytes, the spill
    almost nothing (the bound: what does not grow with the chunks)."""
    plain, _ = _write(tmp_path / "plain.mcap", channels=1300, chunks=20, spill=False, measure=True)
    spilled, s = _write(tmp_path / "spilled.mcap", channels=1300, chunks=20, spill=True, measure=True)
    print(f"held before finish: writer's index {plain / 2**20:.2f} MiB, spilled {spilled / 2**20:.3f} MiB ({s.bytes if s else 0} bytes on disk)")
    assert plain > 1 << 20, "the writer's own index should hold megabytes here (else this test measures nothing)"
    assert spilled < 256 << 10
    assert (tmp_path / "plain.mcap").read_bytes() == (tmp_path / "spilled.mcap").read_bytes()


def test_a_writer_that_is_not_the_expected_one_is_left_as_it_is(tmp_path: Path, caplog, monkeypatch) -> None:
    """A future ``mcap`` that keeps its index elsewhere: nothing replaced, said (once per process)."""
    monkeypatch.setattr(mcap_io, "_spill_refused", False)
    with open(tmp_path / "x.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        w._Writer__chunk_indices = ()  # type: ignore[attr-defined]  # not the list 1.x keeps
        assert spill_chunk_indexes(w, tmp_path) is None
        assert w._Writer__chunk_indices == ()  # type: ignore[attr-defined]
    assert "kept in memory" in caplog.text
