"""Helpers shared by the security tests: keys, forged / replayed frames, lockstep runs."""

from __future__ import annotations

import asyncio
import os
import struct

from pymavlink.dialects.v20 import common as M

from mavcommon.codec import MavlinkCodec
from mavcommon.signing import EPOCH_US, SigningKey, SigningState, unix_ns_to_ticks

KEY_HEX = "4f1d2c3b4a59687766554433221100ffeeddccbbaa99887766554433221100aa"
KEY = SigningKey.from_hex(KEY_HEX)
OTHER_KEY = SigningKey(bytes(range(1, 33)))


def write_key(path, text: str = KEY_HEX, mode: int = 0o600) -> str:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text + "\n")
    os.chmod(path, mode)
    return str(path)


def codec(sysid: int, compid: int, key: SigningKey | None = None, link_id: int = 0,
          ticks: int | None = None) -> MavlinkCodec:
    """A codec as a (possibly forging) sender; ``ticks`` fixes its signing clock."""
    sg = None
    if key is not None:
        sg = SigningState(key, link_id, now_ticks=(lambda: ticks) if ticks is not None else None)
    return MavlinkCodec(sysid, compid, signing=sg)


def set_attitude_target(c: MavlinkCodec, thrust: float = 0.0, rate: float = 3.0) -> bytes:
    return c.encode_set_attitude_target(0, 1, 1, 128, (1.0, 0.0, 0.0, 0.0), rate, -rate, rate, thrust)


def command_long(c: MavlinkCodec, command: int, *p: float) -> bytes:
    p = list(p) + [0.0] * (7 - len(p))
    return c.encode(c.mav.command_long_encode(1, 1, command, 0, *p))


def disarm_force(c: MavlinkCodec) -> bytes:
    return command_long(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


def set_mode(c: MavlinkCodec, main: int, sub: int = 0) -> bytes:
    return command_long(c, M.MAV_CMD_DO_SET_MODE, 1, main, sub)


def resign_with_timestamp(frame: bytes, ts: int, key: SigningKey | None = None) -> bytes:
    """Replace the timestamp of a signed frame (and, with ``key``, re-sign it; else keep the old
    signature, which no longer matches)."""
    import hashlib
    head = bytes(frame[:-12]) + struct.pack("<Q", ts)[:6]
    sig = hashlib.sha256(key.secret + head).digest()[:6] if key is not None else frame[-6:]
    return head + sig


def run_lockstep(run, timeout_s: float = 120.0):
    return asyncio.run(asyncio.wait_for(run.run(), timeout=timeout_s))


def sim_ticks(t_s: float) -> int:
    return unix_ns_to_ticks(EPOCH_US * 1000) + int(t_s * 100_000)


#: the recommended PX4 settings (firmware_params/offboard_failsafe.params): on offboard loss, Land
FAILSAFE_PARAMS = {"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 4}
HARD_IMPACT_M_S = 1.0   # the plant's own limit for an acceptable touchdown (normal speed)


def classify(truth: dict, height_m: float | None = None) -> str:
    """``landed`` | ``holding`` | ``landing`` (PX4 Land in progress) | ``FALL`` from the SITL truth."""
    ns = truth.get("normal_speed_mps")
    hard = ns is not None and ns == ns and ns > HARD_IMPACT_M_S
    if truth.get("tipped") or hard:
        return "FALL"
    if not truth.get("armed"):
        return "landed" if truth.get("px4_landed") else "FALL"     # disarmed in the air = falling
    if truth.get("px4_landed"):
        return "landed"                                              # on the ground, not yet disarmed
    if truth.get("mode") == "AUTO_LAND":
        return "landing"
    on_ground = any(truth.get("legs_in_contact") or ())
    if truth.get("mode") in ("AUTO_LOITER", "POSCTL", "ALTCTL"):
        if on_ground:
            return "ground-armed"          # sitting on the ground, armed, PX4 holding position
        return "holding" if height_m is None or height_m > 0.2 else "holding-low"
    return f"other({truth.get('mode')}{', on ground' if on_ground else ''})"


def truth_height(sim) -> float:
    p = sim.plant.state.pos_ned_m
    return float(sim.plant.surface_height_below(float(p[0]), float(p[1])) - p[2])


def finish(run, res, extra_s: float = 15.0):
    """Let PX4's logic run on (no companion) and classify the end state."""
    run.sim.run_until(run.sim.t_s + extra_s)
    truth = run.sim.result()
    return classify(truth, truth_height(run.sim)), truth


class PhaseTrigger:
    """Fires ``fn(run)`` once, ``after_s`` after the landing's t0 (negative: before t0, in the
    OFFBOARD settle phase; the mission enters it ``settle_s`` before t0)."""

    def __init__(self, after_s: float, fn, settle_s: float = 2.0) -> None:
        self.after_s, self.fn, self.settle_s = after_s, fn, settle_s
        self.fired_at: float | None = None
        self._settle_start: float | None = None

    def __call__(self, run) -> None:
        if self.fired_at is not None:
            return
        t = run.sim_ns * 1e-9
        if self._settle_start is None and run.mission.state == "settle":
            self._settle_start = t
        if self._settle_start is None:
            return
        if t >= self._settle_start + self.settle_s + self.after_s:
            self.fired_at = t
            self.fn(run)


def stall_companion(duration_s: float):
    """Lockstep model of SIGSTOP/SIGCONT: the simulation runs on for ``duration_s`` while the
    companion is frozen (its clock does not move, it sends nothing, its receive queue fills);
    then it wakes with its clock jumped and the whole backlog delivered at once."""
    def fn(run) -> None:
        sim = run.sim
        backlog: list[bytes] = []
        sim.set_receiver(backlog.append)
        step_ns = int(round(sim.cfg.physics_dt_s * 1e9))
        for _ in range(int(round(duration_s / sim.cfg.physics_dt_s))):
            sim.step()
            run.sim_ns += step_ns
        sim.set_receiver(run.transport.feed if run.downlink_filter is None else run._downlink)
        run.clock.advance_to(run.sim_ns)
        for b in backlog:
            run.transport.feed(b)
    return fn
