"""Real-time fault runs: ``sitl`` and ``companion fly`` as processes, the UDP fault proxy between
them, and process faults (SIGSTOP/SIGCONT, SIGKILL) on the companion at a phase of the landing.

``run_realtime(...)`` returns an :class:`RtResult`: the SITL truth (``sitl --result``), its
classification (``sec_util.classify``), the companion's exit code and stderr tail, and whether its
MCAP log is readable (``companion.recording.replay.read_log``) and up to when.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import firmware_params
from harness.faultproxy import FaultSpec, UdpFaultProxy
from sec_util import classify

PARAMS = firmware_params.path(firmware_params.ALL_PARAMS)
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class RtResult:
    outcome: str
    truth: dict
    companion_rc: int | None
    companion_err: str
    sitl_err: str = ""
    log_ok: bool | None = None
    log_ticks: int = 0
    log_last_s: float | None = None
    log_truncated: bool | None = None
    fault_at_s: float | None = None          # proxy clock
    offboard_at_s: float | None = None
    proxy: dict = field(default_factory=dict)
    wall_s: float = 0.0


async def _drain(stream, buf: list[bytes]) -> None:
    while True:
        b = await stream.read(65536)
        if not b:
            return
        buf.append(b)
        del buf[:-64]


async def _run(tmp: Path, *, up: FaultSpec, down: FaultSpec, seed: int, key_file: str | None,
               phase_cut: tuple[float, float] | None, stop_at: tuple[float, float] | None,
               kill_at: float | None, settle_after_s: float, mission_timeout_s: float,
               extra_companion_args: list[str]) -> RtResult:
    t_wall = time.time()
    L, P, C = free_port(), free_port(), free_port()
    res_file, log_file = tmp / "result.json", tmp / "fly.mcap"
    sitl_cmd = [str(BIN / "sitl"), "--no-gcs", "--params", str(PARAMS), "--offboard-local-port", str(L),
                "--offboard-port", str(P), "--result", str(res_file), "--duration", "120",
                "--seed", str(seed), "--log-level", "WARNING"]
    fly_cmd = [str(BIN / "companion"), "fly", "--takeover", "--connect", f"udpin://127.0.0.1:{C}",
               "--log", str(log_file), *extra_companion_args]
    if key_file:
        sitl_cmd += ["--signing-key", key_file]
        fly_cmd += ["--signing-key", key_file]
    proxy = UdpFaultProxy(P, L, C, uplink=up, downlink=down, rng=np.random.default_rng(seed))
    await proxy.start()
    if phase_cut is not None:
        proxy.phase_cuts = [phase_cut]
    sitl = await asyncio.create_subprocess_exec(*sitl_cmd, stdout=asyncio.subprocess.DEVNULL,
                                                stderr=asyncio.subprocess.PIPE)
    sitl_err: list[bytes] = []
    t_sitl_err = asyncio.ensure_future(_drain(sitl.stderr, sitl_err))
    await asyncio.sleep(0.7)
    fly = await asyncio.create_subprocess_exec(*fly_cmd, stdout=asyncio.subprocess.PIPE,
                                               stderr=asyncio.subprocess.PIPE)
    fly_err: list[bytes] = []
    t_fly_err = asyncio.ensure_future(_drain(fly.stderr, fly_err))
    t_fly_out = asyncio.ensure_future(_drain(fly.stdout, []))
    fault_at: list[float] = []
    loop = asyncio.get_running_loop()

    def on_offboard(t: float) -> None:
        if stop_at is not None:
            after, dur = stop_at
            loop.call_later(after, _signal, fly, signal.SIGSTOP, fault_at, proxy)
            loop.call_later(after + dur, _signal, fly, signal.SIGCONT, None, proxy)
        if kill_at is not None:
            loop.call_later(kill_at, _signal, fly, signal.SIGKILL, fault_at, proxy)
    proxy.on_offboard = on_offboard
    try:
        try:
            rc = await asyncio.wait_for(fly.wait(), mission_timeout_s)
        except asyncio.TimeoutError:
            fly.send_signal(signal.SIGINT)
            try:
                rc = await asyncio.wait_for(fly.wait(), 10)
            except asyncio.TimeoutError:
                fly.kill()
                rc = await fly.wait()
        await asyncio.sleep(settle_after_s)     # PX4's own logic goes on (Land / Hold / disarm)
    finally:
        if sitl.returncode is None:
            sitl.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(sitl.wait(), 15)
            except asyncio.TimeoutError:
                sitl.kill()
                await sitl.wait()
        if fly.returncode is None:
            fly.kill()
            await fly.wait()
        proxy.close()
        for t in (t_sitl_err, t_fly_err, t_fly_out):
            t.cancel()
    try:
        truth = json.loads(res_file.read_text())
    except (OSError, ValueError):
        truth = {"mode": "no result", "error": b"".join(sitl_err)[-2000:].decode(errors="replace")}
    out = RtResult(outcome=classify(truth, None) if "armed" in truth else "no result", truth=truth,
                   companion_rc=rc, companion_err=b"".join(fly_err)[-3000:].decode(errors="replace"),
                   sitl_err=b"".join(sitl_err)[-2000:].decode(errors="replace"),
                   fault_at_s=fault_at[0] if fault_at else None,
                   offboard_at_s=proxy.offboard_since_s, proxy=proxy.stats(),
                   wall_s=time.time() - t_wall)
    out.log_ok, out.log_ticks, out.log_last_s, out.log_truncated = _check_log(log_file)
    return out


def _signal(proc, sig, mark, proxy) -> None:
    if proc.returncode is None:
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            return
        if mark is not None:
            mark.append(proxy.now_s())


def _check_log(path: Path) -> tuple[bool | None, int, float | None, bool | None]:
    if not path.exists():
        return None, 0, None, None
    try:
        from companion.recording.replay import ReplayError, read_log
    except ImportError:
        return None, 0, None, None
    try:
        run = read_log(path)
    except ReplayError:
        return False, 0, None, None
    last = run.t_last_ns * 1e-9 if run.t_last_ns is not None else None
    return True, run.ticks, last, bool(run.truncated)


def run_realtime(tmp: str | os.PathLike, *, up: FaultSpec = FaultSpec(), down: FaultSpec = FaultSpec(),
                 seed: int = 0, key_file: str | None = None,
                 phase_cut: tuple[float, float] | None = None,
                 stop_at: tuple[float, float] | None = None, kill_at: float | None = None,
                 settle_after_s: float = 10.0, mission_timeout_s: float = 45.0,
                 extra_companion_args: list[str] | None = None) -> RtResult:
    """One real-time run. Phase times (``phase_cut`` = (after, duration), ``stop_at`` = (after,
    duration), ``kill_at`` = after) are seconds after the SITL reported OFFBOARD (the landing's t0
    is ``mission.settle_s`` = 2 s later)."""
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    return asyncio.run(_run(tmp, up=up, down=down, seed=seed, key_file=key_file, phase_cut=phase_cut,
                            stop_at=stop_at, kill_at=kill_at, settle_after_s=settle_after_s,
                            mission_timeout_s=mission_timeout_s,
                            extra_companion_args=list(extra_companion_args or [])))
