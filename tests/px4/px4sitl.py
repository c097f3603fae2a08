"""Start and stop a real PX4 SITL (SIH) instance, talk to it as a GCS, read its ULog.

PX4 is found through one setting, ``PX4_SITL_DIR`` (a directory holding ``run_px4_sih.sh`` and
``bin/px4``); without it, ``shared/px4-sitl`` beside the repository checkout. Each instance gets a
free instance number (its UDP ports follow PX4 SITL's scheme, as ``run_px4_sih.sh`` prints them),
fresh parameters and a kept working directory, so the test can read PX4's ULog afterwards.
"""

from __future__ import annotations

import glob
import math
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
REPO = Path(__file__).resolve().parents[2]
PY = os.environ.get("COMPANION_PYTHON", "/work/main/.venv/bin/python")
PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND = 4, 2, 3, 6
PX4_MAIN_OFFBOARD = 6
#: vehicle_status.nav_state values (PX4 msg/VehicleStatus.msg)
NAV_STATE_AUTO_LOITER, NAV_STATE_AUTO_LAND, NAV_STATE_OFFBOARD, NAV_STATE_AUTO_TAKEOFF = 4, 18, 14, 17


def _checkout_roots() -> list[Path]:
    """The repository root, and for a git worktree also its main checkout (``.git`` is then a file
    ``gitdir: <main>/.git/worktrees/<name>``)."""
    roots = [REPO]
    dotgit = REPO / ".git"
    if dotgit.is_file():
        text = dotgit.read_text().strip()
        if text.startswith("gitdir:"):
            gitdir = Path(text.split(":", 1)[1].strip())
            if gitdir.parent.name == "worktrees":
                roots.append(gitdir.parent.parent.parent)
    return roots


def find_px4_dir() -> tuple[Path | None, str]:
    """(directory, '') of the PX4 SITL to use, or (None, why not)."""
    env = os.environ.get("PX4_SITL_DIR")
    if env:
        cand = Path(env)
    else:
        defaults = [r.parent / "shared" / "px4-sitl" for r in _checkout_roots()]
        cand = next((c for c in defaults if c.is_dir()), defaults[0])
    if not cand.is_dir():
        return None, (f"PX4_SITL_DIR={env} is not a directory" if env else
                      f"no PX4 SITL: set PX4_SITL_DIR (default {cand} does not exist)")
    if not (cand / "run_px4_sih.sh").is_file() or not os.access(cand / "bin" / "px4", os.X_OK):
        return None, f"no run_px4_sih.sh + bin/px4 under {cand}"
    return cand, ""


def runnable_root(px4_dir: Path, scratch: Path) -> Path:
    """A PX4_ROOT whose ``bin/px4-<module>`` helpers run.

    The start script calls ``px4-param`` etc., which in a PX4 build are symlinks to ``px4``. A copy
    that lost the symlinks (plain 3-byte files holding the text "px4", not executable) makes every
    ``param set`` of the start script fail and no airframe start. Then a root under ``scratch`` is
    built: a copy of ``bin/px4``, the helpers as symlinks to it, ``etc`` linked to the original.
    """
    helper = px4_dir / "bin" / "px4-param"
    if not helper.exists() or os.access(helper, os.X_OK):
        return px4_dir
    root = scratch / "px4_root"
    if not (root / "bin" / "px4").exists():
        (root / "bin").mkdir(parents=True, exist_ok=True)
        shutil.copy2(px4_dir / "bin" / "px4", root / "bin" / "px4")
        for f in (px4_dir / "bin").iterdir():
            if f.name.startswith("px4-") and f.name.endswith(".sh"):
                shutil.copy2(f, root / "bin" / f.name)
            elif f.name.startswith("px4-"):
                (root / "bin" / f.name).symlink_to("px4")
        (root / "etc").symlink_to(px4_dir / "etc")
    return root


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


#: instances handed out and not yet released in this process (flights run concurrently in threads:
#: an instance's ports are free until its autopilot binds them, so the port check alone would give
#: two flights the same number)
_claimed: set[int] = set()
_claim_lock = threading.Lock()


def free_instance() -> int:
    """The lowest PX4 instance 0..9 whose API, GCS and client ports are all free and that no other
    flight of this process holds (:func:`release_instance` gives it back); only those in
    ``PX4_SITL_INSTANCES`` (e.g. ``3,4``) when it is set, so parallel runs on one machine do not
    race for the same ports."""
    env = os.environ.get("PX4_SITL_INSTANCES", "").strip()
    allowed = [int(x) for x in env.split(",") if x.strip()] if env else range(10)
    with _claim_lock:
        for n in allowed:
            if n not in _claimed and all(_udp_free(p) for p in (14540 + n, 14580 + n, 18570 + n,
                                                                 13030 + n, 14280 + n, 19450 + n)):
                _claimed.add(n)
                return n
    raise RuntimeError(f"no free PX4 SITL instance (port sets {list(allowed)} in use)")


def release_instance(n: int) -> None:
    """Instance ``n`` (from :func:`free_instance`) is stopped: another flight may take it."""
    with _claim_lock:
        _claimed.discard(n)


@dataclass
class Px4:
    """One running PX4 SITL instance."""
    px4_dir: Path                    # holds run_px4_sih.sh
    root: Path                       # PX4_ROOT: bin/px4 + etc (see runnable_root)
    instance: int
    workdir_base: Path
    params: dict[str, float] = field(default_factory=dict)
    proc: subprocess.Popen | None = None
    out_path: Path | None = None
    _gcs: "Gcs | None" = None

    @property
    def api_port(self) -> int:       # the companion binds this (PX4 sends to it)
        return 14540 + self.instance

    @property
    def gcs_port(self) -> int:       # PX4's GCS link listens here
        return 18570 + self.instance

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def url(self) -> str:
        return f"udpin://0.0.0.0:{self.api_port}"

    def start(self) -> None:
        env = dict(os.environ, PX4_KEEP_WORKDIR="1", PX4_WORKDIR_BASE=str(self.workdir_base),
                   PX4_SIM_SPEED_FACTOR="1", PX4_ROOT=str(self.root))
        for k, v in self.params.items():
            env[f"PX4_PARAM_{k}"] = str(v)
        self.out_path = self.workdir_base / f"px4_i{self.instance}.out"
        with open(self.out_path, "wb") as out:
            self.proc = subprocess.Popen([str(self.px4_dir / "run_px4_sih.sh"), str(self.instance)],
                                         stdout=out, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)

    def output(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path else ""

    def stop(self) -> None:
        """SIGTERM the launcher (it stops px4), wait, then kill its process group."""
        if self._gcs is not None:
            self._gcs.conn.close()
            self._gcs = None
        p = self.proc
        try:
            if p is None or p.poll() is not None:
                return
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
        finally:
            release_instance(self.instance)

    def ulogs(self) -> list[Path]:
        return sorted(Path(f) for f in glob.glob(str(self.workdir_base / f"px4_sih_i{self.instance}_*"
                                                     / "log" / "*" / "*.ulg")))

    def gcs(self) -> "Gcs":
        """The instance's one ground station: PX4's UDP link keeps sending to the first client
        address it heard from, so every test step talks through the same socket."""
        if self._gcs is None:
            self._gcs = Gcs(self)
        return self._gcs


class Gcs:
    """A ground station on PX4's GCS link (udpout to 18570+N): arm, take off, switch modes."""

    def __init__(self, px4: Px4, sysid: int = 255) -> None:
        self.px4 = px4
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px4.gcs_port}", source_system=sysid,
                                               source_component=190, dialect="common")
        self.hb: Any = None
        self.ess: Any = None
        self.texts: list[str] = []

    def close(self) -> None:
        """Nothing: the socket lives as long as the instance (:meth:`Px4.gcs`)."""

    def _beat(self) -> None:
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        last_beat = 0.0
        while True:
            now = time.monotonic()
            if now - last_beat > 0.5:
                self._beat()
                last_beat = now
            m = self.conn.recv_match(blocking=True, timeout=max(0.0, min(0.1, end - now)))
            if m is not None:
                self._note(m)
            if time.monotonic() >= end:
                return

    def _note(self, m: Any) -> None:
        t = m.get_type()
        if m.get_srcSystem() != self.px4.sysid:
            return
        if t == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.hb = m
        elif t == "EXTENDED_SYS_STATE":
            self.ess = m
        elif t == "STATUSTEXT":
            self.texts.append(m.text)

    def wait(self, pred, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}; "
                                   f"STATUSTEXT: {self.texts[-5:]}")
            self.pump(0.1)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        self.wait(lambda: self.hb is not None, timeout_s, "PX4 HEARTBEAT on the GCS link")

    @property
    def armed(self) -> bool:
        return self.hb is not None and bool(self.hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> tuple[int, int]:
        cm = self.hb.custom_mode if self.hb is not None else 0
        return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF

    def command(self, cmd: int, *p: float, timeout_s: float = 2.0, retries: int = 1) -> int:
        """COMMAND_LONG to the autopilot; the MAV_RESULT (or -1 without an ACK). Without an ACK the
        command is sent again (``confirmation`` counting up), as QGroundControl does."""
        params = list(p) + [0.0] * (7 - len(p))
        for confirmation in range(max(1, retries)):
            self.conn.mav.command_long_send(self.px4.sysid, 1, cmd, confirmation, *params)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
                if m is None:
                    continue
                self._note(m)
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return -1

    def set_mode(self, main: int, sub: int = 0, retries: int = 1) -> int:
        return self.command(M.MAV_CMD_DO_SET_MODE, 1, main, sub, retries=retries)

    def arm(self, timeout_s: float = 30.0) -> None:
        """Arm, retrying while PX4's preflight checks are not yet passed (heading estimate after boot)."""
        end = time.monotonic() + timeout_s
        while True:
            r = self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == M.MAV_RESULT_ACCEPTED:
                self.wait(lambda: self.armed, 3.0, "armed in HEARTBEAT")
                return
            if time.monotonic() > end:
                raise TimeoutError(f"PX4 refused to arm (MAV_RESULT {r}); STATUSTEXT: {self.texts[-5:]}")
            self.pump(1.0)

    def take_off_to_hover(self, height_m: float) -> None:
        """Arm, MAV_CMD_NAV_TAKEOFF to ``height_m`` (MIS_TAKEOFF_ALT), wait for Hold and a still vehicle."""
        self.arm()
        nan = math.nan
        r = self.command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)
        assert r == M.MAV_RESULT_ACCEPTED, f"NAV_TAKEOFF answered {r}"
        self.wait(lambda: self.mode() == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF), 5.0, "AUTO.TAKEOFF")
        self.wait(lambda: self.mode() == (PX4_MAIN_AUTO, PX4_AUTO_LOITER), 40.0, "AUTO.LOITER after take-off")
        self.pump(3.0)   # let the loiter settle


def companion_cmd(*args: str) -> list[str]:
    return [PY, "-m", "companion.cli", *args]


def companion_env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))


# ------------------------------------------------------------------ ULog
def load_ulog(path: Path) -> Any:
    from pyulog import ULog
    return ULog(str(path))


def topic(ulog: Any, name: str) -> dict[str, Any]:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    raise KeyError(f"topic {name} not in the ULog")


@dataclass(frozen=True)
class Touchdown:
    """PX4 ground truth at the first ground contact: speed down, tilt, drift from a reference point."""
    t_s: float
    v_down_m_s: float
    tilt_mrad: float
    drift_m: float

    def line(self, label: str, source: str = "PX4 ground truth") -> str:
        return (f"{label}: touchdown {self.v_down_m_s:.3f} m/s down, tilt {self.tilt_mrad:.1f} mrad, "
                f"drift {self.drift_m:.3f} m ({source})")


def _tilt_mrad(q0: float, q1: float, q2: float, q3: float) -> float:
    # angle between body z and world z: cos = 1 - 2 (qx^2 + qy^2)
    c = 1.0 - 2.0 * (q1 * q1 + q2 * q2)
    return math.acos(max(-1.0, min(1.0, c))) * 1e3


def ground_truth_touchdown(ulog: Any, t_ref_us: int) -> Touchdown:
    """Touchdown from SIH's ground truth: the first sample after ``t_ref_us`` whose CoM height is at
    the ground (within 2 cm of the final resting height); drift is horizontal distance from the
    position at ``t_ref_us``; speed is the largest downward speed within 50 ms before contact."""
    import numpy as np
    lp = topic(ulog, "vehicle_local_position_groundtruth")
    t, z, vz = lp["timestamp"], lp["z"], lp["vz"]
    x, y = lp["x"], lp["y"]
    rest = float(np.median(z[-20:]))
    i0 = int(np.searchsorted(t, t_ref_us))
    idx = np.nonzero((t >= t_ref_us) & (z >= rest - 0.02))[0]
    if len(idx) == 0:
        raise AssertionError("no touchdown in the ground truth")
    i = int(idx[0])
    win = (t >= t[i] - 50_000) & (t <= t[i])
    v_down = float(np.max(vz[win]))
    att = topic(ulog, "vehicle_attitude_groundtruth")
    j = min(int(np.searchsorted(att["timestamp"], t[i])), len(att["timestamp"]) - 1)
    tilt = _tilt_mrad(att["q[0]"][j], att["q[1]"][j], att["q[2]"][j], att["q[3]"][j])
    drift = float(math.hypot(x[i] - x[i0], y[i] - y[i0]))
    return Touchdown(t[i] * 1e-6, v_down, tilt, drift)


def nav_states(ulog: Any) -> list[tuple[float, int, int]]:
    """(t_s, nav_state, arming_state) at every change in vehicle_status."""
    vs = topic(ulog, "vehicle_status")
    out: list[tuple[float, int, int]] = []
    for t, n, a in zip(vs["timestamp"], vs["nav_state"], vs["arming_state"]):
        if not out or (out[-1][1], out[-1][2]) != (int(n), int(a)):
            out.append((t * 1e-6, int(n), int(a)))
    return out


#: commander's ``arm_disarm_reason_t`` (``vehicle_status.latest_disarming_reason``; PX4 main's
#: generated events enum, the order of ``arm_disarm_reason_str`` in Commander.cpp)
DISARM_REASON_COMMAND_EXTERNAL = 4
DISARM_REASON_AUTO_DISARM_LAND = 6


def disarm_fault(ulog: Any) -> str | None:
    """Why the flight did not end disarmed on the ground in PX4's own terms, or None.

    PX4 disarms on a non-forced request only while its land detector says ``landed`` or
    ``maybe_landed`` (``Commander::disarm``: ``landed = landed || maybe_landed``, else "Disarming
    denied: not landed"), and by itself (``COM_DISARM_LAND``) once ``landed``. The companion
    disarms (not forced) on its own sensed touchdown when PX4's auto-disarm has not come within
    ``mission.disarm_timeout_s``; PX4 accepting it is the check. PX4's last logged
    ``vehicle_land_detected.landed`` is not: the ULog stops at the disarm (SDLOG_MODE 0) and the
    land detector publishes on a change or at 1 Hz, so a disarm accepted on ``maybe_landed`` ends
    the log with ``landed`` false (2 of 5 full pymavlink missions). Required: disarmed at the
    end, by an external command or the land auto-disarm, with the land detector's last sample at
    or before the disarm saying ``landed`` (auto-disarm) or ``landed``/``maybe_landed`` (command)."""
    vs = topic(ulog, "vehicle_status")
    arming, t = vs["arming_state"], vs["timestamp"]
    if int(arming[-1]) == 2:
        return "still armed at the end of the ULog"
    armed = [i for i in range(len(arming)) if int(arming[i]) == 2]
    if not armed:
        return "never armed"
    i = armed[-1] + 1
    reason = int(vs["latest_disarming_reason"][i])
    ld = topic(ulog, "vehicle_land_detected")
    k = [j for j in range(len(ld["timestamp"])) if ld["timestamp"][j] <= t[i]]
    landed = bool(ld["landed"][k[-1]]) if k else False
    maybe = bool(ld["maybe_landed"][k[-1]]) if k else False
    if reason == DISARM_REASON_AUTO_DISARM_LAND and landed:
        return None
    if reason == DISARM_REASON_COMMAND_EXTERNAL and (landed or maybe):
        return None
    return (f"disarmed at {t[i] * 1e-6:.3f} s by reason {reason} with the land detector at "
            f"landed={landed} maybe_landed={maybe}")


def first_time(ulog: Any, name: str, fieldname: str, value: int) -> float | None:
    d = topic(ulog, name)
    for t, v in zip(d["timestamp"], d[fieldname]):
        if int(v) == value:
            return t * 1e-6
    return None


#: telemetry-age limits for a shared CI machine: PX4 runs in real time next to other jobs, and the
#: companion's MCAP shows 100-200 ms gaps in ATTITUDE (nominal 250 Hz) under a load of ~10 on 2
#: cores, which the defaults (0.1 s stale, 0.05 s attitude age) treat as a telemetry fault; the plan on 2 loaded
#: cores (the plan worker process runs at nice 10 and got so little CPU at load 4-7 that 11 of 14
#: flights had the plan late, the first attempt by 0.07-6.2 s, all three attempts in 6: the landing
#: then starts from a reference already descending, thrust 0.05/0.95 bang-bang); a thread at the
#: loop's priority with 1 s of lead had no late plan at load 6
#: the SIH vehicle as its owner describes it (None: the companion's default configuration)
SIH_VEHICLE = REPO / "tests" / "px4" / "sih_vehicle.toml"

LOADED_MACHINE = ("--set", "failsafe.stale_telemetry_s=0.3", "--set", "estimator.max_attitude_age_s=0.3",
                  "--set", "estimator.max_position_age_s=0.5",
                  "--set", "mission.plan_worker=thread", "--set", "mission.plan_lead_s=1.0")


class Companion:
    """``companion fly`` as a user runs it, its stderr (INFO log) read line by line."""

    def __init__(self, px4: Px4, *args: str, backend: str = "pymavlink", url: str | None = None,
                 log: Path | None = None, config: Path | None = SIH_VEHICLE) -> None:
        import threading
        cmd = companion_cmd("fly", "--connect", url or px4.url, "--backend", backend,
                            *(["--config", str(config)] if config is not None else []),
                            "--log-level", "INFO", *(["--log", str(log)] if log else []),
                            *LOADED_MACHINE, *args)
        self.proc = subprocess.Popen(cmd, env=companion_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, cwd=str(REPO))
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        with self.proc.stderr:
            for line in self.proc.stderr:
                with self._cond:
                    self.lines.append(line.rstrip("\n"))
                    self._cond.notify_all()

    def wait_state(self, state: str, timeout_s: float) -> None:
        """Wait for the mission's ``mission: <state>`` log line."""
        needle = f"mission: {state} "
        end = time.monotonic() + timeout_s
        with self._cond:
            while not any(needle in ln for ln in self.lines):
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    self._cond.release()
                    try:
                        self.finish(0.1)
                    finally:
                        self._cond.acquire()
                    raise AssertionError(f"companion never reached {state!r}:\n" + self.text()[-3000:])
                self._cond.wait(min(left, 0.2))

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str, str]:
        """(exit code, stdout, stderr) once it ended (killed after ``timeout_s``)."""
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        out = ""
        if self.proc.stdout is not None and not self.proc.stdout.closed:
            with self.proc.stdout:
                out = self.proc.stdout.read()
        self._reader.join(5.0)
        return self.proc.returncode, out, self.text()

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)
