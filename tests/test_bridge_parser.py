"""The bridge's framing scan (bridge.mavlink_io.Parser): every good frame after damaged bytes is
delivered. The truth is the list of frames the test wrote: each intact frame must come out,
in order, whatever is around it."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import common as M

from tiltsil.bridge.mavlink_io import BadFrame, Encoder, Parser

ENC = Encoder()


def act(t: int) -> bytes:
    return ENC.pack(ENC.mav.hil_actuator_controls_encode(t, [0.1 * (t % 7)] * 16, 129, 1))


def good_times(items) -> list[int]:
    return [m.time_usec for m in items if hasattr(m, "time_usec")]


def kinds(items) -> list[str]:
    return [m.kind for m in items if isinstance(m, BadFrame)]


def feed_in_chunks(data: bytes, chunk: int) -> list:
    p = Parser()
    out = []
    for i in range(0, len(data), chunk):
        out += p.feed(data[i : i + chunk])
    return out


def test_three_byte_truncated_frame_then_a_valid_one():
    out = Parser().feed(act(1)[:3] + act(2))
    assert good_times(out) == [2] and kinds(out) == ["truncated_frame"]


def test_bad_crc_frame_with_an_inner_magic_and_length_255_swallows_nothing():
    b = bytearray(act(3))
    b[20], b[21] = 0xFD, 255  # a phantom frame header inside, announcing 255 bytes
    b[-1] ^= 0xFF
    out = Parser().feed(bytes(b) + act(4) + act(5) + act(6))
    assert good_times(out) == [4, 5, 6] and kinds(out) == ["bad_crc"]


def test_unknown_message_id_is_rescanned():
    b = bytearray(ENC.pack(ENC.mav.heartbeat_encode(0, 12, 0, 0, 0)))
    b[7:10] = bytes([0x60, 0xEA, 0x00])  # id 60000
    # a good frame whose start lies inside the unknown frame's announced length
    cut = bytes(b[:12])
    cut = cut[:1] + bytes([40]) + cut[2:]  # announces 40 payload bytes: runs into the next frame
    out = Parser().feed(cut + act(7) + act(8))
    assert good_times(out) == [7, 8]


@pytest.mark.parametrize("chunk", [1, 7, 93, 4096])
def test_one_byte_dropped_from_one_frame_in_five_loses_no_intact_frame(chunk):
    rng = random.Random(chunk)
    stream, intact = b"", []
    for t in range(1, 1001):
        f = act(t)
        if t % 5 == 0:
            j = rng.randrange(len(f))
            f = f[:j] + f[j + 1 :]
        else:
            intact.append(t)
        stream += f
    assert good_times(feed_in_chunks(stream, chunk)) == intact


@pytest.mark.parametrize("seed", range(4))
def test_random_damage_between_and_inside_frames(seed):
    """Garbage runs, bit-flipped frames, truncations and magic bytes between good frames."""
    rng = random.Random(seed)
    stream, intact = b"", []
    for t in range(1, 401):
        f = act(t)
        r = rng.random()
        if r < 0.15:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif r < 0.25:
            stream += bytes([0xFD, rng.randrange(256)])  # a lone header start
        if rng.random() < 0.2:
            b = bytearray(f)
            k = rng.randrange(1, len(b) * 8)
            b[k // 8] ^= 1 << (k % 8)
            stream += bytes(b)
        elif rng.random() < 0.1:
            stream += f[: rng.randrange(1, len(f))]
        else:
            stream += f
            intact.append(t)
    got = good_times(feed_in_chunks(stream, rng.choice([1, 50, 1000, 100000])))
    assert got == intact


def test_mavlink_v1_frames_are_accepted():
    v1 = M.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb = ENC.mav.heartbeat_encode(6, 8, 0, 0, 0)
    frame = bytes(hb.pack(v1, force_mavlink1=True))
    assert frame[0] == 0xFE
    out = Parser().feed(b"\x00junk" + frame + act(9))
    assert [m.get_type() for m in out if not isinstance(m, BadFrame)] == ["HEARTBEAT", "HIL_ACTUATOR_CONTROLS"]


def test_faults_are_counted_once_per_damaged_frame():
    bad = bytearray(act(1))
    bad[-1] ^= 0xFF
    out = Parser().feed(b"\x01\x02\x03" + bytes(bad) + act(2))
    assert kinds(out) == ["garbage", "bad_crc"] and good_times(out) == [2]


def test_incomplete_frame_is_held_until_it_completes():
    p = Parser()
    f = act(11)
    assert p.feed(f[:50]) == [] and p.pending_bytes() == 50
    assert good_times(p.feed(f[50:])) == [11] and p.pending_bytes() == 0


def _unknown(msgid: int, payload: bytes) -> bytes:
    from pymavlink import mavutil

    hdr = bytes([0xFD, len(payload), 0, 0, 9, 1, 1, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = mavutil.x25crc(hdr[1:] + payload)
    return hdr + payload + crc.crc.to_bytes(2, "little")


@pytest.mark.parametrize("chunk", [1, 5, 64, 4096])
def test_frames_of_unknown_ids_come_out_whole_and_in_order(chunk):
    """EVENT-like frames (ids outside the dialect, payloads holding magic bytes) between good
    frames: each comes out as an UnknownFrame with its exact bytes, no good frame is lost, no fault."""
    from tiltsil.bridge.mavlink_io import UnknownFrame

    rng = random.Random(chunk)
    stream, want = b"", []
    for t in range(1, 301):
        stream += act(t)
        want.append(t)
        if t % 3 == 0:
            payload = bytes(rng.choice((0xFD, 0xFE, rng.randrange(256))) for _ in range(rng.randrange(1, 60)))
            u = _unknown(rng.choice((410, 411, 436)), payload)
            stream += u
            want.append(u)
    for t in range(301, 305):  # (an unknown frame is decided once every frame starting inside it can be checked)
        stream += act(t)
        want.append(t)
    items = feed_in_chunks(stream, chunk)
    got = [m.data if isinstance(m, UnknownFrame) else m.time_usec for m in items if not isinstance(m, BadFrame)]
    assert got == want and kinds(items) == []
