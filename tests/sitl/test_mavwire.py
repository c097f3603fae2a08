"""The fast MAVLink paths are byte- and object-identical to pymavlink's.

* ``sitl.mavwire.FrameEncoder.frame`` == ``msg.pack(mav)`` for every message the SITL sends;
* ``sitl.mavwire.FrameDecoder`` and ``mavcommon.codec``'s decoder build the same objects as
  ``MAVLink.decode`` (fields, header, buffers, CRC), and reject what it rejects;
* the SITL port's fast parse path gives the same messages as ``parse_buffer`` and leaves garbage,
  partial and corrupted input to pymavlink;
* ``MavlinkCodec.encode_payload`` frames exactly like ``msg.pack``.
"""

from __future__ import annotations

import math
import random

import pytest
from pymavlink.dialects.v20 import common as M

from mavcommon.codec import FrameDecoder as CodecFrameDecoder, MavlinkCodec
from sitl.mavlink_endpoint import Port
from sitl.mavwire import FrameDecoder, FrameEncoder, split_frames
from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation


def _messages(sim: Simulation) -> list:
    ep = sim.endpoint
    msgs = [b() for b in ep._builders.values()]
    msgs += [
        M.MAVLink_statustext_message(3, b"hello world"),
        M.MAVLink_statustext_message(6, b"x" * 50),
        ep.param_value_msg("MPC_THR_HOVER"),
        ep.param_value_msg(sim.params.name_at(0)),
        M.MAVLink_command_ack_message(511, 0, 0, 0, 1, 191),
        M.MAVLink_timesync_message(123456789, 987654321),
        M.MAVLink_message_interval_message(30, 4000),
        M.MAVLink_ping_message(1, 2, 3, 4),
        M.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0),           # all-zero payload: one byte kept
        M.MAVLink_attitude_target_message(1, 7, (1.0, 0.0, 0.0, 0.0), math.nan, -0.0, 1e30, 0.5),
        M.MAVLink_set_attitude_target_message(12, 1, 1, 7, (0.9, 0.1, -0.1, 0.0), 0.1, 0.2, 0.3, 0.6),
        M.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.5, 9),
        M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),
    ]
    return msgs


@pytest.fixture(scope="module")
def sim():
    s = Simulation(SimConfig(plant=PlantConfig(start="hover"), seed=3))
    for _ in range(30):
        s.step()
    return s


def test_encoder_matches_pack(sim):
    enc = FrameEncoder(1, 1, M)
    for seq in (0, 1, 200, 255):
        for msg in _messages(sim):
            mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
            mav.seq = seq
            assert enc.frame(msg, seq) == msg.pack(mav), type(msg).__name__
    assert all(spec is not None for spec in enc._specs.values())   # no class fell back


def test_encoder_falls_back_for_a_class_it_cannot_mirror(sim):
    class Odd(M.MAVLink_attitude_message):     # packs something else than its fields
        def pack(self, mav, force_mavlink1=False):
            return self._pack(mav, self.crc_extra, self.unpacker.pack(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    msg = Odd(5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    enc = FrameEncoder(1, 1, M)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = 9
    expect = Odd(5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6).pack(mav)
    assert enc.frame(msg, 9) == expect
    assert enc._specs[Odd] is None


def _same_message(a, b) -> None:
    assert type(a) is type(b)
    assert repr(a.to_dict()) == repr(b.to_dict())       # repr: NaN fields compare equal
    assert a._msgbuf == b._msgbuf and type(a._msgbuf) is type(b._msgbuf)
    assert a._payload == b._payload and a._crc == b._crc and a._signed == b._signed
    ha, hb = a._header, b._header
    assert (ha.msgId, ha.incompat_flags, ha.compat_flags, ha.mlen, ha.seq, ha.srcSystem,
            ha.srcComponent) == (hb.msgId, hb.incompat_flags, hb.compat_flags, hb.mlen, hb.seq,
                                 hb.srcSystem, hb.srcComponent)
    assert a.get_link_id() == b.get_link_id()


def _frames(sim) -> list[bytes]:
    out = []
    for i, msg in enumerate(_messages(sim)):
        mav = M.MAVLink(None, srcSystem=1 + i % 3, srcComponent=1 + 190 * (i % 2))
        mav.seq = (7 * i) & 0xFF
        out.append(msg.pack(mav))
    # MAVLink 1 frames too (the companion's codec accepts them)
    mav1 = M.MAVLink(None, srcSystem=1, srcComponent=1, use_native=False)
    for msg in (M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0)):
        out.append(msg.pack(mav1, force_mavlink1=True))
    return out


def test_decoders_match_pymavlink(sim):
    sitl_dec, comp_dec = FrameDecoder(M), CodecFrameDecoder(M)
    ref = M.MAVLink(None, srcSystem=1, srcComponent=1)
    for f in _frames(sim):
        want = ref.decode(bytearray(f))
        mid = want.get_msgId()
        _same_message(comp_dec.decode(bytearray(f), mid), want)
        if f[0] == 0xFD:
            _same_message(sitl_dec.decode(bytearray(f)), want)


def test_decoders_reject_bad_crc_and_length(sim):
    sitl_dec, comp_dec = FrameDecoder(M), CodecFrameDecoder(M)
    f = bytearray(_frames(sim)[4])
    mid = f[7] | f[8] << 8 | f[9] << 16
    bad = bytearray(f)
    bad[12] ^= 0x40
    assert sitl_dec.decode(bytearray(bad)) is None
    with pytest.raises(ValueError):
        comp_dec.decode(bytearray(bad), mid)
    short = bytearray(f[:-1])
    assert sitl_dec.decode(short) is None
    with pytest.raises(ValueError):
        comp_dec.decode(short, mid)


def test_signed_frame_decodes_like_pymavlink_without_key(sim):
    from mavcommon.signing import SigningKey, SigningState
    key = SigningKey(bytes(range(32)))
    st = SigningState(key, 0, now_ticks=lambda: 1000)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0)
    raw = msg.pack(mav)
    signed = st.sign_frame(raw, msg.crc_extra)
    ref = M.MAVLink(None, srcSystem=1, srcComponent=1).decode(bytearray(signed))
    _same_message(FrameDecoder(M).decode(bytearray(signed)), ref)
    _same_message(CodecFrameDecoder(M).decode(bytearray(signed), 30), ref)


def test_split_frames():
    a = M.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(M.MAVLink(None, 1, 1))
    b = M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(M.MAVLink(None, 1, 1))
    assert split_frames(a + b) == [(0, len(a)), (len(a), len(b))]
    assert split_frames(a + b[:-1]) is None
    assert split_frames(b"\x00" + a) is None
    assert split_frames(a[:5]) is None


def _port_messages(data_chunks: list[bytes], fast: bool):
    sim = Simulation(SimConfig(plant=PlantConfig(start="hover"), seed=1))
    port = sim._default_port
    got = []
    sim.endpoint.handle = lambda p, m: got.append((m.get_type(), m.get_msgbuf()[:], getattr(m, "reason", None)))
    if not fast:
        port._fast_parse = lambda data: None
    for c in data_chunks:
        port.write(c)
        sim.endpoint.deliver(1e9)
    return got, dict(port.stats)


def test_port_fast_parse_matches_parse_buffer(sim):
    frames = _frames(sim)
    v2 = [f for f in frames if f[0] == 0xFD]
    rnd = random.Random(5)
    chunks = [v2[0], v2[1] + v2[2], b"".join(v2)]
    # garbage, splits, corruption: all left to pymavlink, and the result is the same either way
    for _ in range(200):
        blob = bytearray(b"".join(rnd.choice(frames) for _ in range(rnd.randint(1, 4))))
        r = rnd.random()
        if r < 0.2 and blob:
            blob[rnd.randrange(len(blob))] ^= 1 << rnd.randrange(8)
        elif r < 0.3:
            blob = bytearray(rnd.randbytes(rnd.randint(1, 40))) + blob
        if rnd.random() < 0.3 and len(blob) > 2:
            cut = rnd.randrange(1, len(blob))
            chunks += [bytes(blob[:cut]), bytes(blob[cut:])]
        else:
            chunks.append(bytes(blob))
    assert _port_messages(chunks, fast=True) == _port_messages(chunks, fast=False)


def test_codec_encode_payload_matches_pack():
    codec = MavlinkCodec(1, 191)
    for seq in (0, 5, 255):
        codec.mav.seq = seq
        mav = M.MAVLink(None, srcSystem=1, srcComponent=191)
        mav.seq = seq
        msg = M.MAVLink_set_attitude_target_message(123, 1, 1, 7, (0.9, 0.1, -0.1, 0.0), 0.1, 0.2, 0.3, 0.6)
        assert codec.encode_set_attitude_target(123, 1, 1, 7, (0.9, 0.1, -0.1, 0.0), 0.1, 0.2, 0.3, 0.6) \
            == msg.pack(mav)


def test_codec_decode_stream_matches_pymavlink(sim):
    frames = [f for f in _frames(sim)]
    codec = MavlinkCodec(1, 191)
    ref = M.MAVLink(None, srcSystem=1, srcComponent=1)
    data = b"\x00\x01" + b"".join(frames)
    got = codec.decode(data)
    assert len(got) == len(frames)
    for g, f in zip(got, frames):
        _same_message(g, ref.decode(bytearray(f)))
