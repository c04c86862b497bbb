"""bridge.mavlink_io.FrameDecoder against pymavlink's own MAVLink.decode (the second method):
the same message -- type, every field, header, buffer, CRC -- for every frame kind the lockstep
link carries (incl. MAVLink 2's truncated payloads), and the same fault for a damaged frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.bridge.mavlink_io import FrameDecoder, Parser


def _frames(rng):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
    f = lambda: float(np.float32(rng.normal(0, 100)))  # noqa: E731  (float32: what the wire holds)
    out = []
    for k in range(40):
        msgs = [
            mavlink2.MAVLink_hil_sensor_message(int(rng.integers(0, 2**60)), *[f() for _ in range(13)], int(rng.integers(0, 2**31)), k % 3),
            mavlink2.MAVLink_hil_state_quaternion_message(int(rng.integers(0, 2**60)), [f(), f(), f(), f()], f(), f(), f(),
                                                          int(rng.integers(-2**31, 2**31)), int(rng.integers(-2**31, 2**31)),
                                                          int(rng.integers(-2**31, 2**31)), *[int(rng.integers(-2**15, 2**15)) for _ in range(3)],
                                                          int(rng.integers(0, 2**16)), int(rng.integers(0, 2**16)),
                                                          *[int(rng.integers(-2**15, 2**15)) for _ in range(3)]),
            mavlink2.MAVLink_hil_actuator_controls_message(int(rng.integers(0, 2**60)), [f() if i < 8 or k % 2 else 0.0 for i in range(16)],
                                                           129, int(rng.integers(0, 2**63))),
            mavlink2.MAVLink_hil_gps_message(int(rng.integers(0, 2**60)), 3, 473977418, 85455938, 488000, 30, 50, 10, -5, 7, 0, 65535,
                                             10, 0, 0),
            mavlink2.MAVLink_heartbeat_message(2, 12, 128, 0, 4, 3),
            mavlink2.MAVLink_command_long_message(0, 0, 511, 0, 115.0, 4000.0, 0, 0, 0, 0, 0),
            mavlink2.MAVLink_hil_sensor_message(0, *([0.0] * 13), 0, 0),  # all zeros: payload truncated to 1 byte
        ]
        for m in msgs:
            out.append(bytearray(m.pack(mav)))
            mav.seq = (mav.seq + 1) % 256
    return out


def _same(a, b):
    assert a.get_type() == b.get_type()
    da, db = a.to_dict(), b.to_dict()
    for k in db:
        va, vb = da[k], db[k]
        if isinstance(vb, float) and math.isnan(vb):
            assert math.isnan(va), k
        else:
            assert va == vb and type(va) is type(vb), (a.get_type(), k, va, vb)
    assert vars(a.get_header()) == vars(b.get_header())
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf()) and a.get_crc() == b.get_crc()
    assert bytes(a.get_payload()) == bytes(b.get_payload())


def test_fast_decode_gives_pymavlinks_messages():
    dec, ref = FrameDecoder(), mavlink2.MAVLink(None)
    frames = _frames(np.random.default_rng(3))
    assert min(len(fr) for fr in frames) == 13  # a 1-byte payload (truncated zeros) is in the set
    for fr in frames:
        _same(dec.decode(bytearray(fr)), ref.decode(bytearray(fr)))


@pytest.mark.parametrize("where", [1, 5, 10, 20, -2, -1])
def test_fast_decode_rejects_what_pymavlink_rejects(where):
    dec, ref = FrameDecoder(), mavlink2.MAVLink(None)
    for fr in _frames(np.random.default_rng(4))[:7]:
        bad = bytearray(fr)
        i = where if where < 0 else min(where, len(bad) - 3)
        bad[i] ^= 0x5A
        try:
            want = ref.decode(bytearray(bad))
        except mavlink2.MAVError as e:
            with pytest.raises(mavlink2.MAVError) as got:
                dec.decode(bytearray(bad))
            assert ("crc" in str(got.value).lower()) == ("crc" in str(e).lower())
        else:
            got = dec.decode(bytearray(bad))
            assert type(got) is type(want)


def test_parser_stream_is_unchanged():
    """A stream of all the frames, cut at random places, parses to the same messages."""
    frames = _frames(np.random.default_rng(5))
    data = b"".join(bytes(f) for f in frames)
    rng = np.random.default_rng(6)
    cuts = sorted(rng.choice(len(data), 60, replace=False).tolist())
    p, got = Parser(), []
    for a, b in zip([0, *cuts], [*cuts, len(data)]):
        got += p.feed(data[a:b])
    ref = mavlink2.MAVLink(None)
    assert len(got) == len(frames)
    for g, fr in zip(got, frames):
        _same(g, ref.decode(bytearray(fr)))


def test_frame_packer_writes_pymavlinks_bytes():
    """FramePacker (values in wire order) against pymavlink's msg.pack: the same bytes, the same
    sequence numbers, for the HIL set incl. all-zero (truncated) payloads."""
    from tiltsil.bridge.mavlink_io import Encoder, FramePacker

    rng = np.random.default_rng(7)
    a, b = Encoder(), Encoder()
    for fr in _frames(rng):
        msg = mavlink2.MAVLink(None).decode(bytearray(fr))
        packer = FramePacker(type(msg))
        wire = []
        for name in packer.wire_fields:
            v = getattr(msg, name)
            wire += list(v) if isinstance(v, list) else [v]
        assert packer.frame(a, *wire) == b.pack(msg)
    assert a.mav.seq == b.mav.seq
