"""One interface over the two autopilots the scenario tests fly against: real PX4 SITL (SIH) and our SITL.

:class:`SitlAutopilot` starts ``python -m sitl --start ground --instance N`` on PX4 SITL's port
scheme (API link 14580+N -> 14540+N, GCS link 18570+N), with the same start parameters as the PX4
instance, so :class:`px4sitl.Gcs` and :class:`px4sitl.Companion` talk to either unchanged. Each
autopilot answers the scenario's questions from its *own* record of the flight:

- PX4: its ULog (``vehicle_status``, ``vehicle_land_detected``, SIH ground truth);
- our SITL: its ``--result`` JSON (``mode_history``, the plant's landing result).

:func:`history` gives ``(t_s, mode name, armed)`` at every change, with PX4's ``nav_state`` mapped to
our SITL's mode names; :func:`landed_disarmed` and :func:`touchdown` the end of the flight.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

import px4sitl

#: parameters every instance starts with (PX4_PARAM_*): the offboard-loss action the companion's
#: preflight requires (Land, 0.5 s) and a take-off height inside the companion's start envelope
BASE_PARAMS: dict[str, float] = {"COM_OBL_RC_ACT": 4, "COM_OF_LOSS_T": 0.5, "MIS_TAKEOFF_ALT": 1.5}


@dataclass(frozen=True)
class Px4Build:
    """The PX4 SITL build the suite runs (``dir`` holds the launcher, ``root`` is a runnable
    PX4_ROOT: :func:`px4sitl.runnable_root`), or None for both and ``why`` none was found."""
    dir: Path | None
    root: Path | None
    why: str = ""

#: vehicle_status.nav_state (PX4 msg/VehicleStatus.msg) -> our SITL's Mode name
NAV_STATE_NAMES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER",
                   5: "AUTO_RTL", 10: "ACRO", 14: "OFFBOARD", 15: "STABILIZED", 17: "AUTO_TAKEOFF",
                   18: "AUTO_LAND", 20: "AUTO_PRECLAND"}
ARMING_STATE_ARMED = 2


@dataclass
class SitlAutopilot:
    """Our SITL as a separate real-time process on PX4 SITL instance ``instance``'s ports."""
    instance: int
    workdir: Path
    params: dict[str, float] = field(default_factory=dict)
    proc: subprocess.Popen | None = None
    kind = "sitl"
    #: the companion's vehicle file for this autopilot (None: the default config describes our SITL)
    vehicle_config: Path | None = None
    #: ``companion fly`` options for it: the ground is flat here as in SIH (the default config
    #: lands on a 10 degree slope)
    companion_args: tuple[str, ...] = ("--slope-roll-deg", "0")
    _gcs: Any = None

    @property
    def api_port(self) -> int:
        return 14540 + self.instance

    @property
    def gcs_port(self) -> int:
        return 18570 + self.instance

    @property
    def sysid(self) -> int:
        return 1

    @property
    def url(self) -> str:
        return f"udpin://0.0.0.0:{self.api_port}"

    @property
    def result_path(self) -> Path:
        return self.workdir / f"sitl_i{self.instance}_result.json"

    @property
    def out_path(self) -> Path:
        return self.workdir / f"sitl_i{self.instance}.out"

    def start(self) -> None:
        args = [px4sitl.PY, "-m", "sitl", "--start", "ground", "--instance", str(self.instance),
                "--result", str(self.result_path), "--duration", "900"]
        for k, v in self.params.items():
            args += ["--param", f"{k}={v}"]
        with open(self.out_path, "wb") as out:
            self.proc = subprocess.Popen(args, env=px4sitl.companion_env(), stdout=out,
                                         stderr=subprocess.STDOUT, cwd=str(px4sitl.REPO))

    def output(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    def gcs(self) -> px4sitl.Gcs:
        if self._gcs is None:
            self._gcs = px4sitl.Gcs(self)     # type: ignore[arg-type]
        return self._gcs

    def stop(self) -> None:
        """SIGINT (the SITL writes its result and exits), then SIGKILL after 10 s."""
        if self._gcs is not None:
            self._gcs.conn.close()
            self._gcs = None
        p = self.proc
        try:
            if p is None or p.poll() is not None:
                return
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        finally:
            px4sitl.release_instance(self.instance)

    def result(self) -> dict:
        return json.loads(self.result_path.read_text())


def history(ap: Any) -> list[tuple[float, str, bool]]:
    """``(t_s, mode, armed)`` at start and every change, from the autopilot's own record (call
    after ``ap.stop()``)."""
    if getattr(ap, "kind", "px4") == "sitl":
        return [(h["t_s"], h["mode"], bool(h["armed"])) for h in ap.result()["mode_history"]]
    ulog = _ulog(ap)
    return [(t, NAV_STATE_NAMES.get(n, f"nav_state {n}"), a == ARMING_STATE_ARMED)
            for t, n, a in px4sitl.nav_states(ulog)]


def landed_disarmed(ap: Any) -> bool:
    """At the end: disarmed on the ground (PX4: :func:`px4sitl.disarm_fault` finds nothing)."""
    if getattr(ap, "kind", "px4") == "sitl":
        r = ap.result()
        return (not r["armed"]) and bool(r["px4_landed"])
    ulog = _ulog(ap)
    fault = px4sitl.disarm_fault(ulog)
    if fault is not None:
        print(f"\nPX4: {fault}")
    return px4sitl.nav_states(ulog)[-1][2] != ARMING_STATE_ARMED and fault is None


def touchdown(ap: Any) -> px4sitl.Touchdown:
    """Ground-truth touchdown: PX4's from SIH's ground truth (drift from where OFFBOARD began),
    our SITL's from its plant (normal speed, attitude error against the flat ground) and its mode
    history (drift: from its position when OFFBOARD began to where it disarmed)."""
    if getattr(ap, "kind", "px4") == "sitl":
        r = ap.result()
        hist = r["mode_history"]
        p0 = next(h["pos_ned_m"] for h in hist if h["mode"] == "OFFBOARD")
        p1 = hist[-1]["pos_ned_m"]
        return px4sitl.Touchdown(r["touchdown_time_s"], r["normal_speed_mps"],
                                 r["attitude_error_rad"] * 1e3, math.hypot(p1[0] - p0[0], p1[1] - p0[1]))
    ulog = _ulog(ap)
    t_off = next(t for t, n, _ in px4sitl.nav_states(ulog) if n == 14)
    return px4sitl.ground_truth_touchdown(ulog, int(t_off * 1e6))


def _ulog(ap: Any) -> Any:
    logs = ap.ulogs()
    assert logs, "PX4 wrote no ULog:\n" + ap.output()[-2000:]
    return px4sitl.load_ulog(logs[-1])


def after(states: list[tuple[float, str, bool]], mode: str) -> list[str]:
    """The modes from the first ``mode`` on (repeats of a mode with another arming state merged)."""
    t0 = next(t for t, m, _ in states if m == mode)
    out: list[str] = []
    for t, m, _ in states:
        if t >= t0 and (not out or out[-1] != m):
            out.append(m)
    return out


def start_px4(build: Px4Build, base: Path, params: dict[str, float]) -> px4sitl.Px4:
    """A fresh PX4 instance with ``params`` whose HEARTBEAT was seen (skipped without a build)."""
    if build.dir is None or build.root is None:
        pytest.skip(build.why)
    return started(px4sitl.Px4(build.dir, build.root, px4sitl.free_instance(), base, params=dict(params)),
                   "PX4")


def start_sitl(base: Path, params: dict[str, float]) -> SitlAutopilot:
    """Our SITL on a free instance with ``params``, HEARTBEAT seen."""
    return started(SitlAutopilot(px4sitl.free_instance(), base, params=dict(params)), "our SITL")


def started(ap: Any, what: str) -> Any:
    """Start ``ap`` (PX4 or our SITL) and wait for its HEARTBEAT; stopped again, with its output in
    the failure, when it does not come up within 30 s."""
    ap.start()
    try:
        ap.gcs().wait_ready(30.0)
    except TimeoutError:
        ap.stop()
        raise AssertionError(f"{what} did not come up:\n" + ap.output()[-3000:]) from None
    return ap


def start(kind: str, base: Path, build: Px4Build) -> Any:
    """Real PX4 (``kind`` "px4"; skipped with the reason when there is no build) or our SITL
    ("sitl"), on a free instance, with :data:`BASE_PARAMS`: ``.kind`` says which,
    ``.vehicle_config`` is the companion's vehicle file for it, ``.companion_args`` its ``fly``
    options."""
    if kind == "px4":
        ap = start_px4(build, base, BASE_PARAMS)
        ap.kind = "px4"
        ap.vehicle_config = px4sitl.SIH_VEHICLE
        ap.companion_args = ()
        return ap
    if kind != "sitl":
        raise ValueError(f"autopilot kind {kind!r}: expected 'px4' or 'sitl'")
    return start_sitl(base, BASE_PARAMS)
