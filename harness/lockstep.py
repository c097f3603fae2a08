"""The lockstep run: a companion mission flying the in-process SITL over real MAVLink bytes.

:class:`LockstepRun` wires the companion's :class:`~companion.mission.Mission` and pymavlink link
to a :class:`sitl.sim.Simulation` through an in-memory byte pipe. The driver advances the
simulation one physics step (1 ms) at a time up to the companion's next clock deadline, delivering
every byte the autopilot emits to the companion's transport (and every byte the companion writes
to the autopilot), then moves the companion's :class:`~companion.clock.ManualClock` to the
simulation time and lets the event loop settle. Nothing waits on the wall clock, so a run is
deterministic for a given seed; the demo, the campaign and the closed-loop tests all fly this way.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

import firmware_params
from companion.clock import ManualClock, settle
from companion.config import AppConfig
from companion.core import Phase, TickResult
from companion.mission import Mission, MissionResult, Outcome, param_preflight
from companion.recording.base import NullRecorder, Recorder
from harness.metrics import compute_metrics
from sitl.plant import PlantConfig
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import mismatch_paper, paper_vehicle


@dataclass(frozen=True)
class DemoOptions:
    slope_roll_deg: float = 10.0
    slope_pitch_deg: float = 0.0
    height_m: float = 1.0
    seed: int = 0
    rc: bool = True
    mismatch: str = "none"          # none | paper
    wind_m_s: float = 0.0           # steady wind from the north (blowing towards +north)
    gust_m_s: float = 0.0
    latency_ms: float = 10.0
    noise: bool = True
    max_sim_s: float = 60.0
    start: str = "hover"            # hover: takeover above the slope; ground: full mission from the ground
    vehicle: Any = None             # sitl.vehicle_file.VehicleFile of the SITL's airframe (None: the paper's)
    telemetry_latency_ms: float = 0.0  # ms, PX4 -> companion link latency
    # more sitl.plant.PlantConfig fields as (name, value) pairs (issue 18: relief, extra_rangefinders,
    # range_faults, sensor_noise_std); applied after the ones above
    plant_kw: tuple[tuple[str, Any], ...] = ()


@dataclass
class DemoResult:
    mission: MissionResult
    truth: dict[str, Any]
    metrics: dict[str, Any]
    trace: dict[str, np.ndarray] = field(default_factory=dict)


SETTLE_NS = 2_000_000

TRACE_KEYS = ("t", "phase", "height", "roll", "pitch", "ref_height", "ref_roll", "ref_pitch",
              "north", "east", "thrust", "height_est", "roll_est")


def stream_rates(cfg: AppConfig) -> dict[int, float]:
    """MAVLink message id -> rate the companion asks for (SET_MESSAGE_INTERVAL)."""
    return {30: cfg.link.attitude_hz, 31: 0.0, 105: cfg.link.imu_hz, 32: cfg.link.position_hz,
            132: cfg.link.distance_hz, 245: 5.0}


#: The parameter file the demo's SITL loads, as a user would load it into PX4 (the shipped one).
DEFAULT_PARAMS_FILE = firmware_params.path(firmware_params.ALL_PARAMS)


def build_sim(opts: DemoOptions, param_overrides: dict[str, float] | None = None):
    """The SITL of one lockstep landing: ``opts.vehicle``'s airframe (the paper's without one) and
    its PX4 parameters after the shipped parameter file, then ``param_overrides``."""
    vf = opts.vehicle
    nominal = vf.vehicle if vf is not None else paper_vehicle()
    true = mismatch_paper(nominal) if opts.mismatch == "paper" else None
    kw: dict[str, Any] = dict(nominal=nominal, true=true, slope_roll_deg=opts.slope_roll_deg,
                              slope_pitch_deg=opts.slope_pitch_deg, start=opts.start,
                              start_height_m=opts.height_m, wind_ned_m_s=(opts.wind_m_s, 0.0, 0.0),
                              gust_std_m_s=opts.gust_m_s)
    names = {f.name for f in dataclasses.fields(PlantConfig)}
    for k, v in opts.plant_kw:
        if k not in names:
            raise ValueError(f"plant_kw: {k!r} is not a sitl.plant.PlantConfig field")
        kw[k] = v
    if not opts.noise:
        for k in ("xi_force_std_n", "xi_torque_std_nm"):
            if k in names:
                kw[k] = 0.0
        if "sensor_noise" in names:
            kw["sensor_noise"] = False
    plant_cfg = PlantConfig(**{k: v for k, v in kw.items() if k in names})
    params_file = str(DEFAULT_PARAMS_FILE) if DEFAULT_PARAMS_FILE.is_file() else None
    overrides = dict(vf.px4_params) if vf is not None else {}
    overrides.update(param_overrides or {})
    return Simulation(SimConfig(plant=plant_cfg, seed=opts.seed, latency_ms=opts.latency_ms,
                                telemetry_latency_ms=opts.telemetry_latency_ms,
                                params_file=params_file, param_overrides=overrides))


def _truth_height(sim) -> float:
    p = sim.plant.state.pos_ned_m
    return float(sim.plant.surface_height_below(float(p[0]), float(p[1])) - p[2])


def _truth_euler(sim) -> tuple[float, float, float]:
    w, x, y, z = (float(v) for v in sim.plant.state.q_wxyz)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


ByteFilter = Callable[[bytes, float], "bytes | None"]

_PHASE_CODE = {Phase.HOLD: 0, Phase.LANDING: 1, Phase.CUT: 2, Phase.GO_AROUND: 3}
_NAN3 = (math.nan,) * 3


def _timer_due(loop) -> bool:
    """Whether a (wall-clock) asyncio timer of ``loop`` is due (CPython's ``_scheduled`` heap)."""
    sched = getattr(loop, "_scheduled", None)
    if sched is None:
        return True
    return bool(sched) and sched[0].when() <= loop.time()


class LockstepRun:
    """One companion mission against an in-process :class:`sitl.sim.Simulation`, in lockstep.

    Fault-injection hooks for tests: ``uplink_filter`` / ``downlink_filter`` see every chunk
    (companion -> autopilot / autopilot -> companion) with the simulated time and return the bytes
    to deliver (possibly altered) or None to drop them; ``on_step(run)`` is called after every
    physics step.
    """

    def __init__(self, cfg: AppConfig, opts: DemoOptions, recorder: Recorder | None = None, *,
                 sim=None, param_overrides: dict[str, float] | None = None,
                 uplink_filter: ByteFilter | None = None, downlink_filter: ByteFilter | None = None,
                 on_step: Callable[["LockstepRun"], None] | None = None) -> None:
        from companion.link.pymavlink_link import PymavlinkLink
        from companion.link.transport import MemoryTransport

        if cfg.mission.landing_point_ne_m is None:
            # the SITL's landing patch is centred on the local origin: the user knows where the
            # landing point is (otherwise it is the position sampled at takeover)
            cfg = dataclasses.replace(cfg, mission=dataclasses.replace(cfg.mission, landing_point_ne_m=(0.0, 0.0)))
        self.cfg, self.opts = cfg, opts
        self.sim = sim if sim is not None else build_sim(opts, param_overrides)
        self.clock = ManualClock(0)
        self.uplink_filter, self.downlink_filter, self.on_step = uplink_filter, downlink_filter, on_step
        write = self.sim.write if uplink_filter is None else self._uplink
        self.transport = MemoryTransport(write)
        self.sim.set_receiver(self.transport.feed if downlink_filter is None else self._downlink)
        self.link = PymavlinkLink(self.transport, clock=self.clock, sysid=cfg.link.sysid,
                                  compid=cfg.link.compid, stream_rates=stream_rates(cfg))
        self.rec = recorder or NullRecorder()
        self.mission = Mission(cfg, self.link, self.clock, recorder=self.rec, rc_enabled=opts.rc)
        if self.sim.cfg.params_file is not None:
            # the same pre-flight parameter check as `companion fly` (the SITL loaded our file)
            self.mission.preflight_hook = param_preflight
        self._rows: list[tuple[float, ...]] = []     # one TRACE_KEYS tuple per tick with a setpoint
        self.mission.on_tick = self._on_tick
        self.sim_ns = 0

    def _uplink(self, data: bytes) -> None:
        out = self.uplink_filter(data, self.sim_ns * 1e-9)  # type: ignore[misc]
        if out:
            self.sim.write(out)

    def _downlink(self, data: bytes) -> None:
        out = self.downlink_filter(data, self.sim_ns * 1e-9)  # type: ignore[misc]
        if out:
            self.transport.feed(out)

    def _on_tick(self, res: TickResult, t_ns: int) -> None:
        if res.setpoint is None:
            return
        sim = self.sim
        truth = getattr(sim.plant, "truth_pose", None)
        if truth is not None:   # sitl.plant.Plant: plain floats, no PlantState arrays
            n, e, d, w, x, y, z = truth()
            r = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
            p = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            height = float(sim.plant.surface_height_below(n, e) - d)
        else:
            r, p, _ = _truth_euler(sim)
            height = _truth_height(sim)
            pos = sim.plant.state.pos_ned_m
            n, e = float(pos[0]), float(pos[1])
        y_ref = getattr(res.raw_diag, "y_ref", _NAN3)
        est = res.estimate
        self._rows.append((t_ns * 1e-9, _PHASE_CODE.get(res.phase, -1), height, r, p, float(y_ref[0]),
                           float(y_ref[1]), float(y_ref[2]), n, e, res.setpoint.thrust_norm,
                           est.height_m if est else math.nan, est.roll_rad if est else math.nan))

    @property
    def trace(self) -> dict[str, np.ndarray]:
        """The per-tick trace so far, ``TRACE_KEYS`` -> array (truth, reference, estimate, thrust)."""
        a = np.asarray(self._rows, dtype=float).reshape(-1, len(TRACE_KEYS))
        return {k: a[:, i].copy() for i, k in enumerate(TRACE_KEYS)}

    async def run(self) -> DemoResult:
        wall0 = time.perf_counter()
        task = asyncio.create_task(self.mission.run(takeover=self.opts.start == "hover"), name="mission")
        mres = await self.drive(task)
        await self.link.close()
        wall = time.perf_counter() - wall0
        truth = self.sim.result()
        tr = self.trace
        metrics = compute_metrics(mres, truth, tr, self.sim_ns * 1e-9, wall,
                                  true_normal_ned=self.sim.plant.world.plane_normal_ned)
        self.rec.log("/result", self.clock.now_ns(), {k: v for k, v in metrics.items()
                                                       if isinstance(v, (int, float, bool, str)) or v is None})
        return DemoResult(mres, truth, metrics, tr)

    async def drive(self, task: "asyncio.Task[MissionResult]") -> MissionResult:
        """Step the simulation in lockstep with the companion until ``task`` (a mission's ``run``)
        ends or ``opts.max_sim_s`` of simulated time pass; the task's result."""
        sim, clock = self.sim, self.clock
        step_ns = int(round(sim.cfg.physics_dt_s * 1e9))
        max_ns = int(self.opts.max_sim_s * 1e9)
        loop = asyncio.get_running_loop()
        ready = getattr(loop, "_ready", None)   # CPython's queue of callbacks to run (see settle)
        # Without hooks the frames the SITL emits during one physics step are collected and fed as
        # one chunk right after that step: the companion handles them in the same order, with the
        # same receive stamp (the clock moves after the step) and before anything it could do in
        # reply reaches the SITL, so nothing changes but the number of feed calls.
        feed = self.transport.feed
        down: list[bytes] = []
        batch = self.downlink_filter is None and self.on_step is None
        if batch:
            sim.set_receiver(down.append)
        try:
            await settle()
            while not task.done():
                nd = clock.next_deadline_ns()
                # never run more than SETTLE_NS ahead without letting the companion react to what it
                # received (a command's ACK, a PARAM_VALUE): mission logic sees replies within 2 ms
                target = min(nd if nd is not None else self.sim_ns + step_ns,
                             self.sim_ns + SETTLE_NS, max_ns)
                while self.sim_ns < target:
                    sim.step()
                    if down:
                        feed(down[0] if len(down) == 1 else b"".join(down))
                        down.clear()
                    self.sim_ns += step_ns
                    clock.advance_to(self.sim_ns)   # receive stamps on the simulated clock
                    if self.on_step is not None:
                        self.on_step(self)
                if self.sim_ns >= max_ns:
                    await settle()
                    task.cancel()
                    break
                # the companion has something to do only if a callback became ready (a deadline
                # reached, a reply's future resolved): otherwise yielding to the loop changes nothing
                if ready is None or len(ready) or _timer_due(loop):
                    await settle()
        finally:
            if batch:
                if down:
                    feed(b"".join(down))
                    down.clear()
                sim.set_receiver(feed)
        try:
            return await task
        except asyncio.CancelledError:
            return MissionResult(Outcome.ABORTED,
                                 reason=f"simulation time limit {self.opts.max_sim_s} s reached")


async def run_lockstep(cfg: AppConfig, opts: DemoOptions, recorder: Recorder | None = None,
                       **kw: Any) -> DemoResult:
    """Run one lockstep landing (see :class:`LockstepRun` for the keyword hooks)."""
    return await LockstepRun(cfg, opts, recorder, **kw).run()


def run_seeds(cfg: AppConfig, opts: DemoOptions, seeds: range | list[int]) -> list[dict[str, Any]]:
    """One lockstep landing per seed (same options otherwise); returns their metrics."""
    out = []
    for seed in seeds:
        res = asyncio.run(run_lockstep(cfg, dataclasses.replace(opts, seed=seed)))
        out.append(res.metrics)
    return out
