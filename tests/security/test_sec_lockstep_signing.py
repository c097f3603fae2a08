"""Signed lockstep landings under attack from a second sender on the same link.

Both ends sign (``apply_lockstep_signing``). An attacker on the autopilot's port injects unsigned,
wrongly signed, re-timestamped and replayed SET_ATTITUDE_TARGET and COMMAND_LONG (forced disarm,
DO_SET_MODE Land / Loiter / Offboard), and on the companion's side unsigned / wrongly signed /
replayed telemetry and HEARTBEATs. Every injected frame must be dropped, and the landing must be
bit-for-bit the one without the attack. The same attack on an unsigned link brings the vehicle down
(so the attack is a real one).
"""

from __future__ import annotations

import dataclasses
import logging

import pytest
from pymavlink.dialects.v20 import common as M

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun
from mavcommon.codec import MavlinkCodec
from mavcommon.signing import SigningState, apply_lockstep_signing
from sec_util import (KEY, KEY_HEX, OTHER_KEY, codec, disarm_force, finish, resign_with_timestamp,
                      run_lockstep, set_attitude_target, set_mode, sim_ticks, write_key)

ATTACK_START_S, ATTACK_END_S = 0.2, 3.0      # relative to t0 (start of the landing)


@dataclasses.dataclass
class Attack:
    """Injects the frames; counts how many went each way."""

    on: bool
    signed: bool
    run: LockstepRun | None = None
    up: int = 0
    down: int = 0
    captured_sp: bytes | None = None
    captured_mode: bytes | None = None
    captured_gcs: list = dataclasses.field(default_factory=list)
    captured_hb: bytes | None = None
    _k: int = 0
    _k0: int | None = None

    def bind(self, run: LockstepRun) -> None:
        self.run = run
        sim = run.sim
        # a legitimate, key-holding GCS (255/190) whose frames the attacker records for replay
        self.gcs = MavlinkCodec(255, 190, signing=SigningState(KEY, 0, now_ticks=lambda: sim_ticks(sim.t_s))
                                if self.signed else None)
        self.unsigned_companion = codec(1, 191)                       # spoofs the companion's ids
        self.unsigned_gcs = codec(255, 190)
        self.wrong_key = codec(1, 191, OTHER_KEY, ticks=sim_ticks(1e6))   # far-future timestamps
        self.fake_ap = codec(1, 1)                                    # spoofs the autopilot
        self.fake_ap_wrong = codec(1, 1, OTHER_KEY, ticks=sim_ticks(1e6))

    # uplink tap: record the companion's own (signed) frames for replay
    def uplink(self, data: bytes, t: float) -> bytes:
        mid = data[7] | data[8] << 8 | data[9] << 16 if data[:1] == b"\xfd" and len(data) > 10 else -1
        if mid == 82 and self.captured_sp is None:
            self.captured_sp = bytes(data)
        if mid == 76 and self.captured_mode is None:
            self.captured_mode = bytes(data)
        return data

    def downlink(self, data: bytes, t: float) -> bytes:
        if data[:1] == b"\xfd" and data[7] == 0 and self.captured_hb is None:   # an early HEARTBEAT (Loiter)
            self.captured_hb = bytes(data)
        return data

    def on_step(self, run: LockstepRun) -> None:
        sim, t = run.sim, run.sim_ns * 1e-9
        self._k += 1
        if self._k == 300:     # t = 0.3 s: the GCS talks (in every run, attacked or not)
            self.captured_gcs = [set_mode(self.gcs, 4, 3),                          # AUTO_LOITER
                                 self.gcs.encode(self.gcs.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))]
            for f in self.captured_gcs:
                sim.write(f)
        t0 = run.mission.core.t0_s
        if not self.on or t0 is None or not (t0 + ATTACK_START_S <= t < t0 + ATTACK_END_S):
            return
        if self._k0 is None:
            self._k0 = self._k
        k = self._k - self._k0
        if k % 100 == 0:                              # 10 Hz command spoofing, starting at once
            frames = [disarm_force(self.unsigned_gcs), disarm_force(self.wrong_key),
                      set_mode(self.wrong_key, 4, 6),                                    # AUTO_LAND
                      set_mode(self.unsigned_companion, 4, 3)] + list(self.captured_gcs)
            if self.captured_mode is not None:
                frames.append(self.captured_mode)
            if self.signed:   # a genuine GCS frame with a new timestamp but the old signature
                frames.append(resign_with_timestamp(self.captured_gcs[0], sim_ticks(t)))
            for f in frames:
                sim.write(f)
                self.up += 1
        if k % 20 == 10:                              # 50 Hz setpoint and telemetry spoofing
            frames = [set_attitude_target(self.unsigned_companion, thrust=0.0),
                      set_attitude_target(self.wrong_key, thrust=0.0)]
            if self.captured_sp is not None:
                frames.append(self.captured_sp)       # replay of our own hover setpoint
            for f in frames:
                sim.write(f)
                self.up += 1
            for f in (self.fake_ap.encode(self.fake_ap.mav.attitude_encode(int(t * 1e3), 0.5, 0.3, 0.0, 0.0, 0.0, 0.0)),
                      self.fake_ap_wrong.encode(self.fake_ap_wrong.mav.heartbeat_encode(2, 12, 129, 4 << 16 | 3 << 24, 4, 3))):
                run.transport.feed(f)
                self.down += 1
            if self.captured_hb is not None:
                run.transport.feed(self.captured_hb)  # replay of an autopilot HEARTBEAT (Loiter)
                self.down += 1


def _run(signed: bool, attack: bool, log=None):
    cfg = load_config(None, {})
    a = Attack(attack, signed)
    run = LockstepRun(cfg, DemoOptions(mismatch="paper", seed=1, max_sim_s=40.0), recorder=log,
                      uplink_filter=a.uplink, downlink_filter=a.downlink, on_step=a.on_step)
    a.bind(run)
    if signed:
        apply_lockstep_signing(run, KEY)
    res = run_lockstep(run)
    return run, res, a


@pytest.fixture(scope="module")
def baseline():
    return _run(signed=True, attack=False)


def test_signed_companion_lands_on_the_signed_sitl(baseline):
    run, res, _ = baseline
    assert res.mission.ok, res.mission.reason
    assert res.truth["px4_landed"] and not res.truth["armed"] and not res.truth["tipped"]
    ep = res.truth["link"]["default"]
    assert ep.get("rx_sig_rejected", 0) == 0 and run.link.codec.stats.rejected_signature == 0
    assert run.link.codec.signing.stats.rx_signed_ok > 3000
    assert res.truth["endpoint"]["commands"] >= 3


def test_forged_and_replayed_frames_never_move_the_vehicle(baseline, caplog):
    caplog.set_level(logging.WARNING)
    _, base, _ = baseline
    run, res, a = _run(signed=True, attack=True)
    assert a.up > 400 and a.down > 400                       # the attack really ran
    assert res.mission.ok, res.mission.reason
    assert res.truth["px4_landed"] and not res.truth["armed"] and not res.truth["tipped"]
    # every injected frame was dropped, at both ends
    assert res.truth["link"]["default"]["rx_sig_rejected"] == a.up
    assert run.link.codec.stats.rejected_signature == a.down
    assert res.truth["endpoint"]["commands"] == base.truth["endpoint"]["commands"]
    # ... so the landing is exactly the unattacked one (lockstep is deterministic)
    for k in ("touchdown_time_s", "attitude_error_rad", "normal_speed_mps", "landing_point_error_m"):
        assert res.truth[k] == base.truth[k], k
    assert res.metrics["loop_ticks"] == base.metrics["loop_ticks"]
    assert KEY_HEX not in caplog.text


def test_the_same_attack_on_an_unsigned_link_brings_the_vehicle_down():
    run, res, a = _run(signed=False, attack=True)
    assert a.up > 0
    assert not res.mission.ok
    outcome, truth = finish(run, res, extra_s=5.0)
    assert outcome == "FALL", (outcome, truth["mode"], truth["armed"])   # forced disarm in the air


def test_signing_key_never_reaches_the_log_or_the_mcap_file(tmp_path):
    """``companion demo --signing-key FILE --log X.mcap`` at DEBUG: lands, and neither the log
    output nor the MCAP file (config, metadata, raw frames) contains the secret."""
    import subprocess
    import sys

    from companion.recording.replay import read_log
    key = write_key(tmp_path / "key.hex")
    path = tmp_path / "signed.mcap"
    p = subprocess.run([sys.executable, "-m", "companion", "demo", "--signing-key", key, "--log", str(path),
                        "--log-level", "DEBUG"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "MAVLink signing on" in p.stderr          # DEBUG logging really was on
    data = path.read_bytes()
    assert len(data) > 10_000
    for needle in (KEY_HEX.encode(), KEY_HEX.upper().encode(), KEY.secret):
        assert needle not in data
    for text in (p.stdout, p.stderr):
        assert KEY_HEX not in text and KEY_HEX.upper() not in text
    rec_run = read_log(path)
    assert rec_run.ticks > 1000 and "config_json" in rec_run.metadata
    assert KEY_HEX not in repr(rec_run.metadata)


def test_companion_fly_refuses_a_readable_key_file(tmp_path, capfd):
    from companion.cli import main
    key = write_key(tmp_path / "key.hex", mode=0o640)
    assert main(["fly", "--takeover", "--signing-key", key, "--connect", "udpin://127.0.0.1:9"]) == 2
    err = capfd.readouterr().err
    assert "chmod 600" in err and KEY_HEX not in err


def test_sitl_drops_unsigned_commands_but_accepts_radio_status():
    from sitl.sim import SimConfig, Simulation
    sim = Simulation(SimConfig(signing_key=KEY))
    u = codec(255, 190)
    sim.write(disarm_force(u))
    sim.write(u.encode(u.mav.radio_status_encode(200, 190, 100, 80, 70, 0, 0)))
    sim.run_until(0.05)
    st = sim.endpoint.ports["default"].stats
    assert st["rx_sig_rejected"] == 1 and st["rx_sig_unsigned"] == 1
    assert sim.commander.armed
    assert M.MAVLINK_MSG_ID_RADIO_STATUS == 109


def test_sitl_follows_only_sources_of_accepted_frames():
    """sitl.udp replies to the last source whose datagram held an accepted frame: a forger on the
    same port cannot redirect the telemetry to itself."""
    from sitl.sim import SimConfig, Simulation
    from sitl.udp import LinkSpec, UdpLink
    sim = Simulation(SimConfig(signing_key=KEY, signing_clock="sim"))
    port = sim.ports["default"]
    link = UdpLink(LinkSpec("default", 0, 14540), port, "127.0.0.1")
    port.on_accepted_source = link.on_accepted_source
    forger, unsigned = codec(1, 191, OTHER_KEY, ticks=sim_ticks(0.0)), codec(1, 191)
    link.on_datagram(forger.encode(forger.mav.heartbeat_encode(18, 8, 0, 0, 4)), ("10.0.0.66", 6666))
    link.on_datagram(unsigned.encode(unsigned.mav.heartbeat_encode(18, 8, 0, 0, 4)), ("10.0.0.66", 6667))
    link.on_datagram(b"\xfd garbage", ("10.0.0.66", 6668))
    sim.run_until(0.01)
    assert link.remote == ("127.0.0.1", 14540)
    good = MavlinkCodec(1, 191, signing=SigningState(KEY, 0, now_ticks=lambda: sim_ticks(sim.t_s)))
    link.on_datagram(good.encode(good.mav.heartbeat_encode(18, 8, 0, 0, 4)), ("127.0.0.1", 40000))
    sim.run_until(0.02)
    assert link.remote == ("127.0.0.1", 40000)     # (the truncated garbage datagram did not eat it)
    assert port.stats["rx_truncated_datagrams"] == 1
