"""mavcommon.codec: round trips, exact byte-wise params, and a parser that never raises."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from mavcommon.codec import (MavlinkCodec, encode_param_set, frame_msg_id, param_bytes_to_value,
                                  param_id_str, param_value_raw, param_value_to_bytes, raw_payload)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u8 = st.integers(0, 255)


def _pair() -> tuple[MavlinkCodec, MavlinkCodec]:
    return MavlinkCodec(1, 191), MavlinkCodec(1, 1)


def _frames(tx: MavlinkCodec, n: int = 3) -> list[bytes]:
    out = [tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4))]
    for i in range(n - 1):
        out.append(tx.encode(tx.mav.attitude_encode(i, 0.1 * i, 0.2, 0.3, 0.4, 0.5, 0.6)))
    return out


def test_codec_identity_in_header_and_default_ids() -> None:
    tx = MavlinkCodec()
    assert (tx.sysid, tx.compid) == (1, 191)
    frame = tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert frame[0] == 0xFD and frame[5] == 1 and frame[6] == 191
    m = MavlinkCodec(1, 1).decode(frame)[0]
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)


@pytest.mark.parametrize("ids", [(-1, 1), (1, 256), (300, 0)])
def test_codec_rejects_out_of_range_ids(ids: tuple[int, int]) -> None:
    with pytest.raises(ValueError, match="0..255"):
        MavlinkCodec(*ids)


def test_codec_sequence_wraps_and_counts() -> None:
    tx, rx = _pair()
    seqs = []
    for _ in range(300):
        seqs.append(rx.decode(tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4)))[0].get_seq())
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0
    assert tx.stats.tx_frames == 300 and rx.stats.rx_frames == 300


@settings(max_examples=200, deadline=None)
@given(t=st.integers(0, 2**32 - 1), r=f32, p=f32, y=f32, th=f32, ts=u8, tc=u8, mask=u8,
       q=st.tuples(f32, f32, f32, f32))
def test_codec_set_attitude_target_fast_path_is_byte_identical(t, r, p, y, th, ts, tc, mask, q) -> None:
    a, b = MavlinkCodec(1, 191), MavlinkCodec(1, 191)
    fast = a.encode_set_attitude_target(t, ts, tc, mask, q, r, p, y, th)
    ref = b.encode(M.MAVLink_set_attitude_target_message(t, ts, tc, mask, list(q), r, p, y, th))
    assert fast == ref
    m = MavlinkCodec(1, 1).decode(fast)[0]
    assert (m.time_boot_ms, m.target_system, m.target_component, m.type_mask) == (t, ts, tc, mask)
    assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust) == (r, p, y, th)
    assert tuple(m.q) == q


@settings(max_examples=100, deadline=None)
@given(t=st.integers(0, 2**32 - 1), vals=st.tuples(f32, f32, f32, f32, f32, f32))
def test_codec_roundtrip_attitude(t: int, vals: tuple[float, ...]) -> None:
    tx, rx = _pair()
    msgs = rx.decode(tx.encode(tx.mav.attitude_encode(t, *vals)))
    assert len(msgs) == 1
    m = msgs[0]
    assert m.get_type() == "ATTITUDE" and m.time_boot_ms == t
    assert (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed) == vals


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=2000))
def test_codec_garbage_never_raises(data: bytes) -> None:
    rx = MavlinkCodec(1, 1)
    rx.decode(data)
    rx.decode(data, end_of_packet=True)
    s = rx.stats
    assert s.rx_bytes == 2 * len(data)
    assert rx.pending_bytes == 0      # end_of_packet drains everything


@settings(max_examples=200, deadline=None)
@given(pre=st.binary(max_size=300), post=st.binary(max_size=300), n=st.integers(1, 5))
def test_codec_recovers_frames_inside_garbage(pre: bytes, post: bytes, n: int) -> None:
    tx, rx = _pair()
    frames = _frames(tx, n)
    got = rx.decode(pre + b"".join(frames) + post, end_of_packet=True)
    # every real frame comes out, in order (garbage could only add CRC-valid frames with p ~ 2^-16)
    real = [bytes(m.get_msgbuf()) for m in got if bytes(m.get_msgbuf()) in frames]
    assert real == frames


@settings(max_examples=200, deadline=None)
@given(cuts=st.lists(st.integers(0, 400), max_size=8))
def test_codec_stream_split_anywhere_gives_same_messages(cuts: list[int]) -> None:
    tx, rx = _pair()
    stream = b"\x00\xfd\x07garbage" + b"".join(_frames(tx, 5)) + b"\xfe"
    cuts = sorted({c for c in cuts if c < len(stream)} | {0, len(stream)})
    got = []
    for a, b in zip(cuts, cuts[1:]):
        got += rx.decode(stream[a:b])
    assert [m.get_type() for m in got] == ["HEARTBEAT"] + ["ATTITUDE"] * 4


def test_codec_bad_crc_counted_and_next_frame_kept() -> None:
    tx, rx = _pair()
    f1, f2 = _frames(tx, 2)
    bad = bytearray(f1)
    bad[-1] ^= 0xFF
    got = rx.decode(bytes(bad) + f2)
    assert [m.get_type() for m in got] == ["ATTITUDE"]
    assert rx.stats.bad_frames == 1 and rx.stats.rx_frames == 1


def test_codec_corrupt_length_does_not_swallow_following_frames() -> None:
    """pymavlink's own parser would consume 255+ bytes here and lose the frames after it."""
    tx, rx = _pair()
    frames = _frames(tx, 4)
    bad = bytearray(frames[0])
    bad[1] = 250                                  # length byte hit by noise
    got = rx.decode(bytes(bad) + b"".join(frames[1:]) + bytes(300), end_of_packet=True)
    assert [bytes(m.get_msgbuf()) for m in got] == frames[1:]
    assert rx.stats.bad_frames >= 1


def test_codec_truncated_datagram_counted() -> None:
    tx, rx = _pair()
    f = _frames(tx, 1)[0]
    assert rx.decode(f[:-3], end_of_packet=True) == []
    assert rx.stats.truncated_frames >= 1 and rx.pending_bytes == 0
    assert len(rx.decode(f, end_of_packet=True)) == 1


def test_codec_partial_frame_waits_in_stream_mode() -> None:
    tx, rx = _pair()
    f = _frames(tx, 1)[0]
    assert rx.decode(f[:7]) == [] and rx.pending_bytes == 7
    assert len(rx.decode(f[7:])) == 1 and rx.pending_bytes == 0


def test_codec_unknown_message_id_skipped() -> None:
    tx, rx = _pair()
    f2 = _frames(tx, 1)[0]
    unknown = bytearray(tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4)))
    unknown[7:10] = (0xFFFFF0).to_bytes(3, "little")   # message id not in the dialect
    got = rx.decode(bytes(unknown) + f2)
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert rx.stats.unknown_frames == 1


def test_codec_decodes_mavlink1_and_signed_frames() -> None:
    tx, rx = _pair()
    v1 = M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(tx.mav, force_mavlink1=True)
    signer = M.MAVLink(None, 1, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(signer)
    assert v1[0] == 0xFE and signed[2] & 1
    got = rx.decode(v1 + signed)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]


def test_codec_frame_msg_id() -> None:
    tx, _ = _pair()
    assert frame_msg_id(_frames(tx, 2)[1]) == 30
    assert frame_msg_id(M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(tx.mav, force_mavlink1=True)) == 0


@settings(max_examples=300, deadline=None)
@given(v=st.integers(-2**31, 2**31 - 1))
def test_codec_param_set_int32_bytewise_exact(v: int) -> None:
    """Includes the signalling-NaN bit patterns that a float round trip would corrupt."""
    tx, rx = _pair()
    m = rx.decode(encode_param_set(tx, 1, 1, "SYS_AUTOSTART", v, 6))[0]
    assert m.get_type() == "PARAM_SET" and param_id_str(m.param_id) == "SYS_AUTOSTART"
    assert m.param_type == 6
    assert param_bytes_to_value(param_value_raw(m), 6) == v
    assert param_value_raw(m) == struct.pack("<i", v)


def test_codec_param_int32_snan_pattern() -> None:
    v = -4194305                                  # 0xFFBFFFFF: a signalling NaN as float32
    raw = param_value_to_bytes(v, 6)
    assert math.isnan(struct.unpack("<f", raw)[0])
    assert param_bytes_to_value(raw, 6) == v


@settings(max_examples=100, deadline=None)
@given(v=st.floats(width=32))
def test_codec_param_real32_roundtrip(v: float) -> None:
    tx, rx = _pair()
    m = rx.decode(encode_param_set(tx, 1, 1, "MPC_THR_HOVER", v, 9))[0]
    got = param_bytes_to_value(param_value_raw(m), 9)
    assert got == v or (math.isnan(got) and math.isnan(v))


@pytest.mark.parametrize("value,ptype", [(1.5, 6), (2**31, 6), (-1, 5), (256, 1), (1, 10), (math.nan, 6)])
def test_codec_param_value_rejects_unrepresentable(value: float, ptype: int) -> None:
    with pytest.raises(ValueError):
        param_value_to_bytes(value, ptype)


def test_codec_param_name_too_long() -> None:
    with pytest.raises(ValueError, match="16"):
        encode_param_set(MavlinkCodec(), 1, 1, "X" * 17, 1, 6)


def test_codec_raw_payload_pads_truncated_zeros() -> None:
    tx, rx = _pair()
    m = rx.decode(tx.encode(tx.mav.attitude_encode(0, 0, 0, 0, 0, 0, 0)))[0]
    assert m.get_msgbuf()[1] == 1                 # MAVLink 2 truncated the all-zero payload
    assert raw_payload(m) == bytes(28)
