"""Codec: round trips of every kind, and a decoder that only ever fails with DecodeError."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bus.codec import (
    VERSION,
    Command,
    DecodeError,
    Digest,
    Empty,
    Kind,
    Records,
    Snapshot,
    State,
    Status,
    Track,
    decode_body,
    decode_header,
    encode,
)
from companion.bus.shared_map import AgentState, PointInfo, VisitInfo

cells = st.tuples(st.integers(0, 0xFFFE), st.integers(0, 0xFFFE))
idents = st.from_regex(r"[A-Za-z0-9_-]{1,32}", fullmatch=True)
stamps = st.integers(0, 2**62).map(lambda us: us / 1e6)
points = st.tuples(
    cells, st.builds(PointInfo, st.integers(0, 65535).map(lambda q: q / 65535), idents, stamps)
)
visits = st.tuples(cells, st.builds(VisitInfo, idents, stamps))
records = st.builds(Records, st.lists(points, max_size=5), st.lists(visits, max_size=5))
bodies = st.one_of(
    st.tuples(st.just(Kind.STATE), st.builds(State, cells, st.none() | cells)),
    st.tuples(st.sampled_from([Kind.EVENTS, Kind.REPAIR]), records),
    st.tuples(
        st.just(Kind.SNAPSHOT),
        st.builds(
            Snapshot,
            st.lists(
                st.tuples(idents, st.builds(AgentState, cells, st.none() | cells, stamps)),
                max_size=4,
            ),
            records,
        ),
    ),
    st.tuples(
        st.just(Kind.DIGEST),
        st.builds(
            Digest,
            st.integers(1, 64),
            st.dictionaries(
                st.integers(0, 0xFFFF),
                st.tuples(
                    st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1)
                ),
                max_size=6,
            ),
            st.booleans(),
        ),
    ),
    st.tuples(st.sampled_from([Kind.BIRTH, Kind.WILL]), st.just(Empty())),
    st.tuples(
        st.just(Kind.COMMAND),
        st.one_of(
            st.builds(
                Command,
                st.just("start"),
                st.text(max_size=200),
                st.just(""),
                st.just("") | idents,
                st.integers(0, 2**64 - 1),
                st.integers(0, 2**64 - 1),
            ),
            st.builds(
                Command,
                st.just("abort"),
                st.just(""),
                st.sampled_from(["rtl", "land", "hold"]),
                st.just("") | idents,
                st.integers(0, 2**64 - 1),
            ),
        ),
    ),
    st.tuples(st.just(Kind.TRACK), st.builds(Track, st.lists(cells, max_size=8).map(tuple))),
    st.tuples(
        st.just(Kind.STATUS),
        st.builds(
            Status,
            st.text(max_size=20),
            st.text(max_size=20),
            st.none() | cells,
            st.floats(0, 100, width=32),
            st.floats(0, 1e4, width=32),
            st.integers(0, 0xFFFF),
            st.integers(0, 0xFFFF),
            st.none() | cells,
            st.integers(-900_000_000, 900_000_000).map(lambda v: v / 1e7),
            st.integers(-1_800_000_000, 1_800_000_000).map(lambda v: v / 1e7),
            st.floats(-100, 1000, width=32),
            st.floats(0, 360, width=32, exclude_max=True),
        ),
    ),
)


def roundtrip(kind, sender, stamp_us, body):
    frame = encode(kind, sender, stamp_us, body)
    head = decode_header(frame)
    return head, decode_body(head.kind, frame, head.size)


@settings(max_examples=150, deadline=None)
@given(bodies, idents, st.integers(0, 2**64 - 1))
def test_roundtrip_every_kind(kind_body, sender, stamp_us):
    kind, body = kind_body
    head, back = roundtrip(kind, sender, stamp_us, body)
    assert (head.kind, head.sender, head.stamp_us) == (kind, sender, stamp_us)
    assert back == body


def test_status_unknown_position_stays_unknown():
    head, back = roundtrip(Kind.STATUS, "d1", 1, Status("idle"))
    assert back.target is None
    assert all(math.isnan(v) for v in (back.lat, back.lon, back.alt_rel, back.heading_deg))


def test_status_position_out_of_range_is_malformed():
    frame = bytearray(encode(Kind.STATUS, "d1", 1, Status("idle", lat=45.0, lon=7.0)))
    # the latitude field sits 16 bytes from the end (lat, lon, alt, heading)
    frame[-16:-12] = (95 * 10**7).to_bytes(4, "little", signed=True)
    head = decode_header(bytes(frame))
    with pytest.raises(DecodeError):
        decode_body(head.kind, bytes(frame), head.size)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_decoder_fuzz_random_bytes(data):
    try:
        head = decode_header(data)
        decode_body(head.kind, data, head.size)
    except DecodeError as exc:
        assert exc.reason in {"truncated", "malformed", "bad_version"}


@settings(max_examples=100, deadline=None)
@given(bodies, idents, st.data())
def test_decoder_fuzz_mutated_frames(kind_body, sender, data):
    kind, body = kind_body
    frame = bytearray(encode(kind, sender, 12345, body))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(frame)))
    try:
        head = decode_header(bytes(frame[:cut]))
        decode_body(head.kind, bytes(frame[:cut]), head.size)
    except DecodeError:
        pass


def test_every_truncation_is_rejected():
    body = Records([((1, 2), PointInfo(0.5, "d1", 1.0))], [((3, 4), VisitInfo("d2", 2.0))])
    frame = encode(Kind.EVENTS, "d1", 99, body)
    for cut in range(len(frame)):
        with pytest.raises(DecodeError) as err:
            head = decode_header(frame[:cut])
            decode_body(head.kind, frame[:cut], head.size)
        assert err.value.reason in ("truncated", "malformed")


def test_specific_rejections():
    frame = encode(Kind.STATE, "d1", 1, State((1, 1), None))
    with pytest.raises(DecodeError, match="bad_version"):
        decode_header(b"\x01" + frame[1:])  # version 1: before not_after and TRACK
    with pytest.raises(DecodeError, match="malformed"):
        decode_header(frame[:1] + b"\x63" + frame[2:])  # unknown kind
    head = decode_header(frame)
    with pytest.raises(DecodeError, match="malformed"):
        decode_body(head.kind, frame + b"\0", head.size)  # trailing bytes
    bad_id = struct.pack("<BBB", VERSION, Kind.STATE, 3) + b"a/b" + frame[head.size - 8 :]
    with pytest.raises(DecodeError, match="malformed"):
        decode_header(bad_id)  # '/' would break topics: not an id
    with pytest.raises(ValueError):
        encode(Kind.COMMAND, "operator", 1, Command("start", "x" * (64 * 1024 + 1)))


def test_state_frame_is_small():
    frame = encode(Kind.STATE, "d07", 1, State((10, 20), (11, 21)))
    assert len(frame) == 2 + 4 + 8 + 8  # header + two cells; the MAC adds 16
    assert math.isfinite(len(frame))


def test_new_fields_on_the_wire():
    """not_after rides in the COMMAND body; a TRACK is a counted list of cells, bounded."""
    from companion.bus.codec import MAX_TRACK

    frame = encode(Kind.COMMAND, "operator", 7, Command("start", "m = 1", not_after_us=2**63 + 5))
    head = decode_header(frame)
    assert decode_body(head.kind, frame, head.size).not_after_us == 2**63 + 5
    track = encode(Kind.TRACK, "d1", 7, Track(((1, 2), (3, 4))))
    head = decode_header(track)
    assert decode_body(head.kind, track, head.size) == Track(((1, 2), (3, 4)))
    with pytest.raises(DecodeError, match="truncated"):  # says 3 cells, carries 2
        decode_body(head.kind, track[: head.size] + b"\x03\x00" + track[head.size + 2 :], head.size)
    with pytest.raises(DecodeError, match="malformed"):  # longer than any sender may send
        decode_body(head.kind, track[: head.size] + struct.pack("<H", MAX_TRACK + 1), head.size)
    with pytest.raises(DecodeError, match="malformed"):  # half-empty cell
        decode_body(head.kind, track[: head.size] + struct.pack("<HHH", 1, 0xFFFF, 3), head.size)
    with pytest.raises(ValueError):
        encode(Kind.TRACK, "d1", 7, Track(((0, 0),) * (MAX_TRACK + 1)))
