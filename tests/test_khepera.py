"""The Khepera III protocol, sans-IO: commands written, replies parsed from any bytes in any split."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.core.kinematics import KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED
from services.real.protocols.khepera import (
    METRES_PER_TICK,
    UNITS_PER_MMS,
    Reply,
    ReplyParser,
    command,
    encoder_delta,
    set_speeds,
    twist_to_wheels,
    wheels_to_twist,
)


def test_commands_carry_the_32_bit_prefix() -> None:
    assert set_speeds(20000, -20000) == b"D,l20000,l-20000\n"
    assert command("R") == b"R\n" and command("I", 0, 0) == b"I,l0,l0\n"
    assert set_speeds(10**6, -(10**6)) == b"D,l48000,l-48000\n"  # the firmware's range
    with pytest.raises(ValueError):
        command("d")


def test_the_regulated_speed_limit_is_the_khepera_figure() -> None:
    # 43 000 motor units with speed regulation, at 144.01 units per mm/s: about 0.30 m/s
    assert 43_000 / UNITS_PER_MMS / 1000 == pytest.approx(KHEPERA3_MAX_WHEEL_SPEED, rel=0.01)


def test_twist_to_wheel_speeds_by_hand() -> None:
    # 0.1 m/s straight: both wheels 100 mm/s = 14 401 units
    assert twist_to_wheels(0.1, 0.0) == (14401, 14401)
    # turning on the spot at 1 rad/s: wheels at -/+ axle/2 m/s
    v = KHEPERA3_AXLE / 2 * 1000 * UNITS_PER_MMS
    assert twist_to_wheels(0.0, 1.0) == (round(-v), round(v))
    # too fast: both scaled by one factor, the faster wheel at the limit, the ratio (curvature) kept
    left, right = twist_to_wheels(0.5, 2.0)
    l_raw, r_raw = 0.5 - KHEPERA3_AXLE, 0.5 + KHEPERA3_AXLE
    assert right == pytest.approx(KHEPERA3_MAX_WHEEL_SPEED * 1000 * UNITS_PER_MMS, abs=1)
    assert left / right == pytest.approx(l_raw / r_raw, rel=1e-3)
    # firmware >= 3.0 uses another scale: a parameter
    assert twist_to_wheels(0.1, 0.0, units_per_mms=218.72) == (21872, 21872)


def test_encoders_wrap_around_and_give_the_motion() -> None:
    assert encoder_delta(2**31 - 10, -(2**31) + 5) == 15  # wrapped forwards
    assert encoder_delta(-(2**31) + 5, 2**31 - 10) == -15
    assert encoder_delta(100, 40) == -60
    d, dth = wheels_to_twist(2764, 2764)  # one revolution of both wheels
    assert d == pytest.approx(0.1288) and dth == 0.0
    d, dth = wheels_to_twist(-100, 100)
    assert d == 0.0 and dth == pytest.approx(200 * METRES_PER_TICK / KHEPERA3_AXLE)


def test_replies_and_what_is_not_one() -> None:
    p = ReplyParser()
    data = b"d\r\nr,12,-40\ne,100,100\nb,3,0\nn," + b",".join(b"%d" % i for i in range(12)) + b"\n"
    data += b"x,1\n" + b"r,1\n" + b"r,a,b\n" + b"\xff\xfe\n" + b"r," + b"9" * 300 + b"\n" + b"r,1,2\n" + b"r,99999999999,1\n"
    out = p.feed(data)
    assert out == [Reply("d", ()), Reply("r", (12, -40)), Reply("e", (100, 100)), Reply("b", (3, 0)), Reply("n", tuple(range(12))), Reply("r", (1, 2))]
    assert p.stats == {"replies": 6, "unknown": 1, "malformed": 4, "overlong": 1}


def test_any_split_of_a_reply_stream_parses_the_same() -> None:
    data = b"".join(b"r,%d,%d\r\n" % (i, -i) for i in range(200)) + b"d\n"
    whole = ReplyParser().feed(data)
    rng = random.Random(3)
    for _ in range(20):
        p, got, i = ReplyParser(), [], 0
        while i < len(data):
            j = i + rng.randint(1, 9)
            got += p.feed(data[i:j])
            i = j
        assert got == whole
    assert len(whole) == 201


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000), st.lists(st.integers(min_value=1, max_value=50), max_size=40))
def test_any_bytes_in_any_split_never_raise(data: bytes, cuts: list[int]) -> None:
    p = ReplyParser()
    i = 0
    out = []
    for c in cuts:
        out += p.feed(data[i : i + c])
        i += c
    out += p.feed(data[i:])
    assert all(isinstance(r, Reply) for r in out)
    assert sum(p.stats.values()) <= data.count(b"\n") + len(data) // 256 + 1
