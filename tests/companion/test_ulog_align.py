"""PX4 ULog beside the MCAP: the clock alignment on synthetic pairs, a written ULog read back, the
``companion report --ulog`` figures and keys, and its one-line errors."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.recording.errors import ReplayError
from companion.recording.ulog_align import ULOG_MAGIC, fit_alignment, load_ulog, truth_touchdown
from tests.companion.test_replay import stub_controller, synthetic_flight  # noqa: F401 (fixture)

pytest.importorskip("pyulog")


# ----------------------------------------------------------------------------- a tiny ULog writer
def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def write_ulog(path: Path, topics: dict[str, tuple[str, list[tuple]]], t0_us: int = 0) -> None:
    """A version-1 ULog: ``topics[name] = (format fields "type name;...", rows)``, rows start with
    the uint64 timestamp; all values packed as the format says (uint64_t/float/uint8_t only)."""
    codes = {"uint64_t": "Q", "float": "f", "uint8_t": "B"}
    out = bytearray(ULOG_MAGIC + b"\x01" + struct.pack("<Q", t0_us))
    out += _msg(b"B", bytes(8) + bytes(8) + bytes(24))
    layouts = {}
    for name, (fmt, _) in topics.items():
        out += _msg(b"F", f"{name}:{fmt}".encode())
        layouts[name] = "<" + "".join(codes[f.split()[0]] for f in fmt.strip(";").split(";"))
    for msg_id, name in enumerate(topics):
        out += _msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
    rows = sorted((r[0], i, r) for i, (_, (_, rs)) in enumerate(topics.items()) for r in rs)
    names = list(topics)
    for _, i, r in rows:
        out += _msg(b"D", struct.pack("<H", i) + struct.pack(layouts[names[i]], *r))
    path.write_bytes(bytes(out))


def synthetic_ulog(path: Path, boot0_s: float = 100.0, dur_s: float = 7.0) -> None:
    """Attitude, land detector, status and ground truth (a descent to rest at 5 s) of a flight."""
    ts = np.arange(boot0_s, boot0_s + dur_s, 0.01)
    att = [(int(t * 1e6), 1.0, 0.0, 0.0, 0.0) for t in ts]
    z = [-max(0.0, 1.0 - max(0.0, t - boot0_s - 3.0) / 2.0) for t in ts]
    gt = [(int(t * 1e6), 0.01 * (t - boot0_s), 0.0, zz, 0.5 if -zz > 0 else 0.0) for t, zz in zip(ts, z)]
    land = [(int(t * 1e6), int(t > boot0_s + 5.5)) for t in ts[::50]]
    status = [(int(t * 1e6), 14 if t < boot0_s + 5.5 else 18, 2 if t < boot0_s + 6.0 else 1) for t in ts[::50]]
    f4 = "uint64_t timestamp;float q[0];float q[1];float q[2];float q[3];"
    write_ulog(path, {
        "vehicle_attitude": (f4, att),
        "vehicle_attitude_groundtruth": (f4, att),
        "vehicle_local_position_groundtruth": ("uint64_t timestamp;float x;float y;float z;float vz;", gt),
        "vehicle_land_detected": ("uint64_t timestamp;uint8_t landed;", land),
        "vehicle_status": ("uint64_t timestamp;uint8_t nav_state;uint8_t arming_state;", status),
    }, t0_us=int(boot0_s * 1e6))


# ----------------------------------------------------------------------------- alignment
def test_constant_offset_with_latency_jitter_is_recovered_within_the_bound():
    rng = np.random.default_rng(1)
    boot = np.sort(rng.uniform(20.0, 60.0, 8000))
    offset = 4338.0994
    latency = 0.0003 + rng.exponential(0.004, boot.size)            # never negative
    recv = boot + offset + latency
    al = fit_alignment(recv, np.round(boot, 3))                      # ms fields, like time_boot_ms
    err = al.to_companion(boot) - (boot + offset)
    assert np.max(np.abs(err)) <= al.uncertainty_s + 0.0003 + 1e-3
    assert abs(al.px4_clock_lag_s) < 2e-3 and al.latency_p50_s > 0


def test_px4_clock_stalls_are_followed_step_by_step():
    """SIH lockstep under load: PX4's clock stops for 0.1 s now and then; the offset grows in steps."""
    rng = np.random.default_rng(2)
    boot = np.arange(10.0, 30.0, 0.004)
    offset = 50.0 + 0.1 * np.floor((boot - 10.0) / 2.0)           # +100 ms every 2 s of boot time
    recv = boot + offset + 0.0002 + rng.exponential(0.003, boot.size)
    al = fit_alignment(recv, boot, window_s=0.25)
    inside = np.abs(((boot - 10.0) % 2.0) - 1.0) < 0.7              # away from the steps
    err = al.to_companion(boot[inside]) - (boot + offset)[inside]
    assert np.max(np.abs(err)) < 0.003 + al.uncertainty_s
    assert al.px4_clock_lag_s == pytest.approx(0.9, abs=0.01)
    back = al.to_boot(al.to_companion(boot[inside]))
    assert np.max(np.abs(back - boot[inside])) < 1e-6


def test_too_few_pairs_is_a_value_error():
    with pytest.raises(ValueError):
        fit_alignment(np.array([1.0]), np.array([0.5]))


# ----------------------------------------------------------------------------- ULog reading
def test_written_ulog_reads_back_and_gives_the_truth_touchdown(tmp_path):
    p = tmp_path / "px4.ulg"
    synthetic_ulog(p)
    u = load_ulog(p)
    t, q0 = u.get("vehicle_attitude", "q[0]")
    assert t[0] == pytest.approx(100.0) and np.all(q0 == 1.0)
    td = truth_touchdown(u, 100.5)
    assert td is not None and td.t_boot_s == pytest.approx(105.0 - 0.04, abs=0.011)  # 2 cm above rest at 0.5 m/s
    assert td.v_down_m_s == pytest.approx(0.5) and td.tilt_mrad == pytest.approx(0.0, abs=1e-6)
    assert td.drift_m == pytest.approx(0.045, abs=0.002)


@pytest.mark.parametrize("make, match", [
    (lambda p: p.write_text("not a ulog at all\n"), "not a PX4 ULog"),
    (lambda p: None, "not found"),
    (lambda p: p.mkdir(), "directory"),
])
def test_bad_ulog_files_raise_one_line_errors(tmp_path, make, match):
    p = tmp_path / "x.ulg"
    make(p)
    with pytest.raises(ReplayError, match=match):
        load_ulog(p)


def test_truncated_ulog_before_its_data_is_an_error_and_after_reads_the_part(tmp_path):
    full = tmp_path / "full.ulg"
    synthetic_ulog(full)
    data = full.read_bytes()
    first_d = data.index(b"D", data.index(b"vehicle_status", data.index(b"A")))   # first data message
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:first_d - 10])
    with pytest.raises(ReplayError, match="no data"):
        load_ulog(cut)
    cut.write_bytes(data[: len(data) // 2 + 7])                    # mid-message
    u = load_ulog(cut)
    assert 0 < u.topics["vehicle_attitude"]["t_s"].size < 700


# ----------------------------------------------------------------------------- the report
@pytest.fixture
def flight(tmp_path, stub_controller) -> Path:
    p = tmp_path / "flight.mcap"
    synthetic_flight(p)                       # /estimate.t_boot_s = 100 s + log time
    return p


def test_report_with_ulog_adds_px4_figures_and_keys(flight, tmp_path, capsys):
    from companion.recording.replay_cli import main_report
    ulg = tmp_path / "px4.ulg"
    synthetic_ulog(ulg)
    out = tmp_path / "rep"
    assert main_report([str(flight), "--out", str(out), "--ulog", str(ulg), "--no-replay"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"px4_height.png", "px4_attitude.png", "px4_rates.png", "px4_thrust.png", "px4_status.png",
            "px4_alignment.png", "px4.json", "summary.md"} <= names
    d = json.loads((out / "px4.json").read_text())
    assert d["px4_align_offset_first_s"] == pytest.approx(-100.0, abs=0.005)
    assert d["px4_align_px4_clock_lag_s"] == pytest.approx(0.0, abs=0.005)
    assert d["px4_landed_t_s"] == pytest.approx(5.5, abs=0.6)
    md = (out / "summary.md").read_text()
    assert "| clock offset companion − PX4 boot, first window |" in md
    assert "![px4_height](px4_height.png)" in md


def test_report_with_bad_or_foreign_ulog_exits_2_with_one_line(flight, tmp_path, capsys):
    from companion.recording.replay_cli import main_report
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(4))              # header cut short
    other = tmp_path / "other.ulg"
    synthetic_ulog(other, boot0_s=5000.0)                            # another boot: no overlap
    for f in (bad, tmp_path / "missing.ulg", other):
        assert main_report([str(flight), "--out", str(tmp_path / "r"), "--ulog", str(f), "--no-replay"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("companion report: ") for e in err), err
    assert "does not overlap" in err[2]


def test_alignment_pairs_take_link_timesync_requests_core_samples_and_estimates():
    from types import SimpleNamespace

    from companion.recording.ulog_align import alignment_pairs
    msgs = {"/link/in/ATTITUDE": [(2_000_000_000, {"time_boot_ms": 1500})],
            "/link/in/TIMESYNC": [(3_000_000_000, {"tc1": 0, "ts1": 2_500_000_000}),
                                  (3_100_000_000, {"tc1": 5, "ts1": 1})],        # a reply: not PX4's clock
            "/estimate": [(4_000_000_000, {"t_boot_s": 3.5}), (4_100_000_000, {"t_boot_s": None})]}
    recv, boot, used = alignment_pairs(lambda t: msgs.get(t, []),
                                       [(3_500_000_000, SimpleNamespace(t_boot_s=3.0)),
                                        (3_600_000_000, SimpleNamespace(t_boot_s=math.nan))])
    assert used == {"/link/in/ATTITUDE": 1, "/link/in/TIMESYNC": 1, "/core/sample": 1, "/estimate": 1}
    assert np.allclose(recv - boot, 0.5) and np.allclose(np.sort(boot), [1.5, 2.5, 3.0, 3.5])
