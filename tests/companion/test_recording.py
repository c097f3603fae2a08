"""McapRecorder: round trip, schemas Foxglove can parse, NaN handling, drops, crash safety."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from companion.recording.log_handler import McapLogHandler
from companion.recording.mcap_recorder import McapRecorder, RecordingError
from companion.recording.replay import read_log

REPO = Path(__file__).resolve().parents[2]


def _read_all(path: Path):
    """Read with the standard mcap reader (needs a complete file): summary, metadata, messages."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        att = {a.name: (a.media_type, a.data) for a in r.iter_attachments()}
        msgs = [(ch.topic, sch, m, json.loads(m.data))
                for sch, ch, m in r.iter_messages(log_time_order=False)]
    return summary, meta, att, msgs


_FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _check_foxglove_jsonschema(schema: dict, where: str) -> None:
    """The subset of JSON Schema that Foxglove's parseJsonSchema accepts (it throws otherwise)."""
    assert schema.get("type") == "object", where
    for name, prop in schema["properties"].items():
        path = f"{where}.{name}"
        if "oneOf" in prop:
            assert all(isinstance(alt.get("const"), (int, float)) for alt in prop["oneOf"]), path
            continue
        assert prop.get("type") in _FOXGLOVE_TYPES, (path, prop)
        if prop["type"] == "object":
            _check_foxglove_jsonschema(prop, path)
        if prop["type"] == "array":
            item = prop["items"]
            assert item.get("type") in {"boolean", "string", "number", "integer", "object"}, path
            if item["type"] == "object":
                _check_foxglove_jsonschema(item, path)


def test_recorder_round_trip_topics_schemas_values(tmp_path):
    p = tmp_path / "rt.mcap"
    with McapRecorder(p, run_metadata={"seed": 7, "vehicle": "x500", "slope_roll_deg": 10.0}) as rec:
        rec.metadata("config_json", {"config": '{"a": 1}', "rc_enabled": "true"})
        rec.attach("params.params", "text/plain", b"1\t1\tCOM_OF_LOSS_T\t0.5\t9\n")
        for i in range(50):
            t = 1_000_000_000 + i * 4_000_000
            rec.log("/control/setpoint", t, {"roll_rate_rad_s": 0.1 * i, "pitch_rate_rad_s": -0.0,
                                             "yaw_rate_rad_s": 0, "thrust_norm": 0.5, "phase": "hold"})
            rec.log("/estimate", t, {"height_m": math.nan if i == 3 else 1.0 - 0.01 * i,
                                     "roll_rad": 0.1, "pitch_rad": 0.0, "yaw_rad": 0.2,
                                     "north_m": 0.5, "east_m": -0.5, "down_m": -1.0, "valid": True,
                                     "vec": [1.0, math.inf, -math.inf]})
            rec.log_mavlink("in", "ATTITUDE", {"mavpackettype": "ATTITUDE", "time_boot_ms": i,
                                               "roll": 0.25, "q": [1.0, 0.0, 0.0, 0.0],
                                               "param_value": b"\x01\x02\xff"}, b"\xfd\x1c\x00", t)
        rec.log_mavlink("out", "SET_ATTITUDE_TARGET", {"type_mask": 128, "thrust": 0.5}, b"", t)
    summary, meta, att, msgs = _read_all(p)
    topics = {ch.topic for ch in summary.channels.values()}
    assert {"/control/setpoint", "/estimate", "/pose", "/tf", "/link/in/ATTITUDE",
            "/link/out/SET_ATTITUDE_TARGET", "/recorder/stats"} <= topics
    # one schema per topic, jsonschema + json, parseable by Foxglove
    by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert len({s.id for s in by_topic.values()}) == len(by_topic)
    for topic, sch in by_topic.items():
        assert sch.encoding == "jsonschema"
        _check_foxglove_jsonschema(json.loads(sch.data), topic)
    assert all(ch.message_encoding == "json" for ch in summary.channels.values())
    assert by_topic["/pose"].name == "foxglove.PoseInFrame"
    assert by_topic["/tf"].name == "foxglove.FrameTransform"
    est_schema = json.loads(by_topic["/estimate"].data)
    assert est_schema["properties"]["height_m"] == {"type": "number"}
    assert est_schema["properties"]["valid"] == {"type": "boolean"}
    assert est_schema["properties"]["vec"] == {"type": "array", "items": {"type": "number"}}
    assert json.loads(by_topic["/control/setpoint"].data)["properties"]["phase"] == {"type": "string"}
    # values
    est = [(m, d) for tp, _, m, d in msgs if tp == "/estimate"]
    assert len(est) == 50
    assert est[3][1]["height_m"] is None                   # NaN -> null
    assert est[0][1]["vec"] == [1.0, None, None] and est[0][1]["_nonfinite"] == "vec.1=inf;vec.2=-inf"
    assert est[5][1]["height_m"] == 1.0 - 0.05
    assert est[5][0].log_time == est[5][0].publish_time == 1_000_000_000 + 5 * 4_000_000
    sp = [d for tp, _, _, d in msgs if tp == "/control/setpoint"]
    assert sp[7]["roll_rate_rad_s"] == 0.1 * 7 and sp[7]["phase"] == "hold"
    att_msgs = [d for tp, _, _, d in msgs if tp == "/link/in/ATTITUDE"]
    assert att_msgs[0]["param_value"] == "0102ff" and att_msgs[0]["raw_hex"] == "fd1c00"
    assert att_msgs[0]["q"] == [1.0, 0.0, 0.0, 0.0]
    pose = [d for tp, _, _, d in msgs if tp == "/pose"][0]
    assert pose["frame_id"] == "ned" and pose["timestamp"] == {"sec": 1, "nsec": 0}
    q = pose["pose"]["orientation"]
    assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0)
    # global sequence in write order
    seqs = [m.sequence for _, _, m, _ in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # metadata and attachments
    assert meta["run"]["seed"] == "7" and meta["run"]["vehicle"] == "x500"
    assert meta["run"]["slope_roll_deg"] == "10.0"
    for key in ("start_wall_time", "git_revision", "version_mcap", "python"):
        assert meta["run"][key]
    assert meta["config_json"] == {"config": '{"a": 1}', "rc_enabled": "true"}
    assert att["params.params"] == ("text/plain", b"1\t1\tCOM_OF_LOSS_T\t0.5\t9\n")
    stats = json.loads(meta["recorder_stats"]["dropped"])
    assert stats == 0


def _top_level_opcodes(data: bytes) -> list[int]:
    import struct
    off, ops = 8, []
    while off + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, off)
        ops.append(op)
        off += 9 + length
    return ops


def test_recorder_metadata_is_at_the_start_of_the_file(tmp_path):
    """Metadata/attachments precede the first chunk, so they survive a crash."""
    p = tmp_path / "m.mcap"
    with McapRecorder(p) as rec:
        rec.metadata("config_json", {"config": "{}", "rc_enabled": "false"})
        rec.attach("cfg.toml", "application/toml", b"x = 1\n")
        for i in range(100):
            rec.log("/a", i, {"x": i})
    ops = _top_level_opcodes(p.read_bytes())
    first_chunk = ops.index(0x06)
    assert ops[0] == 0x01                                   # header
    assert ops[1:first_chunk].count(0x0C) >= 2              # run + config_json
    assert 0x09 in ops[1:first_chunk]                       # the attachment
    run = read_log(p)
    assert run.metadata["config_json"]["rc_enabled"] == "false"
    assert run.attachments["cfg.toml"] == ("application/toml", b"x = 1\n")


def test_recorder_type_change_is_null_and_counted(tmp_path):
    p = tmp_path / "tc.mcap"
    with McapRecorder(p) as rec:
        rec.log("/x", 1, {"a": 1.0, "b": "s"})
        rec.log("/x", 2, {"a": "oops", "b": "t"})
        rec.log("/x", 3, {"a": 2, "b": None, "c": True})       # int is a number; None fits; new field kept
        rec.log("/x", 4, {"a": [1], "b": "u"})
    st = rec.stats
    assert st.type_changes == {"/x.a": 2}
    assert st.extra_fields == 1
    _, _, _, msgs = _read_all(p)
    vals = [d for tp, _, _, d in msgs if tp == "/x"]
    assert vals == [{"a": 1.0, "b": "s"}, {"a": None, "b": "t"}, {"a": 2, "b": None, "c": True},
                    {"a": None, "b": "u"}]


def test_recorder_survives_bad_messages(tmp_path):
    p = tmp_path / "bad.mcap"
    with McapRecorder(p) as rec:
        rec.log("/a", 1.5e9, {"x": 1})                     # float time: written as int ns
        rec.log("/b", 2, {"obj": object(), "n": -1})        # unknown type: its str()
        rec.log("/c", 3, {(1, 2): 3})                       # unencodable key: skipped, counted
        rec.log("/a", -5, {"x": 2})                         # negative time: clamped, counted
        rec.log("/a", 4, {"x": 3})
    st = rec.stats
    assert st.encode_errors == 1 and st.negative_times == 1
    _, _, _, msgs = _read_all(p)
    got = [(tp, m.log_time, d) for tp, _, m, d in msgs if tp in ("/a", "/b", "/c")]
    assert [g[0] for g in got] == ["/a", "/b", "/a", "/a"]
    assert got[0][1] == 1_500_000_000 and got[2][1] == 0
    assert got[1][2]["obj"].startswith("<object object")


class _SlowRecorder(McapRecorder):
    poll_interval_s = 30.0        # the writer does not drain until woken (close or a blocked log)


def test_recorder_drops_and_counts_when_queue_full(tmp_path):
    p = tmp_path / "drop.mcap"
    rec = _SlowRecorder(p, queue_max=100)
    t0 = time.perf_counter()
    for i in range(1000):
        rec.log("/a", i, {"i": i})
    for i in range(10):
        rec.log_mavlink("in", "HEARTBEAT", {"x": 1}, b"\x00", 1000 + i)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5                       # never blocked
    assert rec.stats.dropped == 910
    rec.close()
    rec.close()                                # idempotent
    rec.log("/a", 5000, {"i": 0})
    assert rec.stats.dropped_after_close == 1
    _, meta, _, msgs = _read_all(p)
    got = [d["i"] for tp, _, _, d in msgs if tp == "/a"]
    assert got == list(range(100))             # the first 100 kept, the rest dropped (newest lost)
    assert json.loads(meta["recorder_stats"]["dropped"]) == 910
    last_stats = [d for tp, _, _, d in msgs if tp == "/recorder/stats"][-1]
    assert last_stats["dropped"] == 910


def test_recorder_block_when_full_is_lossless(tmp_path):
    p = tmp_path / "block.mcap"
    with _SlowRecorder(p, queue_max=100, block_when_full=True) as rec:
        for i in range(1000):
            rec.log("/a", i, {"i": i})
    assert rec.stats.dropped == 0
    _, _, _, msgs = _read_all(p)
    assert [d["i"] for tp, _, _, d in msgs if tp == "/a"] == list(range(1000))


def _log_some(rec) -> None:
    rec.metadata("extra", {"k": 1})
    rec.attach("notes.txt", "text/plain", b"hello")
    for i in range(2000):
        rec.log("/a", i, {"i": i, "x": math.nan if i % 7 == 0 else i * 0.5,
                          "y": math.inf if i % 11 == 0 else -1.0, "z": None if i % 13 == 0 else "s"})
        if i % 10 == 0:
            rec.log_mavlink("in", "HEARTBEAT", {"type": 2}, b"\xfd\x09", i)


def test_recorder_inline_mode_writes_the_same_log_without_a_thread(tmp_path):
    """``threaded=False`` (lockstep): encoded on the caller's thread in batches, the same file content."""
    import threading
    before = threading.active_count()
    with McapRecorder(tmp_path / "t.mcap") as a:
        _log_some(a)
    with McapRecorder(tmp_path / "i.mcap", threaded=False) as b:
        assert threading.active_count() == before
        _log_some(b)
    ma, mb = _read_all(tmp_path / "t.mcap"), _read_all(tmp_path / "i.mcap")
    strip = lambda msgs: [(tp, m.log_time, d) for tp, _, m, d in msgs if tp != "/recorder/stats"]  # noqa: E731
    assert strip(mb[3]) == strip(ma[3]) and len(strip(mb[3])) == 2000 + 200
    assert mb[1]["extra"] == ma[1]["extra"] and mb[2] == ma[2]
    run = read_log(tmp_path / "i.mcap")
    assert not run.truncated and run.topic_counts["/a"] == 2000
    assert json.loads(mb[1]["recorder_stats"]["dropped"]) == 0


def test_recorder_inline_mode_writer_failure_never_reaches_the_caller(tmp_path, caplog):
    rec = McapRecorder(tmp_path / "f.mcap", threaded=False)

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    rec._writer.add_message = full
    with caplog.at_level(logging.ERROR):
        for i in range(3000):
            rec.log("/a", i, {"i": i})          # the batch write fails inside: nothing raised here
        assert rec.closed
        rec.close()
    assert "writer failed" in caplog.text and "No space left" in caplog.text


def test_recorder_log_is_cheap(tmp_path):
    """A tick's worth of log() calls costs microseconds (median of bursts: robust to VM noise)."""
    fields = {f"f{i}": float(i) for i in range(16)}
    bursts = []
    with McapRecorder(tmp_path / "c.mcap") as rec:
        for _ in range(300):
            t0 = time.perf_counter()
            for i in range(10):
                rec.log("/estimate", i, fields)
            bursts.append((time.perf_counter() - t0) / 10 * 1e6)
            time.sleep(0.0002)
    bursts.sort()
    assert bursts[len(bursts) // 2] < 10.0, bursts[len(bursts) // 2]   # ~0.5 µs on the dev VM


def test_recorder_log_is_a_copy(tmp_path):
    p = tmp_path / "copy.mcap"
    d = {"x": 1.0}
    with _SlowRecorder(p) as rec:
        rec.log("/a", 1, d)
        d["x"] = 2.0                            # caller reuses its dict before the writer ran
    _, _, _, msgs = _read_all(p)
    assert [m for tp, _, _, m in msgs if tp == "/a"] == [{"x": 1.0}]


def test_log_handler_forwards_foxglove_log(tmp_path):
    p = tmp_path / "log.mcap"
    logger = logging.getLogger("test.recording.handler")
    logger.propagate = False
    logger.setLevel(logging.DEBUG)
    with McapRecorder(p) as rec:
        h = McapLogHandler(rec)
        logger.addHandler(h)
        try:
            rec.log("/a", 5_000_000_123, {"x": 1})
            logger.warning("height %.1f m", 1.5)
            logger.debug("dbg")
        finally:
            logger.removeHandler(h)
    summary, _, _, msgs = _read_all(p)
    logs = [(m, d) for tp, _, m, d in msgs if tp == "/log"]
    assert [d["message"] for _, d in logs] == ["height 1.5 m", "dbg"]
    m, d = logs[0]
    assert d["level"] == 3 and d["name"] == "test.recording.handler"
    assert d["file"].endswith("test_recording.py") and d["line"] > 0
    assert m.log_time == 5_000_000_123 and d["timestamp"] == {"sec": 5, "nsec": 123}
    assert logs[1][1]["level"] == 1
    sch = [summary.schemas[c.schema_id] for c in summary.channels.values() if c.topic == "/log"][0]
    assert sch.name == "foxglove.Log"


def test_recorder_bad_path_is_a_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="cannot create log file"):
        McapRecorder(tmp_path / "no" / "such" / "dir" / "x.mcap")


_CHILD = textwrap.dedent("""
    import sys, time
    from companion.recording.mcap_recorder import McapRecorder
    rec = McapRecorder(sys.argv[1])
    rec.metadata("config_json", {"config": "{}", "rc_enabled": "true"})
    i = 0
    nxt = time.monotonic()
    while True:
        t = time.time_ns()
        rec.log("/test/counter", t, {"i": i, "x": 0.001 * i, "pad": "p" * 80})
        rec.log("/estimate", t, {"height_m": 1.0, "roll_rad": 0.0, "pitch_rad": 0.0, "yaw_rad": 0.0,
                                 "north_m": 0.0, "east_m": 0.0, "down_m": -1.0})
        if i % 100 == 0:
            print(t, i, flush=True)
        i += 1
        nxt += 0.001
        time.sleep(max(0.0, nxt - time.monotonic()))
""")


@pytest.mark.slow
def test_recorder_crash_loses_at_most_about_one_second(tmp_path):
    """SIGKILL a 1 kHz recorder after ~3.5 s: the footer-less file is readable up to <= 1.2 s before."""
    p = tmp_path / "crash.mcap"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(p)], stdout=subprocess.PIPE,
                             text=True, cwd=REPO)
    try:
        first = child.stdout.readline()
        assert first, "child produced no output"
        t_start = time.monotonic()
        while time.monotonic() - t_start < 3.5:
            line = child.stdout.readline()
            assert line, "child died early"
        os.kill(child.pid, signal.SIGKILL)
        kill_ns = time.time_ns()
    finally:
        child.kill()
        child.wait(10)
        child.stdout.close()
    run = read_log(p)
    assert run.truncated and run.notice.startswith("log truncated after")
    assert run.metadata["config_json"]["rc_enabled"] == "true"
    counter = [d["i"] for _, d in run.messages("/test/counter")]
    assert counter == list(range(len(counter)))          # nothing missing before the cut
    lost_s = (kill_ns - run.t_last_ns) * 1e-9
    assert 0.0 <= lost_s <= 1.2, lost_s
    assert len(counter) > 1500                            # ~3.5 s at 1 kHz minus <= 1.2 s


def test_recorder_keeps_chunk_indexes_packed_and_the_summary_intact(tmp_path):
    """Memory stays bounded per chunk: the Writer's ChunkIndex objects are packed to bytes at
    every flush, and the file's summary still indexes every chunk (the seeking reader uses it)."""
    p = tmp_path / "packed.mcap"
    rec = McapRecorder(p, chunk_size=4096, flush_interval_s=0.05)
    n = 0
    for burst in range(20):
        for i in range(200):
            rec.log(f"/t{i % 7}", n, {"i": n, "x": 0.5 * n})
            n += 1
        time.sleep(0.08)                        # let a flush (and the packing) happen
    held = rec._writer._Writer__chunk_indices
    assert len(held) <= 50 and rec._packed.count > 0       # old chunks packed into one entry
    rec.close()
    with open(p, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 20
        starts = [ci.chunk_start_offset for ci in summary.chunk_indexes]
        assert starts == sorted(starts) and len(set(starts)) == len(starts)
        got = [json.loads(m.data)["i"] for _, ch, m in r.iter_messages() if ch.topic.startswith("/t")]
    assert got == list(range(n))
    run = read_log(p)
    assert sum(run.topic_counts.get(f"/t{k}", 0) for k in range(7)) == n
