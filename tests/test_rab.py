"""The range-and-bearing board: the sans-IO parser on hand-made and random streams, and the gateway's
``--rab`` link on real sockets and a real bus (router + sessions on 127.0.0.1, no scouting)."""

from __future__ import annotations

import math
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import pairwise

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.codec import CODECS, Rejections
from schemas.messages import RangeBearing
from services.cli import main
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.config.settings import convert
from services.real.fakes.khepera import FakeKhepera, FakeKheperaSettings
from services.real.gateways.khepera import Gateway, GatewaySettings
from services.real.protocols.swistrack import encode_line
from services.real.protocols.rab import COUNTERS, MAX_LINE, BoardReading, RabParser
from waiting import running, wait_for

SWARM = [sys.executable, "-m", "services.cli"]
DROPS = ("bad_checksum", "malformed", "overlong", "unknown")  # every line is a reading or exactly one of these


def parse(data: bytes, cuts: list[int] | None = None) -> tuple[list[BoardReading], dict[str, int]]:
    """Feed ``data`` whole, or cut at the (sorted) offsets in ``cuts``."""
    p = RabParser()
    out: list[BoardReading] = []
    for a, b in pairwise([0, *(cuts or []), len(data)]):
        out += p.feed(data[a:b])
    return out, p.stats


def line(board_id: object, rng: object, bearing: object, end: bytes = b"\n") -> bytes:
    """A board line as the toolbox prints it (no checksum)."""
    return b"$RELATIVEPOSITION,%s,%s,%s%s" % (str(board_id).encode(), str(rng).encode(), str(bearing).encode(), end)


def accounted(stats: dict[str, int]) -> bool:
    return stats["lines"] == stats["readings"] + sum(stats[k] for k in DROPS)


# --- the parser -----------------------------------------------------------------------------------------------


def test_stats_all_present_from_start() -> None:
    assert RabParser().stats == {k: 0 for k in COUNTERS}
    assert set(COUNTERS) == {"lines", "readings", "bad_checksum", "malformed", "overlong", "unknown", "noise_bytes"}


def test_valid_lines_lf_crlf_and_checksums() -> None:
    data = (
        line(3, "0.520000", "1.250000")
        + line(4, "1.8", "-2.5", b"\r\n")
        + encode_line("RELATIVEPOSITION", 7, "0.25", "0.0")  # '*HH' upper case, CRLF
        + encode_line("RELATIVEPOSITION", 8, "2", "-1.5").lower().replace(b"relativeposition", b"RELATIVEPOSITION")  # '*2c' 
        + line(0, "0", "+1e-3")
        + line(31, ".5", "3.")
    )
    readings, stats = parse(data)
    assert readings == [
        BoardReading(3, 0.52, 1.25),
        BoardReading(4, 1.8, -2.5),
        BoardReading(7, 0.25, 0.0),
        BoardReading(8, 2.0, -1.5),
        BoardReading(0, 0.0, 0.001),
        BoardReading(31, 0.5, 3.0),
    ]
    assert stats == {"lines": 6, "readings": 6, "bad_checksum": 0, "malformed": 0, "overlong": 0, "unknown": 0, "noise_bytes": 0}


def test_bearing_wrapped_to_half_open_interval() -> None:
    cases = [(3.5, 3.5 - 2 * math.pi), (-4.0, -4.0 + 2 * math.pi), (math.pi, math.pi), (-math.pi, math.pi), (7.0, 7.0 - 2 * math.pi)]
    readings, _ = parse(b"".join(line(1, 1.0, repr(b)) for b, _ in cases))
    for r, (_, want) in zip(readings, cases, strict=True):
        assert r.bearing == pytest.approx(want, abs=1e-12)
        assert -math.pi < r.bearing <= math.pi


def test_bad_checksum_and_bad_checksum_syntax() -> None:
    good = encode_line("RELATIVEPOSITION", 3, "0.5", "0.1")
    star = good.index(b"*")
    flipped = good[: star + 1] + (b"00" if good[star + 1 : star + 3] != b"00" else b"01") + good[star + 3 :]
    damaged = good.replace(b"0.5", b"0.6")  # a digit changed in transit, the checksum kept
    readings, stats = parse(flipped + damaged + b"$RELATIVEPOSITION,3,0.5,0.1*5\n$RELATIVEPOSITION,3,0.5,0.1*5G\n$X*\n$X*123\n")
    assert readings == []
    assert stats["bad_checksum"] == 2 and stats["malformed"] == 4 and stats["lines"] == 6


def test_bad_numbers_and_fields_are_malformed() -> None:
    bad = [
        line(3, "nan", 0), line(3, "inf", 0), line(3, 1, "-inf"), line(3, "1e999", 0), line(3, 1, "1e999"),
        line(3, "-0.1", 0), line(32, 1, 0), line(-1, 1, 0), line("+3", 1, 0), line("3.0", 1, 0), line("", 1, 0),
        line(3, "", 0), line(3, " 1.0", 0), line(3, "1_0", 0), line(3, "0x10", 0), line(3, "1.0.0", 0), line(3, "infinity", 0),
        line("\u0663", 1, 0), b"$RELATIVEPOSITION,3,1\n", b"$RELATIVEPOSITION,3,1,0,0\n", b"$RELATIVEPOSITION\n",
        b"$RELATIVEPOSITION,3,1,\x00\n", b"$RELATIVEPOSITION,3,\xe9,0\n", b"$\n", b"$,3,1,0\n",
    ]  # fmt: skip
    readings, stats = parse(b"".join(bad) + line(3, "1.5", "-0.25"))
    assert readings == [BoardReading(3, 1.5, -0.25)]
    assert stats["malformed"] == len(bad) and stats["lines"] == len(bad) + 1 and accounted(stats)


def test_other_messages_are_unknown() -> None:
    readings, stats = parse(b"$HELLO,1\n" + encode_line("STEP_START") + b"$relativeposition,3,1,0\n$RELATIVEPOSITIONS,3,1,0\n")
    assert readings == [] and stats["unknown"] == 4 and stats["malformed"] == 0


def test_garbage_bytes_counted_and_lines_after_them_read() -> None:
    noise = b"\x00\xff\x13 binary\xfe\r\n\n"
    readings, stats = parse(noise + line(3, 1, 0) + noise + b"toolbox v1.0\r\n" + line(4, 2, 0) + b"tail")
    assert readings == [BoardReading(3, 1.0, 0.0), BoardReading(4, 2.0, 0.0)]
    assert stats["noise_bytes"] == 2 * len(noise) + len(b"toolbox v1.0\r\n") + len(b"tail")
    assert stats["lines"] == 2 and accounted(stats)


def test_dollar_mid_line_cuts_the_message() -> None:
    readings, stats = parse(b"$RELATIVEPOSITION,3,1.2$RELATIVEPOSITION,3,1.5,0.5\n")
    assert readings == [BoardReading(3, 1.5, 0.5)]
    assert stats["malformed"] == 1 and stats["lines"] == 2


def test_line_length_limit() -> None:
    ok = b"RELATIVEPOSITION,3,1." + b"0" * (MAX_LINE - 23) + b",0"
    assert len(ok) == MAX_LINE
    for ending in (b"\n", b"\r\n"):
        readings, stats = parse(b"$" + ok + ending)
        assert readings == [BoardReading(3, 1.0, 0.0)] and stats["overlong"] == 0
        readings, stats = parse(b"$" + ok.replace(b"1.", b"1.0") + ending)
        assert readings == [] and stats["overlong"] == 1 and stats["lines"] == 1


def test_overlong_dropped_until_newline_with_bounded_buffer() -> None:
    p = RabParser()
    p.feed(b"$RELATIVEPOSITION,3,")
    for _ in range(1000):  # 1 MB without a newline
        assert p.feed(b"9" * 1000) == []
        assert p._buf is None or len(p._buf) <= MAX_LINE + 2
    # a '$' inside the over-long line is part of it (dropped); the line after it is read again
    assert p.feed(b"$RELATIVEPOSITION,4,1,0\n" + line(5, 2, 0)) == [BoardReading(5, 2.0, 0.0)]
    assert p.stats["overlong"] == 1 and p.stats["lines"] == 2 and p.stats["malformed"] == 0


def test_split_anywhere_same_readings() -> None:
    data = b"junk" + line(3, "0.52", "1.25", b"\r\n") + encode_line("RELATIVEPOSITION", 4, "1.8", "-2.5") + b"$FOO\n" + line(9, "x", 0)
    whole = parse(data)
    assert len(whole[0]) == 2
    by_byte = RabParser()
    readings = [r for k in range(len(data)) for r in by_byte.feed(data[k : k + 1])]
    assert (readings, by_byte.stats) == whole
    assert all(parse(data, [k]) == whole for k in range(1, len(data)))
    assert RabParser().feed(bytearray(data)) == RabParser().feed(memoryview(data)) == whole[0]


def test_reset_drops_partial_line() -> None:
    p = RabParser()
    assert p.feed(b"$RELATIVEPOSITION,3,1.5") == []
    p.reset()
    assert p.feed(b",0.5\n" + line(4, 1, 0)) == [BoardReading(4, 1.0, 0.0)]
    assert p.stats["noise_bytes"] == len(b",0.5\n") and p.stats["malformed"] == 0 and p.stats["lines"] == 1


# --- properties -----------------------------------------------------------------------------------------------

# Streams made of protocol fragments, so random data reaches every branch (not only the noise one).
FRAGMENTS = [
    b"$", b"\n", b"\r", b"\r\n", b"*", b",", b"RELATIVEPOSITION", b"3", b"31", b"0.5", b"-1", b"e9", b"nan", b"*4F", b"\x00", b"\xff",
    b"$RELATIVEPOSITION,", b"$RELATIVEPOSITION,3,0.5,1.0", line(4, "1.5", "-2"), line(40, "1", "0"), encode_line("RELATIVEPOSITION", 5, 0.25, 4.0),
    encode_line("FOO", 1), b"9" * 300,
]  # fmt: skip
fragmented = st.lists(st.one_of(st.sampled_from(FRAGMENTS), st.binary(max_size=8)), max_size=60).map(b"".join)
cut_points = st.lists(st.integers(min_value=0, max_value=1 << 16), max_size=12)


def cuts_of(data: bytes, points: list[int]) -> list[int]:
    return sorted({p % (len(data) + 1) for p in points})


@settings(max_examples=200, deadline=None)
@given(data=st.one_of(st.binary(max_size=600), fragmented), points=cut_points)
def test_any_bytes_any_split_never_raise_and_every_line_is_accounted_for(data: bytes, points: list[int]) -> None:
    whole = parse(data)
    assert accounted(whole[1])
    assert whole[1]["readings"] == len(whole[0])
    assert all(r.range >= 0 and math.isfinite(r.range) and -math.pi < r.bearing <= math.pi and 0 <= r.id <= 31 for r in whole[0])
    p, cuts = RabParser(), cuts_of(data, points)
    readings = []
    for a, b in pairwise([0, *cuts, len(data)]):
        readings += p.feed(data[a:b])
        assert p._buf is None or len(p._buf) <= MAX_LINE + 1  # bounded memory, whatever the peer sends
    assert (readings, p.stats) == whole


board_readings = st.tuples(
    st.integers(0, 31),
    st.floats(0.0, 5.0, allow_nan=False),
    st.floats(-10.0, 10.0, allow_nan=False),
    st.sampled_from(["plain-lf", "plain-crlf", "checksum"]),
)


@settings(max_examples=200, deadline=None)
@given(items=st.lists(board_readings, max_size=20), points=cut_points)
def test_a_valid_stream_split_anywhere_parses_as_whole(items: list[tuple[int, float, float, str]], points: list[int]) -> None:
    data = b"".join(
        encode_line("RELATIVEPOSITION", i, r, b) if how == "checksum" else line(i, repr(r), repr(b), b"\n" if how == "plain-lf" else b"\r\n")
        for i, r, b, how in items
    )
    whole = parse(data)
    assert whole[1]["lines"] == whole[1]["readings"] == len(items) and whole[1]["noise_bytes"] == 0
    assert [(r.id, r.range) for r in whole[0]] == [(i, r) for i, r, _, _ in items]
    for r, (_, _, b, _) in zip(whole[0], items, strict=True):  # the same direction, wrapped
        assert math.isclose(math.cos(r.bearing), math.cos(b), abs_tol=1e-9) and math.isclose(math.sin(r.bearing), math.sin(b), abs_tol=1e-9)
    assert parse(data, cuts_of(data, points)) == whole


# --- the command line -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--rab"], "--rab needs the board's endpoint: --rab-endpoint HOST:PORT"),
        (["--rab-endpoint", "127.0.0.1:9"], "add --rab"),
        (["--rab", "--rab-endpoint", "127.0.0.1:9"], "--rab-ids"),
        (["--rab", "--rab-endpoint", "127.0.0.1:9", "--rab-ids", "40=r1"], "board ids are 0..31"),
    ],
)
def test_refusals(capsys: pytest.CaptureFixture[str], extra: list[str], needle: str) -> None:
    rc = main(["gateway", "--robot", "r0", "--khepera", "127.0.0.1:9", *extra])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("swarm gateway: error:") and needle in err[0], err


# --- the gateway on real sockets and a real bus ---------------------------------------------------------------


@contextmanager
def board_server(port: int) -> Iterator[socket.socket]:
    """The fake board's listening socket on 127.0.0.1:``port`` (a serial-to-TCP bridge's side)."""
    server = socket.create_server(("127.0.0.1", port))  # SO_REUSEADDR: a restart gets the same port at once
    server.settimeout(15.0)
    with server:
        yield server


def test_gateway_publishes_board_readings_as_obs_and_reconnects(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    kport, bport = free_tcp_port(), free_tcp_port()
    fake = FakeKhepera(FakeKheperaSettings(port=kport))
    # 5 -> r0: a map shared by the swarm's gateways lists this robot too
    settings = convert({"robot": "r0", "khepera": f"127.0.0.1:{kport}", "rab": {"endpoint": f"127.0.0.1:{bport}", "ids": {3: "r1", 4: "r2", 5: "r0"}}},
                       GatewaySettings)  # fmt: skip
    gw = Gateway(gw_session, settings)
    rejections = Rejections()
    obs: list[RangeBearing | None] = []
    odoms: list[bytes] = []
    # obs first: once odometry arrives, the earlier declaration has been routed too
    obs_sub = test_session.declare_subscriber(
        "swarm/demo/r0/obs", lambda s: obs.append(CODECS["obs"].decode(s.payload.to_bytes(), str(s.key_expr), rejections, robot="r0"))
    )
    odom_sub = test_session.declare_subscriber("swarm/demo/r0/odom", lambda s: odoms.append(s.payload.to_bytes()))
    result: dict[str, int] = {}
    gw_stop = threading.Event()
    gw_thread = threading.Thread(target=lambda: result.update(gw.run(gw_stop)), daemon=True)

    def send(conn: socket.socket, chunk: bytes, lines: int, noise: int = 0) -> None:
        """One chunk, then wait until the gateway has parsed it: every chunk is a recv() batch of its own."""
        parser = gw.board.parser  # type: ignore[union-attr]
        want_lines, want_noise = parser.stats["lines"] + lines, parser.stats["noise_bytes"] + noise
        conn.sendall(chunk)
        wait_for(lambda: parser.stats["lines"] >= want_lines and parser.stats["noise_bytes"] >= want_noise, 5.0, f"the gateway parsing {chunk!r}")

    try:
        with fake, running(fake.serve):
            with board_server(bport) as server:
                gw_thread.start()
                wait_for(lambda: len(odoms) >= 1, 10.0, "odometry")
                conn, _ = server.accept()
                with conn:
                    t0 = time.time()
                    # one 50 ms cycle: r1, r2 (with a checksum, bearing beyond pi), an unknown id, the robot's own id
                    cycle = line(3, "0.52", "1.25", b"\r\n") + encode_line("RELATIVEPOSITION", 4, "1.8", "3.5") + line(9, "0.7", "0.1") + line(5, "0.1", "0")
                    send(conn, cycle, 4)
                    send(conn, b"\x00\xffgarbage\r\n" + line(3, "near", "0.2"), 1, noise=11)  # noise and a malformed line
                    send(conn, line(4, "2.25", "-0.5"), 1)
                    wait_for(lambda: len(obs) >= 2, 5.0, "two obs messages")
                    t1 = time.time()
                    conn.sendall(b"$RELATIVEPOSITION,3,1.5")  # cut by the disconnect: dropped, never glued to the next line
            # the board's bridge comes back on the same port: the gateway reconnects and readings flow again
            with board_server(bport) as server:
                conn, _ = server.accept()
                with conn:
                    wait_for(lambda: gw.counters()["rab_reconnects"] == 1, 5.0, "reconnection")
                    send(conn, line(3, "0.9", "-3.0") + line(4, "1.1", "0.75"), 2)
                    wait_for(lambda: len(obs) >= 3, 5.0, "obs after the reconnection")
                    t2 = time.time()
                    gw_stop.set()
                    gw_thread.join(timeout=10)
                    assert not gw_thread.is_alive()
    finally:
        gw_stop.set()
        if gw_thread.is_alive():
            gw_thread.join(timeout=10)
        obs_sub.undeclare()
        odom_sub.undeclare()
    print(f"gateway counters: {result}")
    assert rejections.total == 0 and all(m is not None for m in obs)
    m1, m2, m3 = obs  # type: ignore[misc]
    assert [m.seq for m in (m1, m2, m3)] == [0, 1, 2]
    assert [(r.neighbor, r.range, r.bearing) for r in m1.readings] == [("r1", 0.52, 1.25), ("r2", 1.8, pytest.approx(3.5 - 2 * math.pi))]
    assert [(r.neighbor, r.range, r.bearing) for r in m2.readings] == [("r2", 2.25, -0.5)]
    assert [(r.neighbor, r.range, r.bearing) for r in m3.readings] == [("r1", 0.9, -3.0), ("r2", 1.1, 0.75)]
    assert t0 <= m1.t <= m2.t <= t1 <= m3.t <= t2  # stamped with the wall time of arrival
    assert all(r.t == m.t for m in (m1, m2, m3) for r in m.readings) and all(m.tick is None for m in (m1, m2, m3))
    # every board counter beside the gateway's: its link's, its own and its parser's
    assert {k for k in result if k.startswith("rab_")} == {f"rab_{k}" for k in ("reconnects", "links_lost", "obs", "unknown_ids", "own_ids", *COUNTERS)}
    assert result["odometry"] >= 1 and result["reconnects"] == 0  # the robot's link never dropped
    assert {k: result[f"rab_{k}"] for k in ("reconnects", "obs", "unknown_ids", "own_ids", "lines", "readings", "malformed", "noise_bytes")} == {
        "reconnects": 1, "obs": 3, "unknown_ids": 1, "own_ids": 1, "lines": 8, "readings": 7, "malformed": 1, "noise_bytes": 11,
    }  # fmt: skip


def test_the_gateway_command_with_the_board(procs) -> None:  # type: ignore[no-untyped-def]
    """swarm gateway --rab as a user runs it: obs on the bus, and the board's counters printed at exit."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    kport, bport = free_tcp_port(), free_tcp_port()
    got: list[RangeBearing | None] = []
    rejections = Rejections()
    with (
        FakeKhepera(FakeKheperaSettings(port=kport)) as fake,
        running(fake.serve),
        board_server(bport) as server,
        zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s,
        s.declare_subscriber("swarm/demo/r0/obs", lambda x: got.append(CODECS["obs"].decode(x.payload.to_bytes(), str(x.key_expr), rejections, robot="r0"))),
    ):
        gw = procs.start([*SWARM, "gateway", "--robot", "r0", "--khepera", f"127.0.0.1:{kport}", "--rab", "--rab-endpoint", f"127.0.0.1:{bport}",
                          "--rab-ids", "3=r1,4=r2", "--connect", endpoint, "--mode", "client"])  # fmt: skip
        gw.wait_for_line("range-and-bearing board", timeout=30)
        conn, _ = server.accept()
        with conn:
            conn.sendall(line(9, "0.7", "0.1") + b"$RELATIVEPOSITION,4,x,0\n")  # an unknown id, a malformed line
            # the gateway's session may still be connecting: the board repeats its cycle, as the real one does
            t_end = time.monotonic() + 30.0
            while not got:
                assert time.monotonic() < t_end, gw.output()
                conn.sendall(line(3, "0.52", "1.25") + line(4, "1.8", "-2.5"))
                time.sleep(0.05)
            gw.send_signal(2)
            assert gw.wait(timeout=10) == 0
    out = gw.output()
    assert rejections.total == 0 and got[0] is not None
    assert [(r.neighbor, r.range, r.bearing) for r in got[0].readings[:2]] == [("r1", 0.52, 1.25), ("r2", 1.8, -2.5)]  # a batch may hold more cycles
    assert "gateway counters:" in out and "rab_unknown_ids 1," in out and "rab_malformed 1," in out and "rab_reconnects 0," in out, out
