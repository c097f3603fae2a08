"""The flights of the real-PX4 suite, as scenarios for the ``flight`` marker (``tests/conftest.py``).

Each scenario starts its own autopilot (:func:`autopilots.start`: real PX4 SIH or our SITL on a
free instance), flies what a user or a GCS would do (the companion inside ``companion_slot``: with
``SLOPE_TEST_CONCURRENT_FLIGHTS=2`` the next flight boots and takes off meanwhile), stops the
autopilot and returns a :class:`Flown` record; the tests assert on it (the autopilot's own record
of the flight: PX4's ULog, our SITL's ``--result``). A scenario asserts nothing itself: it raises
only when the flight could not go on (autopilot did not come up, no take-off, the companion never
reached the landing, PX4 never disarmed), and that error is the test's error. Two tests with the
same scenario and arguments share one flight (the takeover with pymavlink against PX4 serves the
takeover test and the report test).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ContextManager

import autopilots
import px4sitl
from autopilots import Px4Build
from px4sitl import M, PX4_AUTO_LOITER, PX4_MAIN_AUTO, SIH_VEHICLE, Companion

#: the ``companion_slot`` fixture: held while the companion runs (one at a time by default)
Slot = ContextManager[Any]
#: firmware_params files `companion params` is checked with
ALL_PARAMS_FILE = "firmware_params/slope_lander_all.params"
HW_PARAMS_FILE = "firmware_params/hardware_telem2.params"


@dataclass
class Flown:
    """What a flight left: the (stopped) autopilot, the companion's exit code and output, its MCAP
    log and the scenario's own observations (``notes``)."""
    ap: Any
    rc: int | None = None
    out: str = ""
    err: str = ""
    log: Path | None = None
    notes: dict[str, Any] = field(default_factory=dict)


def takeover(tmp: Path, autopilot: str, backend: str, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """The GCS takes off to 1.5 m, ``companion fly --takeover`` lands."""
    ap = autopilots.start(autopilot, tmp, px4_build)
    log = tmp / "fly.mcap"
    try:
        ap.gcs().take_off_to_hover(1.5)
        with companion_slot:
            comp = Companion(ap, "--takeover", *ap.companion_args, backend=backend, log=log,
                             config=ap.vehicle_config)
            rc, out, err = comp.finish(90.0)
    finally:
        ap.stop()
    return Flown(ap, rc, out, err, log)


def full_mission(tmp: Path, autopilot: str, backend: str, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """``companion fly`` from the ground: arm, take-off, hover, landing."""
    ap = autopilots.start(autopilot, tmp, px4_build)
    log = tmp / "fly.mcap"
    try:
        with companion_slot:
            comp = Companion(ap, *ap.companion_args, backend=backend, log=log, config=ap.vehicle_config)
            rc, out, err = comp.finish(120.0)
    finally:
        ap.stop()
    return Flown(ap, rc, out, err, log)


def _params(px4: px4sitl.Px4, action: str, *files: str) -> subprocess.CompletedProcess:
    return subprocess.run(px4sitl.companion_cmd("params", action, *files, "--connect", px4.url),
                          env=px4sitl.companion_env(), capture_output=True, text=True, timeout=120,
                          cwd=str(px4sitl.REPO))


def params_check_apply(tmp: Path, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """PX4 with the airframe's own parameters: ``companion params check`` / ``apply`` / ``check``
    with the shipped file, ``check`` with the hardware file, then arm and disarm over MAVLink
    (notes: the four CompletedProcess, ``disarm`` MAV_RESULT)."""
    px4 = autopilots.start_px4(px4_build, tmp, {})
    try:
        with companion_slot:
            notes: dict[str, Any] = {"before": _params(px4, "check", ALL_PARAMS_FILE)}
            notes["applied"] = _params(px4, "apply", ALL_PARAMS_FILE)
            notes["after"] = _params(px4, "check", ALL_PARAMS_FILE)
            notes["hw"] = _params(px4, "check", HW_PARAMS_FILE)
        gcs = px4.gcs()
        gcs.wait_ready()
        gcs.arm(timeout_s=20.0)           # raises when PX4 refuses: the file broke arming
        notes["disarm"] = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    finally:
        px4.stop()
    return Flown(px4, notes=notes)


def _fly_until_landing(ap: Any, tmp: Path, *args: str, url: str | None = None,
                       config: Path | None = SIH_VEHICLE) -> Companion:
    """The companion (started inside the caller's ``companion_slot``) in its landing."""
    comp = Companion(ap, "--takeover", *args, url=url, log=tmp / "fly.mcap", config=config)
    try:
        comp.wait_state("landing", 40.0)
    except BaseException:
        comp.finish(5.0)
        raise
    return comp


def _wait_disarmed(ap: Any, timeout_s: float, what: str) -> None:
    gcs = ap.gcs()
    gcs.wait(lambda: gcs.hb is not None and not gcs.armed, timeout_s, what)


def killed_mid_landing(tmp: Path, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """The companion is killed 0.5 s into the landing; PX4's offboard-loss action lands it."""
    px4 = autopilots.start_px4(px4_build, tmp, autopilots.BASE_PARAMS)
    try:
        px4.gcs().take_off_to_hover(1.5)
        with companion_slot:
            comp = _fly_until_landing(px4, tmp)
            time.sleep(0.5)
            comp.proc.kill()
            rc, out, err = comp.finish(10.0)
        _wait_disarmed(px4, 40.0, "PX4 to land and disarm")
    finally:
        px4.stop()
    return Flown(px4, rc, out, err, tmp / "fly.mcap")


def _hold_then_land(gcs: px4sitl.Gcs) -> dict[str, Any]:
    """The mode and arming state 1 s after the companion stood down; when that is Hold and armed,
    the GCS lands it and PX4 disarms."""
    gcs.pump(1.0)
    notes = {"mode": gcs.mode(), "armed": gcs.armed}
    if notes["mode"] == (PX4_MAIN_AUTO, PX4_AUTO_LOITER) and notes["armed"]:
        gcs.set_mode(PX4_MAIN_AUTO, 6)
        gcs.wait(lambda: not gcs.armed, 40.0, "Land and disarm")
    return notes


def gcs_mode_switch(tmp: Path, autopilot: str, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """The GCS selects Hold 0.5 s into the landing (notes ``ack``: its MAV_RESULT; ``hold``: mode
    and arming 1 s after the companion ended), then lands the vehicle."""
    ap = autopilots.start(autopilot, tmp, px4_build)
    try:
        gcs = ap.gcs()
        gcs.take_off_to_hover(1.5)
        with companion_slot:
            comp = _fly_until_landing(ap, tmp, *ap.companion_args, config=ap.vehicle_config)
            try:
                time.sleep(0.5)
                gcs.wait_ready()
                ack = gcs.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER, retries=3)
                rc, out, err = comp.finish(20.0)
            finally:
                comp.finish(5.0)      # never leave the companion (and its pipes) behind
        hold = _hold_then_land(gcs)
    finally:
        ap.stop()
    return Flown(ap, rc, out, err, tmp / "fly.mcap", {"ack": ack, "hold": hold})


def ctrl_c_mid_landing(tmp: Path, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """SIGINT to the companion 0.5 s into the landing (notes ``hold`` as in :func:`gcs_mode_switch`)."""
    px4 = autopilots.start_px4(px4_build, tmp, autopilots.BASE_PARAMS)
    try:
        gcs = px4.gcs()
        gcs.take_off_to_hover(1.5)
        with companion_slot:
            comp = _fly_until_landing(px4, tmp)
            try:
                time.sleep(0.5)
                comp.proc.send_signal(signal.SIGINT)
                rc, out, err = comp.finish(20.0)
            finally:
                comp.finish(5.0)
        gcs.wait(lambda: gcs.hb is not None, 5.0, "HEARTBEAT")
        hold = _hold_then_land(gcs)
    finally:
        px4.stop()
    return Flown(px4, rc, out, err, tmp / "fly.mcap", {"hold": hold})


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def stale_telemetry_mid_landing(tmp: Path, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """A 1.5 s cut of the link (harness.faultproxy between PX4 and the companion) 1 s into the
    landing; PX4 lands and disarms by itself."""
    px4 = autopilots.start_px4(px4_build, tmp, autopilots.BASE_PARAMS)
    port = _free_udp_port()
    try:
        # settle_s (2 s) + 1 s after OFFBOARD: inside the landing
        proxy = subprocess.Popen([px4sitl.PY, "-m", "harness.faultproxy", "--listen", str(px4.api_port),
                                  "--sitl", str(14580 + px4.instance), "--companion", str(port),
                                  "--cut-after-offboard", "3.0:1.5"],
                                 env=px4sitl.companion_env(), stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        try:
            px4.gcs().take_off_to_hover(1.5)
            with companion_slot:
                comp = _fly_until_landing(px4, tmp, url=f"udpin://127.0.0.1:{port}")
                rc, out, err = comp.finish(30.0)
            _wait_disarmed(px4, 40.0, "PX4 to land and disarm")
        finally:
            proxy.terminate()
            proxy.wait(10)
    finally:
        px4.stop()
    return Flown(px4, rc, out, err, tmp / "fly.mcap")


def signing_frames(tmp: Path, px4_build: Px4Build) -> Flown:
    """PX4 on the ground: MAV_SIGN_CFG read on the GCS link and the SIGNED flag / link id of every
    frame over 5 s (notes ``value``, ``flags``, ``link_ids``)."""
    px4 = autopilots.start_px4(px4_build, tmp, autopilots.BASE_PARAMS)
    try:
        gcs = px4.gcs()
        gcs.conn.mav.param_request_read_send(px4.sysid, 1, b"MAV_SIGN_CFG", -1)
        end, value, flags, link_ids = time.monotonic() + 5.0, None, [], set()
        while time.monotonic() < end and (value is None or len(flags) < 50):
            m = gcs.conn.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != px4.sysid:
                continue
            buf = m.get_msgbuf()
            flags.append(bool(m.get_header().incompat_flags & 1))      # MAVLINK_IFLAG_SIGNED
            if flags[-1]:
                link_ids.add(buf[-13])
            if m.get_type() == "PARAM_VALUE" and m.param_id == "MAV_SIGN_CFG":
                value = m.param_value
    finally:
        px4.stop()
    return Flown(px4, notes={"value": value, "flags": flags, "link_ids": link_ids})


def identify_takeover(tmp: Path, px4_build: Px4Build, companion_slot: Slot) -> Flown:
    """The GCS takes off to 1.5 m, ``companion identify --takeover`` (report under ``tmp/report``;
    notes ``proc``: its CompletedProcess)."""
    px4 = autopilots.start_px4(px4_build, tmp, autopilots.BASE_PARAMS)
    try:
        px4.gcs().take_off_to_hover(1.5)
        cmd = px4sitl.companion_cmd("identify", "--takeover", "--connect", px4.url, "--config", str(SIH_VEHICLE),
                                    "--out", str(tmp / "vehicle.toml"), "--report", str(tmp / "report"),
                                    # SIH's EKF position wanders 0.2-0.3 m/s rms: wider drift bounds
                                    "--set", "identify.max_position_error_m=2.0",
                                    "--set", "identify.max_height_error_m=0.5",
                                    *px4sitl.LOADED_MACHINE)
        with companion_slot:
            r = subprocess.run(cmd, env=px4sitl.companion_env(), capture_output=True, text=True, timeout=120,
                               cwd=str(px4sitl.REPO))
    finally:
        px4.stop()
    return Flown(px4, r.returncode, r.stdout, r.stderr, notes={"report": tmp / "report"})
