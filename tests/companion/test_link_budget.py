"""The link budget (companion.link.budget): frame sizes, the plan per baud rate, the refusal."""

from __future__ import annotations

import dataclasses
import json

import pytest

from companion.config import AppConfig, LinkConfig
from companion.errors import ConfigError
from companion.link.budget import (ATTITUDE, DISTANCE_SENSOR, GLOBAL_POSITION_INT, HIGHRES_IMU,
                                   LOCAL_POSITION_NED, ODOMETRY, LinkLimits, budget_for_config,
                                   plan_budget, stream_needs)
from mavcommon.frames import frame_bytes


def _budget(baud: int, **link):
    cfg = AppConfig(link=LinkConfig(**link)) if link else AppConfig()
    return budget_for_config(cfg, f"serial:///dev/ttyS1:{baud}")


def test_frame_sizes_are_the_full_payload_plus_header_and_crc():
    assert frame_bytes(ATTITUDE) == 28 + 12
    assert frame_bytes(HIGHRES_IMU) == 63 + 12
    assert frame_bytes(ATTITUDE, signed=True) == 28 + 12 + 13
    assert frame_bytes(ODOMETRY) == 233 + 12


def test_needs_follow_the_controller_bandwidths():
    needs = {n.msg_id: n for n in stream_needs(AppConfig())}
    assert needs[ATTITUDE].min_hz == 250        # 50 rad/s observer pole, held-sample lag 0.1 rad
    assert needs[DISTANCE_SENSOR].min_hz == 20  # 5 samples per period of the 25 rad/s height pole
    assert needs[LOCAL_POSITION_NED].min_hz == 30
    slow = AppConfig(loop=dataclasses.replace(AppConfig().loop, rate_hz=100.0))
    assert {n.msg_id: n for n in stream_needs(slow)}[ATTITUDE].min_hz == 100  # never above the loop


def test_921600_carries_everything_as_configured():
    b = _budget(921600)
    assert b.ok and b.mode == "as configured"
    assert b.stream_rates[ATTITUDE] == 250 and b.stream_rates[LOCAL_POSITION_NED] == 100
    assert b.bytes_s("down") <= 0.8 * 46080 and b.bytes_s("up") == pytest.approx(250 * 51 + 21)


def test_460800_switches_off_unread_streams_and_lowers_to_at_least_the_minimum():
    b = _budget(460800)
    assert b.ok and b.mode == "reduced rates"
    assert b.stream_rates[ATTITUDE] == 250                 # the observer's rate is never traded
    assert b.stream_rates[ODOMETRY] == 0                   # not read: switched off explicitly
    assert b.stream_rates[GLOBAL_POSITION_INT] == 1.0      # the full mission reads it once
    assert 30 <= b.stream_rates[LOCAL_POSITION_NED] < 100
    assert 20 <= b.stream_rates[DISTANCE_SENSOR] <= 50
    assert b.bytes_s("down") <= 0.8 * 23040


@pytest.mark.parametrize("baud", [230400, 115200, 57600])
def test_slow_links_are_refused_with_one_line(baud):
    b = _budget(baud)
    assert not b.ok and b.mode == "refused"
    assert "\n" not in b.reason and f"{baud} baud cannot carry a safe landing" in b.reason


def test_57600_names_the_uplink_and_that_no_loop_rate_fits():
    b = _budget(57600)
    assert "SET_ATTITUDE_TARGET at 250 Hz" in b.reason and "no loop rate fits" in b.reason


def test_mav_rate_at_the_line_rate_lets_230400_land_reduced():
    assert _budget(230400, mav_rate_bytes_s=23040.0).ok


def test_udp_has_no_limit_unless_configured():
    cfg = AppConfig()
    assert budget_for_config(cfg).limits.baud == 0 and budget_for_config(cfg).ok
    cfg = AppConfig(link=LinkConfig(budget_baud=57600))
    assert not budget_for_config(cfg).ok


def test_signing_adds_13_bytes_a_frame():
    needs = stream_needs(AppConfig())
    plain = plan_budget(needs, 250.0, LinkLimits(baud=921600))
    signed = plan_budget(needs, 250.0, LinkLimits(baud=921600, signed=True))
    assert signed.bytes_s("up") - plain.bytes_s("up") == pytest.approx(13 * 251)


def test_budget_serialises_for_the_log():
    d = json.loads(json.dumps(_budget(460800).to_dict()))
    assert d["ok"] and d["baud"] == 460800 and d["rows"][0]["name"] == "SET_ATTITUDE_TARGET"
    assert d["summary"].startswith("link budget (460800 baud)")


def test_config_keys_are_validated():
    with pytest.raises(ConfigError, match="link.budget_margin"):
        LinkConfig(budget_margin=1.5)
    with pytest.raises(ConfigError, match="link.mav_rate_bytes_s"):
        LinkConfig(mav_rate_bytes_s=-1.0)


def test_fly_refuses_a_57600_radio_before_it_opens_the_port(capsys):
    from companion.cli import main
    rc = main(["fly", "--takeover", "--connect", "serial:///dev/nonexistent-radio:57600"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("companion fly: link budget: 57600 baud cannot carry a safe landing: ")


def test_report_shows_the_logged_budget():
    from companion.recording.report import _link_budget_section
    b = _budget(460800)
    lines = _link_budget_section({"summary": b.summary(), "json": json.dumps(b.to_dict())})
    assert lines[1] == "## Link budget" and lines[3] == b.summary()
    assert "| up | SET_ATTITUDE_TARGET | 250 | 51 | 12750 | at the loop rate |" in lines
    assert _link_budget_section(None) == []
