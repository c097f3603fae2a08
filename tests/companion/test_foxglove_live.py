"""``--foxglove`` live view: the recorder's channels served over the Foxglove WebSocket protocol.

Checked with a real WebSocket client (``websockets``) speaking the protocol as the Foxglove app
does: offer the subprotocols, read ``serverInfo`` and ``advertise`` (text JSON), send
``subscribe``, then read binary MessageData frames (opcode 0x01, u32 subscription id, u64 log
time, payload). foxglove-sdk 0.30 accepts ``foxglove.sdk.v1`` (the app offers it, and
``foxglove.websocket.v1`` alone is refused with HTTP 400), so the client offers both.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
import sys
import time

import pytest

from companion.recording.foxglove_live import FoxgloveLive, LiveViewError, parse_host_port
from companion.recording.mcap_recorder import McapRecorder
from companion.recording.replay import read_log

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 0x01
_MSG_DATA = struct.Struct("<BIQ")

_EST = {"t_boot_s": 1.0, "height_m": 1.0, "vz_up_m_s": 0.1, "roll_rad": 0.1, "pitch_rad": 0.0,
        "yaw_rad": 0.3, "north_m": 1.0, "east_m": 2.0, "down_m": -1.0, "valid": True}


def _log_tick(rec: McapRecorder, k: int) -> int:
    t_ns = 1_000_000_000 + k * 4_000_000
    rec.log("/core/tick", t_ns, {"t_ns": t_ns})
    rec.log("/estimate", t_ns, {**_EST, "height_m": 1.0 - 0.001 * k})
    rec.log("/control/setpoint", t_ns, {"roll_rate_rad_s": 0.01 * k, "pitch_rate_rad_s": 0.0,
                                        "yaw_rate_rad_s": 0.0, "thrust_norm": 0.5,
                                        "phase": "hold", "nan_field": math.nan})
    rec.log_mavlink("in", "ATTITUDE", {"time_boot_ms": k, "roll": 0.1}, b"\xfd\x01\x02", t_ns)
    rec.log("/loop/timing", t_ns, {"deadline_ns": t_ns, "start_ns": t_ns, "end_ns": t_ns + 1000,
                                   "missed": 0})
    return t_ns


def _wait(pred, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError("timed out")
        time.sleep(0.01)


async def _client(port: int, rec: McapRecorder, topics: set[str], n_more: int) -> tuple[dict, list]:
    """Connect, collect advertisements until ``topics`` are all there, subscribe to every channel,
    log ``n_more`` more ticks and collect the MessageData frames."""
    websockets = pytest.importorskip("websockets")
    from websockets.asyncio.client import connect
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                       open_timeout=10) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo" and info["name"] == "slope-lander"
        channels: dict[int, dict] = {}
        while not topics <= {c["topic"] for c in channels.values()}:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        subs = {i + 1: cid for i, cid in enumerate(sorted(channels))}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))
        await asyncio.sleep(0.3)                     # the subscription reaches the server
        for k in range(100, 100 + n_more):
            _log_tick(rec, k)
        frames = []
        t_end = time.monotonic() + 10
        want = {"/estimate", "/control/setpoint", "/pose", "/link/in/ATTITUDE"}
        while time.monotonic() < t_end:
            try:
                data = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                if want <= {channels[subs[f[0]]]["topic"] for f in frames} and len(frames) >= 5 * n_more:
                    break
                continue
            if isinstance(data, str):
                continue                             # (more advertisements / status)
            op, sub_id, log_time = _MSG_DATA.unpack_from(data)
            assert op == OP_MESSAGE_DATA
            frames.append((sub_id, log_time, json.loads(data[_MSG_DATA.size:])))
        return {subs_id: channels[cid] for subs_id, cid in subs.items()}, frames


def test_live_view_advertises_the_recording_channels_and_streams_messages(tmp_path):
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    p = tmp_path / "live.mcap"
    with FoxgloveLive("127.0.0.1", 0) as live:
        assert live.port > 0 and live.url == f"ws://127.0.0.1:{live.port}"
        with McapRecorder(p, live=live) as rec:
            for k in range(20):
                _log_tick(rec, k)
            _wait(lambda: live.sent >= 20 * 6)
            topics = {"/core/tick", "/estimate", "/control/setpoint", "/link/in/ATTITUDE",
                      "/loop/timing", "/pose", "/tf"}
            by_sub, frames = asyncio.run(_client(live.port, rec, topics, n_more=10))
        assert live.errors == 0
    # every advertised channel is JSON with a jsonschema schema, as in the file
    run = read_log(p, include_link=True)
    from mcap.reader import make_reader
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    file_channels = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data)
                     for c in summary.channels.values()}
    advertised = {c["topic"]: c for c in by_sub.values()}
    assert set(advertised) <= set(file_channels)
    assert set(file_channels) - set(advertised) <= {"/recorder/stats"}   # (written at the first flush)
    for topic, c in advertised.items():
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema", c
        name, data = file_channels[topic]
        assert c["schemaName"] == name
        assert json.loads(c["schema"]) == json.loads(data)
    # the streamed messages are the recorded ones (same bytes -> same JSON, same log_time)
    got: dict[str, list] = {}
    for sub_id, log_time, msg in frames:
        got.setdefault(by_sub[sub_id]["topic"], []).append((log_time, msg))
    assert len(got["/estimate"]) == 10 and len(got["/control/setpoint"]) == 10
    rec_est = dict(run.messages("/estimate"))
    for t, msg in got["/estimate"]:
        assert msg == rec_est[t]
    sp = got["/control/setpoint"][-1][1]
    assert sp["roll_rate_rad_s"] == pytest.approx(0.01 * 109) and sp["nan_field"] is None  # JSON null
    pose = got["/pose"][-1][1]
    assert pose["frame_id"] == "ned" and set(pose["pose"]["orientation"]) == set("xyzw")
    att = got["/link/in/ATTITUDE"][-1][1]
    assert att["raw_hex"] == "fd0102" and att["time_boot_ms"] == 109


def test_live_view_without_a_file(tmp_path):
    pytest.importorskip("foxglove")
    with FoxgloveLive("127.0.0.1", 0) as live:
        rec = McapRecorder(None, live=live)
        for k in range(5):
            _log_tick(rec, k)
        rec.close()
        assert rec.path is None and live.sent >= 5 * 6 and rec.stats.written >= 30
    assert list(tmp_path.iterdir()) == []


def test_recorder_needs_a_path_or_a_live_view():
    with pytest.raises(ValueError, match="path or a live view"):
        McapRecorder(None)


@pytest.mark.parametrize("spec,expected", [("8765", ("127.0.0.1", 8765)),
                                           ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                           ("[::1]:0", ("::1", 0)), (":8765", ("127.0.0.1", 8765))])
def test_parse_host_port(spec, expected):
    assert parse_host_port(spec) == expected


@pytest.mark.parametrize("spec", ["", "abc", "host:", "70000", "1.2.3.4:-1"])
def test_parse_host_port_bad(spec):
    with pytest.raises(LiveViewError, match=r"--foxglove"):
        parse_host_port(spec)


def test_port_in_use_is_a_one_line_error():
    pytest.importorskip("foxglove")
    with FoxgloveLive("127.0.0.1", 0) as live:
        with pytest.raises(LiveViewError, match="cannot start the Foxglove server") as ei:
            FoxgloveLive("127.0.0.1", live.port)
        assert "\n" not in str(ei.value)


def test_missing_sdk_is_a_clear_one_line_error(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "foxglove", None)       # import foxglove -> ImportError
    with pytest.raises(LiveViewError, match="needs the foxglove-sdk package"):
        FoxgloveLive("127.0.0.1", 0)
    from companion.cli import main
    assert main(["demo", "--foxglove", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("companion demo: --foxglove needs the foxglove-sdk package "
                   "(pip install 'foxglove-sdk>=0.30')")
