"""MAVLink 2 signing (mavcommon.signing): interoperability with pymavlink's signer, tamper /
replay / stream rules as the C library applies them, and key-file handling."""

from __future__ import annotations

import hashlib
import logging
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from mavcommon.codec import MavlinkCodec
from mavcommon.signing import (MAX_STREAMS, NEW_STREAM_WINDOW_TICKS, SigningKey, SigningKeyError,
                                    SigningState, Verdict, load_key_file, unix_ns_to_ticks)
from sec_util import KEY, KEY_HEX, OTHER_KEY, codec, write_key

T0 = unix_ns_to_ticks(1_767_225_600 * 10**9)   # 2026-01-01


def _rx(require: bool = True, ticks: int = T0) -> SigningState:
    return SigningState(KEY, 0, require=require, now_ticks=lambda: ticks)


def _pymavlink_signer(key: SigningKey, ts: int, link_id: int = 3) -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = key.secret
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = ts
    return mav


# ------------------------------------------------------------------ the wire format
def test_signing_epoch_is_2015_in_10us_units():
    assert unix_ns_to_ticks(1_420_070_400 * 10**9) == 0
    assert unix_ns_to_ticks(1_420_070_401 * 10**9) == 100_000
    assert unix_ns_to_ticks(0) == 0                       # before 2015: clamped, never negative


def test_signature_matches_the_spec_computed_by_hand():
    c = codec(1, 191, KEY, link_id=7, ticks=T0)
    frame = c.encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4))
    n = 12 + frame[1]
    assert frame[2] & 1 and len(frame) == n + 13
    assert frame[n] == 7 and int.from_bytes(frame[n + 1:n + 7], "little") == T0 + 1
    want = hashlib.sha256(KEY.secret + frame[:n + 7]).digest()[:6]
    assert frame[-6:] == want


def test_frames_signed_by_pymavlink_are_accepted_and_ours_are_accepted_by_pymavlink():
    mav = _pymavlink_signer(KEY, T0 + 5)
    theirs = mav.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)
    rx = MavlinkCodec(1, 191, signing=_rx())
    (m,) = rx.decode(theirs, end_of_packet=True)
    assert m.get_type() == "ATTITUDE" and rx.signing.stats.rx_signed_ok == 1

    c = codec(1, 191, KEY, ticks=T0)
    ours = [c.encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4)),
            c.encode_set_attitude_target(5, 1, 1, 128, (1.0, 0.0, 0.0, 0.0), 0.1, 0.2, 0.3, 0.5)]
    check = M.MAVLink(None, srcSystem=1, srcComponent=1)
    check.signing.secret_key = KEY.secret
    check.signing.timestamp = T0
    for f in ours:
        msg = check.decode(bytearray(f))          # raises MAVError on a bad signature
        assert msg._signed
    bad = M.MAVLink(None, srcSystem=1, srcComponent=1)
    bad.signing.secret_key = OTHER_KEY.secret
    with pytest.raises(M.MAVError):
        bad.decode(bytearray(ours[0]))


def test_fast_path_and_generic_encoder_sign_identically():
    a, b = codec(1, 191, KEY, ticks=T0), codec(1, 191, KEY, ticks=T0)
    fa = a.encode_set_attitude_target(5, 1, 1, 128, (1.0, 0.0, 0.0, 0.0), 0.1, 0.2, 0.3, 0.5)
    fb = b.encode(b.mav.set_attitude_target_encode(5, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.5))
    assert fa == fb


# ------------------------------------------------------------------ what is rejected
@settings(max_examples=60, deadline=None)
@given(pos=st.integers(0, 10_000), xor=st.integers(1, 255))
def test_any_changed_byte_of_a_signed_frame_is_rejected(pos, xor):
    c = codec(1, 191, KEY, ticks=T0)
    frame = bytearray(c.encode_set_attitude_target(5, 1, 1, 128, (1.0, 0, 0, 0), 0.1, 0.2, 0.3, 0.5))
    frame[pos % len(frame)] ^= xor
    rx = MavlinkCodec(1, 1, signing=_rx())
    assert rx.decode(bytes(frame), end_of_packet=True) == []


def test_unsigned_wrong_key_and_replayed_frames_are_dropped_and_counted():
    rx = MavlinkCodec(1, 1, signing=_rx())
    good = codec(1, 191, KEY, ticks=T0)
    unsigned, forger = codec(1, 191), codec(1, 191, OTHER_KEY, ticks=T0 + 10**9)
    f1 = good.encode(good.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert len(rx.decode(f1, end_of_packet=True)) == 1
    assert rx.decode(f1, end_of_packet=True) == []                                   # replay
    assert rx.decode(unsigned.encode(unsigned.mav.heartbeat_encode(18, 8, 0, 0, 4)), end_of_packet=True) == []
    assert rx.decode(forger.encode(forger.mav.heartbeat_encode(18, 8, 0, 0, 4)), end_of_packet=True) == []
    s = rx.signing.stats
    assert (s.rx_signed_ok, s.rejected_replay, s.rejected_unsigned, s.rejected_bad_signature) == (1, 1, 1, 1)
    assert rx.stats.rejected_signature == 3 and rx.stats.rx_frames == 1


def test_reordered_frames_of_one_stream_are_rejected_other_streams_are_independent():
    rx = _rx()
    a = codec(1, 191, KEY, link_id=0, ticks=T0)
    b = codec(1, 191, KEY, link_id=1, ticks=T0)
    fa = [a.encode(a.mav.heartbeat_encode(18, 8, 0, 0, 4)) for _ in range(3)]
    fb = b.encode(b.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert rx.check(fa[0]) is Verdict.OK and rx.check(fa[2]) is Verdict.OK
    assert rx.check(fa[1]) is Verdict.REPLAY          # older than the newest on stream (1, 191, 0)
    assert rx.check(fb) is Verdict.OK                 # link id 1 is its own stream


def test_a_forged_frame_with_a_future_timestamp_cannot_block_the_real_stream():
    """pymavlink 2.4.50 stores the stream timestamp before checking the signature; we must not."""
    rx = MavlinkCodec(1, 1, signing=_rx())
    good = codec(1, 191, KEY, ticks=T0)
    forged = bytearray(good.encode(good.mav.heartbeat_encode(18, 8, 0, 0, 4)))
    forged[-12:-6] = b"\xff" * 6                       # timestamp 2^48 - 1, signature now wrong
    assert rx.decode(bytes(forged), end_of_packet=True) == []
    for _ in range(3):
        assert len(rx.decode(good.encode(good.mav.heartbeat_encode(18, 8, 0, 0, 4)), end_of_packet=True)) == 1


def test_pymavlink_own_check_is_poisoned_by_that_forged_frame():
    """Why we never hand the key to pymavlink's parser (fails once pymavlink fixes the order)."""
    good = codec(1, 191, KEY, ticks=T0)
    f_good = good.encode(good.mav.heartbeat_encode(18, 8, 0, 0, 4))
    forged = bytearray(f_good)
    forged[-12:-6] = b"\xff" * 6
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = KEY.secret
    mav.signing.timestamp = T0
    with pytest.raises(M.MAVError):
        mav.decode(bytearray(forged))
    with pytest.raises(M.MAVError):                    # the genuine frame is now refused
        mav.decode(bytearray(f_good))


def test_new_stream_must_be_within_one_minute_of_our_timestamp():
    rx = _rx()
    old = codec(1, 191, KEY, ticks=T0 - NEW_STREAM_WINDOW_TICKS - 10)
    ok = codec(2, 191, KEY, ticks=T0 - NEW_STREAM_WINDOW_TICKS + 10)
    assert rx.check(old.encode(old.mav.heartbeat_encode(18, 8, 0, 0, 4))) is Verdict.OLD_STREAM
    assert rx.check(ok.encode(ok.mav.heartbeat_encode(18, 8, 0, 0, 4))) is Verdict.OK


def test_streams_are_bounded():
    rx = _rx()
    for sysid in range(1, MAX_STREAMS + 3):
        c = codec(sysid, 191, KEY, ticks=T0)
        v = rx.check(c.encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4)))
        assert v is (Verdict.OK if sysid <= MAX_STREAMS else Verdict.TOO_MANY_STREAMS)
    assert len(rx.streams) == MAX_STREAMS


def test_px4_accepts_only_radio_status_adsb_and_collision_unsigned():
    rx = MavlinkCodec(1, 1, signing=_rx())
    u = codec(1, 191)
    radio = u.encode(u.mav.radio_status_encode(1, 2, 3, 4, 5, 6, 7))
    hb = u.encode(u.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert len(rx.decode(radio, end_of_packet=True)) == 1
    assert rx.decode(hb, end_of_packet=True) == []
    v1 = M.MAVLink(None, srcSystem=1, srcComponent=191)
    v1_hb = v1.heartbeat_encode(18, 8, 0, 0, 4).pack(v1, force_mavlink1=True)
    assert v1_hb[0] == 0xFE and rx.decode(v1_hb, end_of_packet=True) == []   # MAVLink 1 cannot be signed


def test_optional_signing_accepts_everything_but_still_signs():
    rx = MavlinkCodec(1, 1, signing=_rx(require=False))
    u, f = codec(1, 191), codec(1, 191, OTHER_KEY, ticks=T0)
    assert len(rx.decode(u.encode(u.mav.heartbeat_encode(18, 8, 0, 0, 4)), end_of_packet=True)) == 1
    assert len(rx.decode(f.encode(f.mav.heartbeat_encode(18, 8, 0, 0, 4)), end_of_packet=True)) == 1
    assert rx.encode(rx.mav.heartbeat_encode(2, 12, 0, 0, 3))[2] & 1


def test_outgoing_timestamps_increase_even_when_the_clock_goes_back_and_follow_the_peer():
    clock = [T0]
    s = SigningState(KEY, now_ticks=lambda: clock[0])
    a = s.next_timestamp()
    clock[0] = T0 - 1000
    b = s.next_timestamp()
    assert b == a + 1
    peer = codec(1, 1, KEY, ticks=T0 + 500_000)
    assert s.check(peer.encode(peer.mav.heartbeat_encode(2, 12, 0, 0, 3))) is Verdict.OK
    assert s.next_timestamp() > T0 + 500_000           # raised to the newest accepted


# ------------------------------------------------------------------ keys
def test_key_repr_and_errors_never_show_the_secret(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    assert KEY_HEX not in repr(KEY) and KEY_HEX not in str(KEY)
    assert KEY_HEX.upper() not in repr(SigningState(KEY))
    p = write_key(tmp_path / "k", mode=0o644)
    with pytest.raises(SigningKeyError) as ei:
        load_key_file(p)
    assert KEY_HEX not in str(ei.value)
    p2 = write_key(tmp_path / "k2", KEY_HEX[:-1] + "g")
    with pytest.raises(SigningKeyError) as ei:
        load_key_file(p2)
    assert KEY_HEX[:40] not in str(ei.value)
    assert KEY_HEX not in caplog.text


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o606, 0o700 | 0o004])
def test_group_or_world_accessible_key_files_are_refused_with_the_fix(tmp_path, mode):
    p = write_key(tmp_path / "key.hex", mode=mode)
    with pytest.raises(SigningKeyError, match=r"chmod 600 .*key\.hex"):
        load_key_file(p)


def test_a_private_key_file_loads(tmp_path):
    for mode in (0o600, 0o400):
        p = write_key(tmp_path / f"k{mode:o}", mode=mode)
        assert load_key_file(p) == KEY


@pytest.mark.parametrize("text, match", [
    ("abc", "expected 64 hex digits"),
    ("zz" * 32, "other characters"),
    ("00" * 32, "all-zero"),
    (KEY_HEX + KEY_HEX, "expected 64 hex digits"),
])
def test_malformed_key_files_are_refused(tmp_path, text, match):
    with pytest.raises(SigningKeyError, match=match):
        load_key_file(write_key(tmp_path / "k", text))


def test_missing_symlinked_and_non_regular_key_files_are_refused(tmp_path):
    with pytest.raises(SigningKeyError, match="not found"):
        load_key_file(tmp_path / "nope")
    target = write_key(tmp_path / "real")
    os.symlink(target, tmp_path / "link")
    with pytest.raises(SigningKeyError, match="symbolic link"):
        load_key_file(tmp_path / "link")
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SigningKeyError):
        load_key_file(d)


def test_sitl_cli_refuses_a_readable_key_file(tmp_path, capsys):
    from sitl.cli import main
    p = write_key(tmp_path / "key", mode=0o644)
    assert main(["--signing-key", p, "--duration", "0.01", "--no-gcs"]) == 2
    err = capsys.readouterr().err
    assert "chmod 600" in err and KEY_HEX not in err


def test_signing_state_checks_its_arguments():
    with pytest.raises(TypeError):
        SigningState(KEY_HEX)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SigningState(KEY, 256)
    with pytest.raises(SigningKeyError):
        SigningKey(b"short")


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 2), st.integers(-5, 5)), max_size=40))
def test_accepted_timestamps_strictly_increase_per_stream_and_rejections_change_nothing(ops):
    """Random interleavings of genuine, re-timestamped, forged and replayed frames on 3 streams."""
    rx = _rx()
    senders = [codec(1, 191, KEY, link_id=i, ticks=T0) for i in range(3)]
    sent: list[bytes] = []
    last: dict = {}
    for kind, s, dt in ops:
        c = senders[s]
        if kind == 0 or not sent:
            f = c.encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4))
        elif kind == 1:
            f = sent[dt % len(sent)]                                        # replay
        elif kind == 2:
            f = bytes(sent[dt % len(sent)][:-12]) + (T0 + 10**6 + dt).to_bytes(6, "little") + b"\0" * 6
        else:
            f = codec(1, 191, OTHER_KEY, link_id=s, ticks=T0 + dt).encode(c.mav.heartbeat_encode(18, 8, 0, 0, 4))
        before = (dict(rx.streams), rx.timestamp)
        v = rx.check(f)
        n = len(f)
        key = (f[5], f[6], f[n - 13])
        ts = int.from_bytes(f[n - 12:n - 6], "little")
        if v is Verdict.OK:
            assert ts > last.get(key, -1)
            last[key] = ts
            sent.append(f)
        else:
            assert (dict(rx.streams), rx.timestamp) == before
