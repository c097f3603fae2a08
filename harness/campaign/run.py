"""One campaign landing: the sampled conditions -> a lockstep SITL run -> one CSV row.

:func:`demo_options_for` is what ``companion demo --campaign-run SEED:INDEX`` calls to replay a run
bit for bit; :func:`execute_run` is the Dask task (runs inside a worker process, or a thread of this
one), with the wall-clock timeout around the landing.

How the conditions enter the simulation (:meth:`LandingSpec.build_sim`):

* slope (inclination + fall-line azimuth, as the equivalent roll/pitch) -> the SITL world *and*
  the companion's ``[slope]`` config (the companion is told the slope, as in the paper);
* friction coefficient -> the plant's foot-surface contact model (``PlantConfig.friction_mu``);
* mass / inertia / thrust-coefficient factors and the CoM offset -> the plant's *true*
  :class:`sitl.vehicle.VehicleParams`; the companion and PX4's allocator keep the nominal one;
* wind speed/direction (horizontal, steady) and gust std -> the plant's disturbances;
* noise scale -> every sensor-noise std and the force/torque noise xi (0 turns them off);
* latency -> ``SimConfig.latency_ms`` (companion -> PX4), telemetry latency ->
  ``SimConfig.telemetry_latency_ms`` (PX4 -> companion);
* the envelope's ``[run] vehicle`` -> the nominal airframe the factors multiply, its PX4 parameters,
  and the companion's spec-sheet configuration (:func:`campaign_config`);
* start height and yaw misalignment -> the hover start the companion takes over from;
* start attitude / rate kick -> added to the true attitude (roll, pitch) and body rates at the
  first physics step after the landing starts (``t0``), so the landing begins perturbed.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from companion.config import AppConfig, SlopeConfig
from harness.campaign.envelope import (
    Conditions,
    Envelope,
    check_seed_index,
    load_envelope,
    sample_conditions,
)
from harness.campaign.success import DEFAULT_CRITERIA, Failure, SuccessCriteria, evaluate_success
from harness.lockstep import DemoOptions, DemoResult, LockstepRun

log = logging.getLogger(__name__)

WALL_TIMEOUT_GRACE_S = 2.0   # s, after a wall-clock timeout: how long the cancelled run may take to stop


class RunCancelled(Exception):
    """Raised inside a landing (from the per-step hook) once its wall-clock budget is spent."""


@dataclass(frozen=True, slots=True)
class LandingSpec:
    """Everything one campaign landing depends on, besides the application config.

    ``demo_options()`` is the DemoOptions-like view (what ``companion demo`` knows how to show);
    ``build_sim()`` the simulation with every condition applied; ``run(cfg)`` the landing.
    """

    campaign_seed: int
    index: int
    conditions: Conditions
    max_sim_s: float = 40.0        # s, simulated-time limit
    rc: bool = True                # robust compensator on
    vehicle: Any = None            # sitl.vehicle_file.VehicleFile of the envelope's [run] vehicle (None: paper)

    # ------------------------------------------------------------------ views
    def app_overrides(self) -> dict[str, Any]:
        """``section.key`` -> value the application config needs for this run (the slope)."""
        c = self.conditions
        return {"slope.roll_deg": c.slope_roll_deg, "slope.pitch_deg": c.slope_pitch_deg}

    def app_config(self, base: AppConfig) -> AppConfig:
        """``base`` with :meth:`app_overrides` applied (same values as ``load_config(.., overrides)``)."""
        c = self.conditions
        return dataclasses.replace(base, slope=SlopeConfig(roll_deg=c.slope_roll_deg,
                                                           pitch_deg=c.slope_pitch_deg))

    def demo_options(self) -> DemoOptions:
        c = self.conditions
        return DemoOptions(slope_roll_deg=c.slope_roll_deg, slope_pitch_deg=c.slope_pitch_deg,
                           height_m=c.start_height_m, seed=c.sim_seed, rc=self.rc, mismatch="none",
                           wind_m_s=c.wind_speed_m_s, gust_m_s=c.gust_std_m_s, latency_ms=c.latency_ms,
                           noise=c.noise_scale > 0.0, max_sim_s=self.max_sim_s, vehicle=self.vehicle,
                           telemetry_latency_ms=c.telemetry_latency_ms)

    def true_vehicle(self, nominal):
        """The plant's real airframe: ``nominal`` with the mismatch factors and the CoM offset."""
        c = self.conditions
        d = math.radians(c.com_offset_dir_deg)
        com = tuple(a + b for a, b in zip(nominal.com_offset_frd_m,
                                          (c.com_offset_m * math.cos(d), c.com_offset_m * math.sin(d), 0.0)))
        ix, iy, iz = nominal.inertia_kg_m2
        return dataclasses.replace(
            nominal, mass_kg=nominal.mass_kg * c.mass_factor,
            inertia_kg_m2=(ix * c.inertia_x_factor, iy * c.inertia_y_factor, iz * c.inertia_z_factor),
            thrust_coeff=nominal.thrust_coeff * c.thrust_coeff_factor, com_offset_frd_m=com)

    def plant_config(self):
        from sitl.plant import PlantConfig
        from sitl.sensors import SensorNoise
        from sitl.vehicle import paper_vehicle

        c = self.conditions
        nominal = paper_vehicle() if self.vehicle is None else self.vehicle.vehicle
        base = PlantConfig()
        s = c.noise_scale
        noise = SensorNoise(**{f.name: getattr(base.sensor_noise_std, f.name) * s
                               for f in dataclasses.fields(SensorNoise)})
        w = math.radians(c.wind_dir_deg)
        return PlantConfig(
            nominal=nominal, true=self.true_vehicle(nominal),
            slope_roll_deg=c.slope_roll_deg, slope_pitch_deg=c.slope_pitch_deg, friction_mu=c.friction_mu,
            start="hover",
            start_height_m=c.start_height_m, start_yaw_rad=math.radians(c.yaw_misalignment_deg),
            wind_ned_m_s=(c.wind_speed_m_s * math.cos(w), c.wind_speed_m_s * math.sin(w), 0.0),
            gust_std_m_s=c.gust_std_m_s, xi_force_std_n=base.xi_force_std_n * s,
            xi_torque_std_nm=base.xi_torque_std_nm * s, sensor_noise=s > 0.0, sensor_noise_std=noise)

    def build_sim(self, param_overrides: dict[str, float] | None = None):
        from sitl.sim import SimConfig, Simulation
        c = self.conditions
        overrides = dict(self.vehicle.px4_params) if self.vehicle is not None else {}
        overrides.update(param_overrides or {})
        return Simulation(SimConfig(plant=self.plant_config(), seed=c.sim_seed, latency_ms=c.latency_ms,
                                    telemetry_latency_ms=c.telemetry_latency_ms, param_overrides=overrides))

    def kick(self) -> "StartKick":
        c = self.conditions
        return StartKick(math.radians(c.start_roll_deg), math.radians(c.start_pitch_deg),
                         (c.start_rate_p_rad_s, c.start_rate_q_rad_s, c.start_rate_r_rad_s))

    # ------------------------------------------------------------------ the landing
    async def run(self, cfg: AppConfig, recorder=None, *,
                  on_step: Callable[[LockstepRun], None] | None = None) -> DemoResult:
        """The landing in lockstep. ``cfg``: the application config *with* :meth:`app_overrides`
        applied (use :meth:`app_config`). ``on_step`` is called after the kick hook each step."""
        kick = self.kick()
        if on_step is None:
            hook: Callable[[LockstepRun], None] = kick
        else:
            def hook(run: LockstepRun) -> None:
                kick(run)
                on_step(run)
        res = await LockstepRun(cfg, self.demo_options(), recorder, sim=self.build_sim(), on_step=hook).run()
        res.metrics["kick_t_s"] = kick.applied_at_s if kick.applied_at_s is not None else math.nan
        return res


class StartKick:
    """Per-step hook: at the first step with a landing plan (``t0``), add the attitude and rate kick
    to the plant's true state. No-op (no state reset) when every kick is zero."""

    def __init__(self, droll_rad: float, dpitch_rad: float, drate_frd_rad_s: tuple[float, float, float]) -> None:
        self.droll_rad, self.dpitch_rad, self.drate_frd_rad_s = droll_rad, dpitch_rad, drate_frd_rad_s
        self.applied_at_s: float | None = None
        self._zero = droll_rad == 0.0 and dpitch_rad == 0.0 and not any(drate_frd_rad_s)

    def __call__(self, run: LockstepRun) -> None:
        if self.applied_at_s is not None or run.mission.core.t0_s is None:
            return
        self.applied_at_s = run.sim_ns * 1e-9
        if self._zero:
            return
        from sitl.dynamics import euler_from_quat, quat_from_euler
        plant = run.sim.plant
        st = plant.state
        roll, pitch, yaw = euler_from_quat(*(float(v) for v in st.q_wxyz))
        q = quat_from_euler(roll + self.droll_rad, pitch + self.dpitch_rad, yaw)
        w = [float(a) + b for a, b in zip(st.omega_frd_rad_s, self.drate_frd_rad_s)]
        plant.reset_state(q_wxyz=q, omega_frd_rad_s=w)


def _envelope(envelope: Envelope | str | Path | None) -> Envelope:
    return envelope if isinstance(envelope, Envelope) else load_envelope(envelope)


def demo_options_for(seed: int, index: int, envelope: Envelope | str | Path | None = None, *,
                     rc: bool = True) -> tuple[dict[str, Any], LandingSpec]:
    """What ``companion demo --campaign-run SEED:INDEX [--envelope FILE]`` needs to replay a run.

    Returns
    -------
    overrides : dict
        ``section.key`` -> value for :func:`companion.config.load_config` (the slope).
    spec : LandingSpec
        ``spec.demo_options()`` (a :class:`DemoOptions`), ``spec.build_sim()`` and
        ``await spec.run(cfg, recorder)`` reproduce the campaign's run bit for bit (every metric
        except wall time) when ``cfg`` is the campaign's config plus ``overrides``.

    Raises
    ------
    ConfigError
        Bad seed/index or envelope.
    """
    check_seed_index(seed, index)
    env = _envelope(envelope)
    spec = LandingSpec(seed, index, sample_conditions(seed, index, env), env.max_sim_s, rc, env.vehicle_file())
    return spec.app_overrides(), spec


def campaign_config(envelope: Envelope, config: str | None, sets: Iterable[str] = (),
                    extra: dict[str, Any] | None = None) -> AppConfig:
    """The companion's configuration of a campaign: ``--config`` and ``--set`` (then ``extra``), over
    the spec-sheet values of the envelope's ``[run] vehicle`` if it has one (:mod:`harness.vehicles`).

    Raises
    ------
    ConfigError
        A bad file, override or vehicle.
    """
    from companion.config import load_config, parse_override
    overrides = dict(parse_override(s) for s in sets)
    overrides.update(extra or {})
    vf = envelope.vehicle_file()
    if vf is not None:
        from harness.vehicles import layered_overrides
        overrides = layered_overrides(vf, config, overrides)
    return load_config(config, overrides)


def replay_campaign_run(seed: int, index: int, envelope: Envelope | str | Path | None, cfg: AppConfig, *,
                        rc: bool = True, recorder=None) -> tuple[DemoResult, dict[str, Any]]:
    """Re-run campaign run ``seed:index`` in this process (what ``companion demo --campaign-run``
    does): ``cfg`` is the campaign's application config *without* the slope (the run sets it).
    Returns the result and the run's CSV row (same figures as the campaign's, wall times aside)."""
    _overrides, spec = demo_options_for(seed, index, envelope, rc=rc)
    task = RunTask(spec, cfg)
    wall0 = time.perf_counter()
    res = asyncio.run(spec.run(spec.app_config(cfg), recorder))
    row = base_row(task)
    row.update(run_wall_s=time.perf_counter() - wall0, worker="", zombie=False)
    return res, row_from_result(row, task, res)


def parse_campaign_run(text: str) -> tuple[int, int]:
    """``"SEED:INDEX"`` -> (seed, index).

    Raises
    ------
    ConfigError
        Not two integers >= 0 separated by a colon.
    """
    from companion.errors import ConfigError
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        seed, index = int(parts[0]), int(parts[1])
    except ValueError:
        raise ConfigError(f"--campaign-run {text!r}: expected SEED:INDEX, e.g. 7:42") from None
    check_seed_index(seed, index)
    return seed, index


# --------------------------------------------------------------------------- the Dask task
@dataclass(frozen=True, slots=True)
class RunFaults:
    """Fault injection for tests of the campaign machinery (never set in a real campaign).

    ``hang_s``: at the first physics step, block this long ignoring cancellation (a hung run);
    ``crash_once_file``: if this file does not exist, create it and kill the worker process
    (``os._exit``) -- the retry then runs normally; ``raise_error``: raise inside the landing.
    """

    hang_s: float = 0.0
    crash_once_file: str | None = None
    raise_error: bool = False


@dataclass(frozen=True, slots=True)
class RunTask:
    """One unit of work shipped to a worker (pickled)."""

    spec: LandingSpec
    cfg: AppConfig                  # the variant's application config, before the slope overrides
    variant: str = ""               # sweep label ("" without a sweep), e.g. "latency_ms=30"
    wall_timeout_s: float = 120.0   # s, wall-clock budget of the landing
    criteria: SuccessCriteria = DEFAULT_CRITERIA
    faults: RunFaults = RunFaults()


TRUTH_EXTRAS = ("on_patch", "all_legs_contact_time_s", "landing_point_error_final_m", "settled",
                "px4_landed", "armed", "failsafe")


def _worker_address() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return ""


def _quiet_worker_logging() -> None:
    """In a worker process nobody configured logging: without a handler, Python's last-resort
    handler would print every failsafe message to the worker's stderr, over the progress bar. The
    row carries the reason instead."""
    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.NullHandler())


def execute_run(task: RunTask) -> dict[str, Any]:
    """Run one landing with a wall-clock timeout and return its CSV row (never raises for a landing
    that fails, times out or errors: that is recorded in ``status`` / ``failures`` / ``reason``).

    The landing runs in a thread of this process; if it has not finished after
    ``task.wall_timeout_s`` it is told to stop (its per-step hook raises :class:`RunCancelled`) and
    the row is a ``wall_timeout`` failure. A run that does not stop within
    :data:`WALL_TIMEOUT_GRACE_S` either is left behind and the row says ``zombie = True`` (the
    campaign then restarts that worker).
    """
    spec, faults = task.spec, task.faults
    _quiet_worker_logging()
    if faults.crash_once_file and not os.path.exists(faults.crash_once_file):
        Path(faults.crash_once_file).write_text("crashed once\n")
        os._exit(13)
    wall0 = time.perf_counter()
    cancel = threading.Event()
    box: dict[str, Any] = {}

    def on_step(run: LockstepRun) -> None:
        if faults.hang_s > 0 and "hung" not in box:
            box["hung"] = True
            time.sleep(faults.hang_s)
        if faults.raise_error and run.mission.core.t0_s is not None:
            raise RuntimeError("injected error")
        if cancel.is_set():
            raise RunCancelled(f"cancelled at sim time {run.sim_ns * 1e-9:.3f} s")

    def target() -> None:
        try:
            cfg = spec.app_config(task.cfg)
            box["result"] = asyncio.run(spec.run(cfg, on_step=on_step))
        except BaseException as exc:  # noqa: BLE001 -- every failure of the landing becomes a row
            box["error"] = exc
            box["traceback"] = traceback.format_exc(limit=6)

    th = threading.Thread(target=target, name=f"landing-{spec.campaign_seed}-{spec.index}", daemon=True)
    th.start()
    th.join(task.wall_timeout_s)
    timed_out = th.is_alive()
    if timed_out:
        cancel.set()
        th.join(WALL_TIMEOUT_GRACE_S)
    zombie = th.is_alive()
    row = base_row(task)
    row["run_wall_s"] = time.perf_counter() - wall0
    row["worker"] = _worker_address()
    row["zombie"] = zombie
    res: DemoResult | None = box.get("result")
    if timed_out:
        return finish_row(row, task, None, None, Failure.WALL_TIMEOUT,
                          f"wall-clock timeout: no result after {task.wall_timeout_s:g} s")
    if res is None:
        exc = box.get("error")
        reason = f"{type(exc).__name__}: {exc}" if exc is not None else "no result"
        if isinstance(exc, RunCancelled):
            return finish_row(row, task, None, None, Failure.WALL_TIMEOUT, reason)
        log.warning("campaign run %s:%s failed: %s", spec.campaign_seed, spec.index, box.get("traceback"))
        return finish_row(row, task, None, None, Failure.ERROR, reason)
    return row_from_result(row, task, res)


def row_from_result(row: dict[str, Any], task: RunTask, res: DemoResult) -> dict[str, Any]:
    """Finish ``row`` (from :func:`base_row`) with a completed landing's result: ``sim_timeout``
    if it reached the simulated-time limit, else judged on its ground truth."""
    spec = task.spec
    run_failure = None
    reason = res.mission.reason
    if res.metrics.get("sim_s", 0.0) >= spec.max_sim_s - 1e-9:
        run_failure = Failure.SIM_TIMEOUT
        reason = f"simulated-time limit {spec.max_sim_s:g} s reached" + (f" ({reason})" if reason else "")
    return finish_row(row, task, res, res.truth, run_failure, reason)


def base_row(task: RunTask) -> dict[str, Any]:
    """Identification and conditions of a task's row (every row starts with these)."""
    spec = task.spec
    row: dict[str, Any] = {"campaign_seed": spec.campaign_seed, "index": spec.index,
                           "variant": task.variant, "rc": spec.rc}
    row.update(spec.conditions.as_dict())
    row["friction_angle_deg"] = spec.conditions.friction_angle_deg
    return row


def finish_row(row: dict[str, Any], task: RunTask, res: DemoResult | None, truth: dict[str, Any] | None,
               run_failure: Failure | None, reason: str) -> dict[str, Any]:
    """Add the verdict, the metrics and the ground-truth extras to ``row``."""
    truth = truth or {}
    tf = res.metrics.get("tf_s") if res is not None else None
    v = evaluate_success(truth, tf, task.criteria, run_failure)
    row.update(status=(run_failure.value if run_failure else "completed"), success=v.success,
               failures=v.codes, severity=v.severity, reason=reason or "")
    metrics = dict(res.metrics) if res is not None else {}
    for k, val in metrics.items():
        if isinstance(val, (int, float, str, bool)) or val is None:
            row[k] = val
    for k in TRUTH_EXTRAS:
        val = truth.get(k)
        row[k] = val if isinstance(val, (int, float, str, bool)) or val is None else str(val)
    commit = res.mission.commit if res is not None else None
    for k in ("t_to_tf_s", "above_td_m", "sink_m_s", "attitude_error_rad", "normal_speed_m_s",
              "tangential_speed_m_s", "landing_point_error_m"):
        # the (last) approach at its go-around commit point: what the go-around judged there
        row[f"commit_{k}"] = commit.get(k, math.nan) if commit else math.nan
    legs = truth.get("legs_in_contact")
    row["legs_in_contact_end"] = sum(bool(x) for x in legs) if legs is not None else None
    td, t_all = truth.get("touchdown_time_s"), truth.get("all_legs_contact_time_s")
    row["touchdown_time_error_s"] = (td - tf) if td is not None and tf is not None else math.nan
    row["all_legs_delay_s"] = (t_all - td) if td is not None and t_all is not None else math.nan
    return row
