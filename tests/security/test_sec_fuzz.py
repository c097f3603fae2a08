"""Property-based fuzzing (hypothesis, CI budget) of every parser that reads outside input.

The targets live in ``fuzz_targets.py``; ``fuzz_long.py`` runs them for much longer (atheris when
installed). Each example must return normally: no exception, no stall (hypothesis deadline), no
unbounded buffer, no non-finite or out-of-limit setpoint, no non-finite motor output.
"""

from __future__ import annotations

import logging

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import fuzz_targets as ft

CI = settings(max_examples=40, deadline=2000, suppress_health_check=[HealthCheck.too_slow],
              database=None)
blobs = st.binary(max_size=600)


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.CRITICAL)   # the parsers log what they drop; we only want the verdict


@pytest.fixture(scope="module")
def warm_core():
    """Build the cached hover core once, outside hypothesis' per-example deadline (it runs a
    short SITL hover; on a loaded machine that alone took > 2 s and failed the first example)."""
    ft._warm_core()


@pytest.fixture(scope="module")
def sample_log():
    """The cached sample MCAP log (a short lockstep run), built outside the deadline."""
    ft._sample_log()


@CI
@given(blobs)
@example(b"\xfd\xff\x01" + b"\x00" * 300)
@example(b"\xfe\x09" + b"\xfd" * 40)
@example(bytes(range(256)) * 2)
def test_codec_never_raises_and_keeps_at_most_one_partial_frame(data):
    ft.target_codec(data)


@settings(CI, max_examples=25)
@given(blobs)
@example(b"\x00" * 200)
@example(b"\x02" + b"\x00" * 50 + b"\x02" + b"\xff" * 50)
def test_link_input_never_puts_a_bad_number_into_a_setpoint(warm_core, data):
    ft.target_link(data)


@settings(CI, max_examples=25)
@given(blobs)
@example(b"\x01" + b"\x00" * 100)
@example(b"\x02" * 200)
def test_sitl_mavlink_input_never_raises_or_makes_motors_non_finite(data):
    ft.target_sitl(data)


@CI
@given(blobs)
@example(b"1\t1\tMAV_FWDEXTSP\tnan\t6\n")
@example(b"\xff" + bytes(range(255)))
@example(b"1 1 COM_OF_LOSS_T 1e400 9")
def test_params_reader_raises_only_param_file_error(data):
    ft.target_params(data)


@CI
@given(blobs)
@example(b"[link]\nsysid = 1e309\n")
@example(b"\xff" + bytes(range(255)))
@example(b"[controller]\nlimits = 3\n")
def test_config_loader_raises_only_config_error(data):
    ft.target_config(data)


@settings(CI, max_examples=30)
@given(blobs)
@example(b"\x01\x00\x10")
@example(b"\x03\x00\x01" + b"\x89MCAP0\r\n" * 8)
def test_mcap_reader_raises_only_replay_error(sample_log, data):
    ft.target_mcap(data)


def test_codec_unknown_id_garbage_header_cannot_swallow_a_real_frame():
    """Found by hypothesis (tests/companion/test_codec.py): a v1 header of an unknown message id
    whose length ended exactly at the datagram end hid the real frame behind it."""
    from mavcommon.codec import MavlinkCodec
    tx, rx = MavlinkCodec(1, 191), MavlinkCodec(1, 1)
    frame = tx.encode(tx.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert len(rx.decode(b"\xfe\x15\x00\x00\x00X\x00\x00" + frame, end_of_packet=True)) == 1
