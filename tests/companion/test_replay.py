"""Replay: read a (possibly truncated) companion log, re-drive a fresh FlightCore, compare setpoints.

Most tests use a small deterministic stub controller (installed with monkeypatch) so that they test
the recording/replay machinery, not the landing controller; the end-to-end test at the bottom flies
``companion demo`` (real controller, SITL, MAVLink) when it is available.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from companion.clock import ManualClock
from companion.errors import CompanionError, ConfigError
from companion.recording.mcap_recorder import McapRecorder
from companion.recording.replay import CALL_COMMAND, CALL_SAMPLE, CALL_TICK, ReplayError, read_log, replay
from companion.recording.replay_cli import main_replay
from companion.types import (AttitudeSample, DistanceSample, LocalPositionSample, RateThrustSetpoint,
                             VehicleStatus)

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- stub controller
@dataclass(frozen=True)
class _StubPlan:
    t0_s: float
    tf_s: float
    h0: float


class StubController:
    """Deterministic, stateful (an integrator): any change in the call order changes its output.

    Same interface as ``companion.controller.pipeline.Controller``; reads two values of the real
    ``ControllerConfig`` (``roll.ref_alpha_1_s``, ``rc_enabled``) so that what-if overrides change its output.
    """

    touchdown_height_m = 0.1

    def __init__(self, cfg, slope, gear=None) -> None:
        self.k_roll = float(cfg.roll.ref_alpha_1_s) / 3.125
        self.k_height = 2.0
        self.rc = cfg.rc_enabled
        self.slope_roll = slope.roll_rad
        self.t0: float | None = None
        self.dur = 4.0
        self.h0 = 0.0
        self.i = 0.0
        self.v = 0.0

    def plan(self, est, t_s: float) -> _StubPlan:
        lp = self.compute_plan(self.plan_request(est, t_s))
        self.install_plan(lp)
        return lp

    def plan_request(self, est, t_s: float):
        return (est.height_m, t_s)

    def compute_plan(self, req) -> _StubPlan:
        return _StubPlan(req[1], req[1] + self.dur, req[0])

    def install_plan(self, lp) -> None:
        self.t0, self.h0 = lp.t0_s, lp.h0

    def step(self, est, t_s: float):
        if self.t0 is None:
            ref_h, ref_r = est.height_m, 0.0
        else:
            s = _smoothstep((t_s - self.t0) / self.dur)
            ref_h, ref_r = self.h0 * (1.0 - s), self.slope_roll * s
        eh, er = ref_h - est.height_m, ref_r - est.roll_rad
        self.i += eh * 0.004
        self.v = 0.9 * self.v + (0.1 * er if self.rc else 0.0)
        sp = RateThrustSetpoint(self.k_roll * er + self.v, -self.k_roll * est.pitch_rad, 0.0,
                                0.5 + self.k_height * eh + 0.5 * self.i - 0.1 * est.vz_up_m_s)
        return sp, _StubDiag((ref_h, ref_r, 0.0, 0.0), {
            "y_height": est.height_m, "y_ref_height": ref_h, "y_ref_roll": ref_r, "y_ref_pitch": 0.0,
            "v_roll": self.v, "delta_hat_roll": -self.v, "u0_height": eh})


class _StubDiag:
    """What the core needs of the controller's Diagnostics: ``y_ref`` and ``as_dict()``."""

    def __init__(self, y_ref: tuple[float, ...], values: dict[str, float]) -> None:
        self.y_ref = y_ref
        self._values = values

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)


def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3 - 2 * x)


@pytest.fixture
def stub_controller(monkeypatch):
    """Replace only the controller pipeline; configuration and core are the real ones."""
    mod = types.ModuleType("companion.controller.pipeline")
    mod.Controller = StubController
    monkeypatch.setitem(sys.modules, "companion.controller.pipeline", mod)
    return StubController


def install_stub_controller() -> None:
    """The stub in a fresh process (the CLI test): ``sys.modules`` as the fixture sets it."""
    mod = types.ModuleType("companion.controller.pipeline")
    mod.Controller = StubController
    sys.modules["companion.controller.pipeline"] = mod


# --------------------------------------------------------------------------- synthetic flight
class _DummyLink:
    status = None

    def send_rates(self, sp, t_boot_ms):
        pass


def synthetic_flight(path: Path, *, hold_s: float = 2.0, landing_s: float = 4.0, after_s: float = 0.6,
                     slope_roll_deg: float = 10.0, rate_hz: float = 250.0, seed: int = 0,
                     rc: bool = True, rec_kwargs: dict | None = None) -> None:
    """Write a log the way Mission does: samples, commands, ticks, outputs, link messages.

    The vehicle hovers ``hold_s``, then follows the landing reference (with noise) for ``landing_s``.
    Uses the Mission's own logging methods with a dummy link, so the format is the application's.
    """
    from companion.config import AppConfig, SlopeConfig, to_dict
    from companion.estimation.estimator import euler_to_dcm, slope_normal_ned
    from companion.mission import Mission

    cfg = dataclasses.replace(AppConfig(), slope=SlopeConfig(roll_deg=slope_roll_deg))
    rng = np.random.default_rng(seed)
    clock = ManualClock(0)
    with McapRecorder(path, run_metadata={"seed": seed, "vehicle": "synthetic"},
                      **(rec_kwargs or {})) as rec:
        m = Mission(cfg, _DummyLink(), clock, recorder=rec, rc_enabled=rc)
        rec.metadata("config_json", {"config": json.dumps(to_dict(cfg)), "rc_enabled": json.dumps(rc)})
        n = slope_normal_ned(math.radians(slope_roll_deg), 0.0)
        mount = cfg.estimator.rangefinder_pos_frd_m
        period = int(round(1e9 / rate_hz))
        t_land = hold_s
        h0 = 1.0
        total = hold_s + landing_s + after_s
        k = 0
        landed = False
        while k * period <= total * 1e9:
            t_ns = k * period
            t = t_ns * 1e-9
            s = _smoothstep((t - t_land) / landing_s) if t >= t_land else 0.0
            h = max(0.1, h0 * (1 - s)) + 0.002 * rng.standard_normal()
            roll = math.radians(slope_roll_deg) * s + 0.002 * rng.standard_normal()
            pitch, yaw = 0.001 * rng.standard_normal(), 0.05
            p = (0.01 * rng.standard_normal(), 0.01 * rng.standard_normal(), 0.0)
            p = (p[0], p[1], -h - (n[0] * p[0] + n[1] * p[1]) / n[2])
            R = euler_to_dcm(roll, pitch, yaw)
            o = [p[i] + sum(R[i][j] * mount[j] for j in range(3)) for i in range(3)]
            d = -(sum(n[i] * o[i] for i in range(3))) / sum(n[i] * R[i][2] for i in range(3))
            tb = 100.0 + t
            clock.advance_to(t_ns)
            samples = [AttitudeSample(tb, roll, pitch, yaw, 0.0, 0.0, 0.0)]
            if k % 2 == 0:
                samples.append(LocalPositionSample(tb, p, (0.0, 0.0, 0.01 * rng.standard_normal())))
            if k % 5 == 0:
                samples.append(DistanceSample(tb, d if k % 50 else math.nan, 0.02, math.inf))
            if k % 50 == 0:
                # EXTENDED_SYS_STATE: PX4's land detector says ON_GROUND once the gear is down
                samples.append(VehicleStatus(t_ns, True, 0x00060000, 4, 1 if s >= 1.0 else 2))
            for smp in samples:
                raw = bytes(rng.integers(0, 256, 30, dtype=np.uint8))
                rec.log_mavlink("in", type(smp).__name__.upper(), {"time_boot_ms": int(tb * 1e3),
                                "a": [0.1, 0.2, math.nan], "b": 1.5}, raw, t_ns)
                m._on_sample(smp, t_ns)
            if k == 10:
                m._command("hold")
            if t >= t_land and m.core.t0_s is None and m.core.phase.value == "hold":
                m._command("land")
            start = t_ns + 20_000
            m._tick(t_ns)
            m._on_timing(t_ns, start, start + 150_000, 0)
            if m.core.phase.value == "cut" and not landed:
                landed = True
                m._set_state("touchdown")
            k += 1
        rec.log("/result", clock.now_ns(), {"landed_ok": True, "height_error_at_tf_m": 0.004,
                                            "touchdown_roll_error_rad": 0.01, "mission_reason": ""})


@pytest.fixture
def flight(tmp_path, stub_controller) -> Path:
    p = tmp_path / "flight.mcap"
    synthetic_flight(p)
    return p


# --------------------------------------------------------------------------- tests
def test_replay_synthetic_flight_is_bit_identical(flight):
    run = read_log(flight)
    assert not run.truncated and run.notice is None
    kinds = {c[0] for c in run.calls}
    assert kinds == {CALL_SAMPLE, CALL_COMMAND, CALL_TICK}
    rep = replay(run)
    assert rep.ticks == run.ticks > 1500
    assert rep.compared_ticks > 1400
    assert rep.max_setpoint_abs_diff == 0.0
    assert rep.identical and not rep.what_if
    assert rep.missing_setpoints == rep.extra_setpoints == rep.phase_mismatches == 0
    assert rep.final_phase == "cut"
    assert rep.replayed_touchdown["height_error_m"] == rep.recorded_touchdown["height_error_m"]
    json.dumps(rep.to_dict())      # JSON-safe


def test_replay_restores_nan_and_inf_in_samples(flight):
    run = read_log(flight)
    dist = [c[2] for c in run.calls if c[0] == CALL_SAMPLE and isinstance(c[2], DistanceSample)]
    assert dist and all(d.max_m == math.inf for d in dist)
    assert any(math.isnan(d.distance_m) for d in dist)
    pos = [c[2] for c in run.calls if c[0] == CALL_SAMPLE and isinstance(c[2], LocalPositionSample)]
    assert isinstance(pos[0].pos_ned_m, tuple) and len(pos[0].pos_ned_m) == 3


def test_replay_what_if_reports_setpoint_and_touchdown_changes(flight):
    run = read_log(flight)
    rep = replay(run, {"controller.roll.ref_alpha_1_s": 25.0, "mission.settle_s": 3.0})
    assert rep.what_if
    assert set(rep.changed_keys) == {"controller.roll.ref_alpha_1_s", "mission.settle_s"}
    assert rep.max_setpoint_abs_diff > 0.0
    assert rep.field_max_abs_diff["roll_rate_rad_s"] > 0.0
    assert rep.differing_ticks > 0 and rep.first_difference_t_s is not None
    assert rep.replayed_touchdown["tf_s"] == rep.recorded_touchdown["tf_s"]
    assert rep.touchdown_change["height_m"] == 0.0     # open loop: the same recorded motion
    assert "roll_error_rad" in rep.replayed_touchdown
    rep2 = replay(run, {"rc_enabled": False})
    assert rep2.what_if and rep2.changed_keys == ["rc_enabled"] and not rep2.rc_enabled
    assert rep2.field_max_abs_diff["roll_rate_rad_s"] > 0.0


def test_replay_bad_override_is_a_config_error(flight):
    run = read_log(flight)
    with pytest.raises(ConfigError, match="nonexistent"):
        replay(run, {"mission.nonexistent": 1})


def test_truncated_log_replays_readable_part_with_notice(flight, tmp_path):
    data = flight.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    run = read_log(cut)
    assert run.truncated
    assert run.notice.startswith("log truncated after ") and "replaying the readable part" in run.notice
    assert 0 < run.ticks < read_log(flight).ticks
    rep = replay(run)
    assert rep.truncated and rep.max_setpoint_abs_diff == 0.0 and rep.identical


# --------------------------------------------------------------------------- streaming replay
def _same_report(a, b) -> None:
    da, db = a.to_dict(), b.to_dict()
    for k in ("wall_s", "rtf", "parallel_read"):
        da.pop(k), db.pop(k)
    assert da == db
    for k in a.trace:
        np.testing.assert_array_equal(a.trace[k], b.trace[k])


def _forked(rep) -> None:
    import threading
    if threading.active_count() == 1:       # (with other threads alive it must not fork)
        assert rep.parallel_read


@pytest.mark.parametrize("what_if", [None, {"controller.roll.ref_alpha_1_s": 25.0}])
def test_streamed_replay_equals_read_then_replay(flight, what_if):
    from companion.recording.parallel_replay import replay_log
    run = read_log(flight)
    seq = replay(run, what_if)
    run2, par = replay_log(flight, what_if, parallel=True)
    _forked(par)
    _same_report(seq, par)
    assert par.identical == (what_if is None)
    assert run2.calls == run.calls or repr(run2.calls) == repr(run.calls)   # (NaN != NaN in samples)
    assert run2.setpoints.keys() == run.setpoints.keys()
    assert repr(run2.setpoints) == repr(run.setpoints)
    assert run2.metadata == run.metadata and run2.attachments == run.attachments
    assert run2.topic_counts == run.topic_counts and run2.duration_s == run.duration_s
    assert run2.messages("/recorder/stats") == run.messages("/recorder/stats")
    # the small-file default reads in one process, with the same result
    run3, inline = replay_log(flight, what_if, parallel=False)
    assert not inline.parallel_read
    _same_report(seq, inline)


def test_streamed_replay_of_truncated_log_stops_before_the_last_tick(flight, tmp_path):
    from companion.recording.parallel_replay import replay_log
    data = flight.read_bytes()
    for frac in (0.35, 0.6, 0.93):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        seq = replay(read_log(cut))
        run, par = replay_log(cut, parallel=True)
        _forked(par)
        assert run.truncated and par.truncated and par.notice == seq.notice
        assert par.ticks == seq.ticks > 0
        _same_report(seq, par)


def test_streamed_replay_without_ticks_or_config_is_a_replay_error(tmp_path):
    from companion.recording.parallel_replay import replay_log
    p = tmp_path / "nocore.mcap"
    rec = McapRecorder(p)
    rec.log("/estimate", 1_000, {"height_m": 1.0})
    rec.close()
    with pytest.raises(ReplayError, match="no /core/tick"):
        replay_log(p, parallel=True)


def test_streamed_replay_reader_death_is_a_replay_error(flight):
    """A reader that dies without a result (killed, out of memory) ends the replay with a clear
    error. In a fresh process: with other threads alive (as in a full test run) it does not fork."""
    code = f"""
import os, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
import test_replay
test_replay.install_stub_controller()
from companion.recording import parallel_replay as pr
from companion.recording.replay import ReplayError
pr._reader = lambda path, keep, fd: os._exit(9)
try:
    pr.replay_log(sys.argv[1], parallel=True)
except ReplayError as exc:
    print("ERR", exc)
"""
    r = subprocess.run([sys.executable, "-c", code, str(flight)], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("ERR ") and "ended without a result" in r.stdout, r.stdout


def test_replay_ctrl_c_is_a_one_line_exit_130(flight, monkeypatch, capsys):
    from companion.recording import replay as rp

    def interrupted(self, calls, prog=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(rp.Driver, "feed", interrupted)
    assert main_replay([str(flight), "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "companion replay: interrupted"


def test_companion_replay_cli_reads_in_a_forked_process(flight):
    """``companion replay`` (a fresh process, no other threads) forks its reader for a big log and
    reports the same figures as the in-process read-then-replay."""
    big = flight.with_name("big.mcap")
    synthetic_flight(big, hold_s=12.0)
    assert big.stat().st_size > (1 << 20)
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            "import test_replay; test_replay.install_stub_controller(); "
            "from companion.recording.replay_cli import main_replay; "
            f"sys.exit(main_replay([{str(big)!r}, '--json', '--no-progress']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["parallel_read"] is True
    seq = replay(read_log(big)).to_dict()
    for k in ("ticks", "compared_ticks", "max_setpoint_abs_diff", "identical", "samples", "commands",
              "final_phase", "recorded_touchdown", "replayed_touchdown"):
        assert d[k] == json.loads(json.dumps(seq[k])), k
    assert d["identical"] and d["ticks"] > 3500


@pytest.mark.parametrize("content,match", [
    (None, "not found"),
    (b"", "empty"),
    (b"hello, this is not an mcap file at all", "not an MCAP file"),
    (b"\x89MCAP0\r\n\x01\x00", "no readable message"),
])
def test_read_log_bad_files_raise_one_line_replay_error(tmp_path, content, match):
    p = tmp_path / "bad.mcap"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(ReplayError, match=match) as ei:
        read_log(p)
    assert "\n" not in str(ei.value) and isinstance(ei.value, CompanionError)
    from companion.recording.parallel_replay import replay_log
    with pytest.raises(ReplayError, match=match) as ei2:     # the streamed replay: the same error
        replay_log(p, parallel=True)
    assert str(ei2.value) == str(ei.value)


def test_replay_log_without_core_topics_is_a_replay_error(tmp_path):
    p = tmp_path / "other.mcap"
    with McapRecorder(p) as rec:
        for i in range(10):
            rec.log("/something/else", i, {"x": 1.0})
    with pytest.raises(ReplayError, match="no /core/tick"):
        replay(read_log(p))


def test_replay_foreign_mcap_without_config_is_a_replay_error(tmp_path):
    from mcap.writer import Writer
    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/core/tick", "json", 0)
        w.add_message(cid, 1, b'{"t_ns": 1}', 1)
        w.finish()
    with pytest.raises(ReplayError, match="config_json"):
        replay(read_log(p))


def test_main_replay_json_last_line_and_exit_codes(flight, tmp_path, capsys):
    assert main_replay([str(flight), "--json", "--no-progress"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    d = json.loads(out[-1])
    assert d["ticks"] > 1500 and d["max_setpoint_abs_diff"] == 0.0
    assert main_replay([str(flight), "--set", "controller.roll.ref_alpha_1_s=20", "--json", "--no-progress"]) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert d["what_if"] and d["max_setpoint_abs_diff"] > 0
    for argv in ([str(tmp_path / "missing.mcap")], [str(flight), "--set", "nokey"],
                 [str(flight), "--set", "mission.bogus=1"], [str(flight), "--bogus-flag"]):
        assert main_replay(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("companion replay: ")
        assert "Traceback" not in err


def test_replay_progress_line_on_stderr(flight, monkeypatch, capsys):
    import companion.recording.replay as rp
    monkeypatch.setattr(rp, "PROGRESS_INTERVAL_S", 0.0)
    replay(read_log(flight), progress=True)
    err = capsys.readouterr().err
    assert "replay:" in err and "%" in err and err.strip().endswith("calls)")
    from companion.recording.parallel_replay import replay_log
    _, rep = replay_log(flight, progress=True, parallel=True)   # streamed: progress through the file
    err = capsys.readouterr().err
    size = flight.stat().st_size
    # (with other threads alive, as in a full test run, it reads in this process: progress in calls)
    assert "replay:" in err and err.strip().endswith(f"({size}/{size} bytes)" if rep.parallel_read else "calls)")


def test_replay_is_fast(tmp_path, stub_controller):
    """A long flight replays far faster than real time (the stub controller costs ~10 µs/tick)."""
    p = tmp_path / "long.mcap"
    synthetic_flight(p, hold_s=20.0)
    run = read_log(p)
    rep = replay(run)
    assert rep.identical
    assert rep.rtf > 50, rep.rtf


def test_report_writes_figures_and_summary(flight, tmp_path):
    from companion.recording.replay_cli import main_report
    out = tmp_path / "report"
    assert main_report([str(flight), "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"roll_tracking.png", "height_tracking.png", "trajectory.png", "setpoints.png",
            "rc_signals.png", "diagnostics.png", "loop_timing.png", "summary.md"} <= names
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    md = (out / "summary.md").read_text()
    assert "| height RMSE over [t0, tf] |" in md and "| roll error at tf |" in md
    assert "## SITL ground truth" in md and "| landed_ok | yes |" in md
    assert "bit-identical" in md
    assert "![roll_tracking](roll_tracking.png)" in md


def test_report_of_truncated_log_and_bad_input(flight, tmp_path, capsys):
    from companion.recording.replay_cli import main_report
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight.read_bytes()[: flight.stat().st_size // 2])
    assert main_report([str(cut), "--out", str(tmp_path / "r2")]) == 0
    assert "log truncated after" in capsys.readouterr().err
    assert "log truncated after" in (tmp_path / "r2" / "summary.md").read_text()
    assert main_report([str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "r3")]) == 2
    assert main_report([str(flight)]) == 2                      # --out missing
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("companion report: ") for e in err)


# --------------------------------------------------------------------------- end to end
def _demo_available() -> bool:
    try:
        import companion.controller.pipeline  # noqa: F401
        import harness.lockstep  # noqa: F401
        import sitl.sim  # noqa: F401
        from companion.config import AppConfig
        AppConfig()
    except Exception:  # noqa: BLE001 (anything missing: the pieces are still being written)
        return False
    return True


@pytest.mark.slow
@pytest.mark.skipif(not _demo_available(), reason="companion demo (controller + SITL) not available yet")
def test_end_to_end_demo_log_replays_bit_identically(tmp_path):
    log = tmp_path / "demo.mcap"
    r = subprocess.run([sys.executable, "-m", "companion", "demo", "--log", str(log)],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert log.exists(), r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(log), "--json", "--no-progress"],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "replay:" not in r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["ticks"] > 100
    assert d["max_setpoint_abs_diff"] == 0.0
    assert d["identical"], d
    # a copy cut short (as after a crash) still replays, with the notice
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(cut), "--json"],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "log truncated after" in r.stderr and "replaying the readable part" in r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["truncated"] and d["max_setpoint_abs_diff"] == 0.0 and 0 < d["ticks"]
