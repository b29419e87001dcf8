"""The sans-IO SwisTrack NMEA parser, on the real 2009 capture, corrupted copies of it and random streams."""

from __future__ import annotations

import random
from itertools import pairwise
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.real.protocols.swistrack import (
    COUNTERS,
    LAYOUTS,
    MAX_LINE,
    Frame,
    NmeaParser,
    Particle,
    encode_line,
    subscribe_command,
)

CAPTURE = Path(__file__).resolve().parent / "data" / "swistrack" / "swistrackplus-2009-04-16.nmea"  # provenance: its README.md
STOP = b"$STEP_STOP*55\r\n"


def capture() -> bytes:
    """The capture as recorded (CRLF endings; the recording stops before frame 36's $STEP_STOP)."""
    return CAPTURE.read_bytes()


def capture_closed() -> bytes:
    """The capture with frame 36's missing $STEP_STOP appended."""
    return capture() + STOP


def parse(data: bytes, layout: str = "2011", chunks: list[int] | None = None) -> tuple[list[Frame], dict[str, int]]:
    """Feed ``data`` whole, or cut at the (sorted) offsets in ``chunks``."""
    p = NmeaParser(layout)
    out: list[Frame] = []
    cuts = [0, *(chunks or []), len(data)]
    for a, b in pairwise(cuts):
        out += p.feed(data[a:b])
    return out, p.stats


def hand_xor(body: bytes) -> int:
    x = 0
    for b in body:
        x ^= b
    return x


# --- the real capture -----------------------------------------------------------------------------------------


def test_capture_as_recorded_leaves_last_frame_open():
    p = NmeaParser()
    frames = p.feed(capture())
    assert [f.number for f in frames] == list(range(1, 36))
    assert p.stats["lines"] == 217
    assert p.stats["frames"] == 35
    # Frame 36 is still waiting for its STEP_STOP: it comes with one, and a disconnect discards it.
    (last,) = p.feed(STOP)
    assert last.number == 36 and len(last.particles) == 3
    p2 = NmeaParser()
    p2.feed(capture())
    p2.reset()
    assert p2.stats["cut_frames"] == 1 and p2.stats["frames"] == 35


def test_capture_frames_and_stats():
    frames, stats = parse(capture_closed())
    assert [f.number for f in frames] == list(range(1, 37))
    for f in frames:
        assert len(f.particles) == 3
        assert {q.id for q in f.particles} == {8, 11, 12}
        assert all(q.area is None and q.compactness is None for q in f.particles)
    assert stats == {
        "lines": 218,
        "frames": 36,
        "bad_checksum": 0,
        "malformed": 0,
        "overlong": 0,
        "unknown": 0,
        "cut_frames": 0,
        "noise_bytes": 0,
    }


def test_capture_first_frame_matches_file_text():
    # An independent reading of the file's first frame: split the text by hand.
    lines = capture().decode("ascii").splitlines()
    start = lines.index("$STEP_START*0D")
    stop = lines.index("$STEP_STOP*55")
    expected = []
    for line in lines[start + 1 : stop]:
        fields = line[1 : line.index("*")].split(",")
        if fields[0] == "FRAMENUMBER":
            number = int(fields[1])
        else:
            assert fields[0] == "PARTICLE"
            expected.append((int(fields[1]), *map(float, fields[2:])))
    frames, _ = parse(capture())
    first = frames[0]
    assert first.number == number == 1
    got = [(q.id, q.x_img, q.y_img, q.theta_img, q.x_world, q.y_world) for q in first.particles]
    assert got == expected
    assert got[0] == (8, 2343.576416, 1965.618530, 1.535890, 5607.598145, 1475.603027)


def test_capture_any_split_same_frames():
    data = capture_closed()
    whole = parse(data)
    by_line = NmeaParser()
    frames = [f for line in data.splitlines(keepends=True) for f in by_line.feed(line)]
    assert (frames, by_line.stats) == whole
    by_byte = NmeaParser()
    frames = [f for k in range(len(data)) for f in by_byte.feed(data[k : k + 1])]
    assert (frames, by_byte.stats) == whole
    rnd = random.Random(2009)
    for _ in range(50):
        cuts = sorted(rnd.sample(range(1, len(data)), rnd.randint(1, 60)))
        assert parse(data, chunks=cuts) == whole


def test_capture_lf_and_crlf_same():
    crlf = capture_closed()
    assert crlf.count(b"\r\n") == 218  # the file is CRLF (not LF as once noted)
    lf = crlf.replace(b"\r\n", b"\n")
    assert parse(lf) == parse(crlf)
    assert parse(lf)[1]["noise_bytes"] == 0


# --- a corrupted copy -----------------------------------------------------------------------------------------


def corrupted() -> tuple[bytes, dict[int, set[int]], dict[str, int]]:
    """The closed capture with damage. Returns the stream, {frame number: ids whose particle line is
    destroyed}, and the counts the damage must produce."""
    frames: list[list[bytes]] = []
    preamble: list[bytes] = []
    for line in capture_closed().splitlines(keepends=True):
        if line.startswith(b"$STEP_START"):
            frames.append([])
        (frames[-1] if frames else preamble).append(line)

    def particle_index(frame: list[bytes], pid: int) -> int:
        return next(k for k, ln in enumerate(frame) if ln.startswith(b"$PARTICLE,%d," % pid))

    lost: dict[int, set[int]] = {}
    garbage = b"\x00\xff\x13 binary\xfe\x80\r\n\n"  # no '$': all noise
    noise = 0

    # Flipped checksum digits (case changes keep a valid hex digit, so flip the value instead).
    for num, pid in ((3, 11), (10, 8), (33, 12)):
        fr = frames[num - 1]
        k = particle_index(fr, pid)
        line = fr[k]
        star = line.index(b"*")
        digit = line[star + 2 : star + 3]
        flipped = b"0" if digit != b"0" else b"1"
        fr[k] = line[: star + 2] + flipped + line[star + 3 :]
        lost.setdefault(num, set()).add(pid)
    # Truncated with its newline kept (no checksum left: 4 fields, wrong count) ...
    fr = frames[4]
    k = particle_index(fr, 12)
    fr[k] = fr[k][:22] + b"\r\n"
    lost.setdefault(5, set()).add(12)
    # ... and truncated without it (the next line's '$' cuts it short).
    fr = frames[19]
    k = particle_index(fr, 11)
    fr[k] = fr[k][:30]
    lost.setdefault(20, set()).add(11)
    # Binary garbage between lines inside frames and between frames (noise).
    frames[6].insert(2, garbage)
    frames[14].append(garbage)
    noise += 2 * len(garbage)
    # Binary bytes inside messages: one with a correct checksum over them, one without a checksum.
    body = b"PARTICLE,8,1.0,\x00\xff,3.0,4.0,5.0"
    frames[24].insert(2, b"$%s*%02X\r\n" % (body, hand_xor(body)))
    frames[25].insert(2, b"$PARTICLE,8,\xe9\x00,2.0,3.0,4.0,5.0\r\n")
    # Over-long lines: between frames (printable), inside a frame (binary, no '$' or '\n').
    frames[11].append(b"$" + b"A" * 2000 + b"\r\n")
    frames[29].insert(3, b"$PARTICLE," + bytes(range(0x80, 0x100)) * 8 + b"\n")
    # Unknown messages between and inside frames, with and without checksums; known ones ignored.
    frames[16].append(encode_line("HELLO", 1, 2))
    frames[17].insert(2, b"$WHATEVER\r\n")
    frames[18].insert(2, encode_line("MARK"))
    frames[18].insert(3, encode_line("STATS_TIMING", 12.5))
    frames[18].append(encode_line("TRIGGER_STOP"))

    data = b"".join(preamble + [ln for fr in frames for ln in fr])
    expected = {"bad_checksum": 3, "malformed": 4, "overlong": 2, "unknown": 2, "noise_bytes": noise, "cut_frames": 0}
    return data, lost, expected


def test_corrupted_capture_keeps_good_frames_and_counts_bad_lines():
    clean, _ = parse(capture_closed())
    data, lost, expected = corrupted()
    frames, stats = parse(data)
    assert len(frames) == 36
    for good, got in zip(clean, frames):
        want = tuple(q for q in good.particles if q.id not in lost.get(good.number, set()))
        assert got == Frame(good.number, want)
    assert {k: stats[k] for k in expected} == expected
    assert stats["frames"] == 36
    # Every line is counted once: the 218 of the clean capture (5 of them damaged in place), and the 9
    # inserted: 2 binary messages, 2 over-long lines, 2 unknown and 3 ignored known messages.
    assert stats["lines"] == 218 + 2 + 2 + 2 + 3
    # ... whatever the split.
    rnd = random.Random(7)
    for _ in range(20):
        cuts = sorted(rnd.sample(range(1, len(data)), 40))
        assert parse(data, chunks=cuts) == (frames, stats)


def test_lost_step_stop_cuts_frame():
    data = capture_closed().replace(b"$STEP_STOP*55\r\n", b"", 1)  # frame 1 never closes
    frames, stats = parse(data)
    assert [f.number for f in frames] == list(range(2, 37))
    assert stats["cut_frames"] == 1 and stats["malformed"] == 0


# --- reset ----------------------------------------------------------------------------------------------------


def test_reset_mid_frame_discards_it_and_next_frame_parses():
    data = capture_closed()
    second = data.index(b"$STEP_START", data.index(b"$STEP_START") + 1)
    cut = data.index(b"$PARTICLE,11", second) + 17  # mid-line inside frame 2
    p = NmeaParser()
    assert [f.number for f in p.feed(data[:cut])] == [1]
    p.reset()
    assert p.stats["cut_frames"] == 1
    rest = data[data.index(b"$STEP_START", cut) :]
    frames = p.feed(rest)
    assert [f.number for f in frames] == list(range(3, 37))
    assert all(len(f.particles) == 3 for f in frames)
    assert p.stats["malformed"] == 0  # the partial line was dropped, not glued to the next one
    p.reset()
    assert p.stats["cut_frames"] == 1  # nothing open: nothing cut


def test_reset_drops_partial_line():
    p = NmeaParser()
    p.feed(b"$STEP_START*0D\n$PARTICLE,8,1,2")
    p.reset()
    assert p.feed(b",3,4,5\n$STEP_START\n$STEP_STOP\n") == [Frame(None, ())]
    assert p.stats["noise_bytes"] == len(b",3,4,5\n")


# --- layouts, framing rules -----------------------------------------------------------------------------------


def test_unknown_layout():
    with pytest.raises(ValueError):
        NmeaParser("2015")
    assert LAYOUTS == ("2011", "2022")


def test_stats_all_present_from_start():
    assert NmeaParser().stats == {k: 0 for k in COUNTERS}
    assert set(COUNTERS) == {"lines", "frames", "bad_checksum", "malformed", "overlong", "unknown", "cut_frames", "noise_bytes"}


def test_2022_layout():
    data = (
        encode_line("STEP_START")
        + encode_line("FRAMENUMBER", 7)
        + encode_line("PARTICLE", 3, "10.5", "20.25", "0.1", "0.2", "345.0", "-1.25", "0.75")
        + encode_line("PARTICLE", -1, "1", "2", "3", "4", "5", "6", "7")
        + encode_line("PARTICLE", 3, "10.5", "20.25", "1.5", "0.1", "0.2")  # 2011 fields: malformed here
        + encode_line("STEP_STOP")
    )
    frames, stats = parse(data, "2022")
    assert frames == [
        Frame(7, (Particle(3, 10.5, 20.25, -1.25, 0.1, 0.2, 345.0, 0.75), Particle(-1, 1, 2, 6, 3, 4, 5, 7)))
    ]
    assert stats["malformed"] == 1
    # The real (2011) capture read as 2022: every particle line has the wrong field count.
    frames, stats = parse(capture_closed(), "2022")
    assert len(frames) == 36 and all(f.particles == () for f in frames)
    assert stats["malformed"] == 108


def test_checksum_optional_and_case_insensitive():
    body = b"PARTICLE,5,1.0,2.0,3.0,4.0,5.0"
    hh = b"%02x" % hand_xor(body)
    assert hh != hh.upper()  # this body's checksum has a letter, so case matters to the test
    data = b"$STEP_START\n$%s*%s\n$%s*%s\r\n$%s\n$STEP_STOP\n" % (body, hh, body, hh.upper(), body)
    (frame,), stats = parse(data)
    assert len(frame.particles) == 3 and frame.number is None
    assert stats["bad_checksum"] == stats["malformed"] == 0


def test_bad_checksum_syntax_is_malformed():
    frames, stats = parse(b"$STEP_START*0D\n$STEP_STOP*5\n$STEP_STOP*5G\n$STEP_STOP*055\n$STEP_STOP*\n")
    assert frames == [] and stats["malformed"] == 4 and stats["bad_checksum"] == 0


def test_bad_numbers_are_malformed_frame_kept():
    bad = ["nan", "inf", "-inf", "1e999", "", " 1.0", "1_0", "0x10", "1.0.0", "infinity", "١"]
    lines = [b"$STEP_START\n", b"$FRAMENUMBER,4\n", b"$PARTICLE,8,1,2,3,4,5\n"]
    for v in bad:
        lines.append(f"$PARTICLE,8,1,{v},3,4,5\n".encode())
    lines += [b"$PARTICLE,8.0,1,2,3,4,5\n", b"$PARTICLE,8,1,2,3,4\n", b"$PARTICLE,8,1,2,3,4,5,6\n"]
    lines += [b"$FRAMENUMBER,x\n", b"$FRAMENUMBER,1.0\n", b"$FRAMENUMBER\n", b"$FRAMENUMBER,1,2\n"]
    lines += [b"$PARTICLE,9,-1.5,+2,.5,4.,1e-3\n", b"$STEP_STOP\n"]
    frames, stats = parse(b"".join(lines))
    assert frames == [Frame(4, (Particle(8, 1, 2, 3, 4, 5), Particle(9, -1.5, 2, 0.5, 4, 0.001)))]
    assert stats["malformed"] == len(bad) + 3 + 4


def test_step_messages_outside_frame_are_malformed():
    frames, stats = parse(b"$PARTICLE,8,1,2,3,4,5\n$FRAMENUMBER,3\n$STEP_STOP\n$STEP_START\n$STEP_STOP\n")
    assert frames == [Frame(None, ())]
    assert stats["malformed"] == 3 and stats["frames"] == 1


def test_dollar_mid_line_starts_new_message():
    frames, stats = parse(b"$STEP_START\n$PARTICLE,8,1,2$PARTICLE,8,1,2,3,4,5\n$STEP_ST$STEP_STOP\n")
    assert frames == [Frame(None, (Particle(8, 1, 2, 3, 4, 5),))]
    assert stats["malformed"] == 2 and stats["lines"] == 5


def test_noise_outside_messages_counted():
    frames, stats = parse(b"hello\r\n$STEP_START\n\n\x00\x01$STEP_STOP\ntrailing")
    assert frames == [Frame(None, ())]
    assert stats["noise_bytes"] == len(b"hello\r\n") + 3 + len(b"trailing")


def test_unknown_and_ignored_commands():
    lines = [b"$START,Thu 16 Apr 2009 13:22:36 BST\n", b"$STOP,x\n", b"$TRIGGER_START\n", b"$TRIGGER_STOP\n"]
    lines += [b"$STATS_FOO,1,2\n", b"$MARK\n", b"$FOO\n", b"$step_start\n", b"$SUBSCRIBE,PARTICLE\n", b"$\n", b"$,1\n"]
    _, stats = parse(b"".join(lines))
    assert stats["unknown"] == 3 and stats["malformed"] == 2 and stats["lines"] == 11


def test_line_length_limit():
    ok = b"MARK," + b"x" * (MAX_LINE - 5)
    assert len(ok) == MAX_LINE
    for ending in (b"\n", b"\r\n"):
        _, stats = parse(b"$" + ok + ending)
        assert stats["overlong"] == 0 and stats["lines"] == 1 and stats["malformed"] == 0
        _, stats = parse(b"$" + ok + b"x" + ending)
        assert stats["overlong"] == 1 and stats["lines"] == 1


def test_overlong_discarded_until_newline_with_bounded_buffer():
    p = NmeaParser()
    p.feed(b"$STEP_START\n$PARTICLE,")
    for _ in range(1000):  # 1 MB without a newline
        assert p.feed(b"9" * 1000) == []
        assert p._buf is None or len(p._buf) <= MAX_LINE + 1
    # A '$' inside the over-long line is part of it (discarded), the line after it is read again.
    assert p.feed(b"$STEP_STOP\n$STEP_STOP\n") == [Frame(None, ())]
    assert p.stats["overlong"] == 1 and p.stats["malformed"] == 0 and p.stats["lines"] == 3


def test_memoryview_and_bytearray_accepted():
    data = capture_closed()
    assert parse(data)[0] == NmeaParser().feed(bytearray(data)) == NmeaParser().feed(memoryview(data))


# --- encode_line ----------------------------------------------------------------------------------------------


def test_encode_line_matches_server_checksums():
    # Lines from the capture and from the protocol notes, rebuilt.
    assert encode_line("STEP_START") == b"$STEP_START*0D\r\n"
    assert encode_line("STEP_STOP") == b"$STEP_STOP*55\r\n"
    assert encode_line("FRAMENUMBER", 1) == b"$FRAMENUMBER,1*43\r\n"
    assert encode_line("PARTICLE", 8, "2343.576416", "1965.618530", "1.535890", "5607.598145", "1475.603027") == (
        b"$PARTICLE,8,2343.576416,1965.618530,1.535890,5607.598145,1475.603027*35\r\n"
    )


def test_encode_line_hand_xor_and_round_trip():
    line = encode_line("PARTICLE", 12, 1.25, -3.0, 0.1, 1e-7, 12345.678)
    body = line[1 : line.index(b"*")]
    assert line.endswith(b"*%02X\r\n" % hand_xor(body))
    assert body == b"PARTICLE,12,1.25,-3.0,0.1,1e-07,12345.678"
    (frame,), stats = parse(encode_line("STEP_START") + encode_line("FRAMENUMBER", 9) + line + encode_line("STEP_STOP"))
    assert frame == Frame(9, (Particle(12, 1.25, -3.0, 0.1, 1e-7, 12345.678),))
    assert stats["lines"] == 4 and stats["bad_checksum"] == stats["malformed"] == 0


def test_encode_line_formats_and_refusals():
    assert encode_line("RUN", True) == b"$RUN,true*%02X\r\n" % hand_xor(b"RUN,true")
    assert encode_line("RUN", False).startswith(b"$RUN,false*")
    for cmd, args in (("", ()), ("A,B", ()), ("X", ("a*b",)), ("X", ("$",)), ("X", ("é",)), ("X", ("a\nb",))):
        with pytest.raises(ValueError):
            encode_line(cmd, *args)


def test_subscribe_command():
    line = subscribe_command()
    assert line.startswith(b"$SUBSCRIBE,STEP_START,FRAMENUMBER,PARTICLE,STEP_STOP*")
    assert line == b"$SUBSCRIBE,STEP_START,FRAMENUMBER,PARTICLE,STEP_STOP*%02X\r\n" % hand_xor(line[1:-5])


# --- properties -----------------------------------------------------------------------------------------------

TOKENS = [
    b"$", b"*", b",", b"\r", b"\n", b"\r\n", b"\x00", b"\xff", b"0D", b"55", b"nan", b"-1", b"1.5",
    b"STEP_START", b"STEP_STOP", b"FRAMENUMBER", b"PARTICLE", b"MARK", b"STATS_X",
    b"$STEP_START*0D\r\n", b"$STEP_STOP*55\r\n", b"$FRAMENUMBER,1*43\r\n", b"$PARTICLE,8,1,2,3,4,5\n",
    b"A" * 700,
]  # fmt: skip
streams = st.lists(st.one_of(st.binary(max_size=40), st.sampled_from(TOKENS)), max_size=40).map(b"".join)


def split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    bounds = [0, *points, len(data)]
    return [data[a:b] for a, b in pairwise(bounds)]


@settings(max_examples=200, deadline=None)
@given(data=streams, cuts=st.lists(st.integers(min_value=0, max_value=10**6), max_size=12), layout=st.sampled_from(LAYOUTS))
def test_any_bytes_any_split_never_raises(data, cuts, layout):
    p = NmeaParser(layout)
    frames = [f for chunk in split(data, cuts) for f in p.feed(chunk)]
    assert all(isinstance(f, Frame) and all(isinstance(q, Particle) for q in f.particles) for f in frames)
    assert set(p.stats) == set(COUNTERS) and all(v >= 0 for v in p.stats.values())
    assert p._buf is None or len(p._buf) <= MAX_LINE + 1
    # The split never matters, even for garbage.
    assert (frames, p.stats) == parse(data, layout)


finite = st.floats(allow_nan=False, allow_infinity=False)
particles = st.builds(Particle, st.integers(-1, 10**6), finite, finite, finite, finite, finite)
random_frames = st.lists(
    st.builds(Frame, st.one_of(st.none(), st.integers(0, 2**40)), st.lists(particles, max_size=5).map(tuple)),
    max_size=8,
)


def encode_frames(frames: list[Frame]) -> bytes:
    out = []
    for f in frames:
        out.append(encode_line("STEP_START"))
        if f.number is not None:
            out.append(encode_line("FRAMENUMBER", f.number))
        for q in f.particles:
            out.append(encode_line("PARTICLE", q.id, q.x_img, q.y_img, q.theta_img, q.x_world, q.y_world))
        out.append(encode_line("STEP_STOP"))
    return b"".join(out)


@settings(max_examples=200, deadline=None)
@given(frames=random_frames, cuts=st.lists(st.integers(min_value=0, max_value=10**6), max_size=20))
def test_valid_stream_split_anywhere_parses_as_whole(frames, cuts):
    data = encode_frames(frames)
    whole = parse(data)
    assert whole[0] == frames  # floats written with repr parse back exactly
    assert whole[1]["frames"] == len(frames)
    assert sum(whole[1][k] for k in ("bad_checksum", "malformed", "overlong", "unknown", "cut_frames", "noise_bytes")) == 0
    p = NmeaParser()
    got = [f for chunk in split(data, cuts) for f in p.feed(chunk)]
    assert (got, p.stats) == whole
