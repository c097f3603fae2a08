"""From :class:`~companion.identify.procedure.FlightData` to configuration values; pure, no I/O.

What is measured and which key it sets (each with a one-sigma uncertainty and its fit quality):

* ``controller.latency_s``: the TIMESYNC round trip (median), up + down link. The controller
  treats it as an input delay, which for its linear loops is the same as a delay split between the
  two directions. The split itself is not observable without a common clock (TIMESYNC's offset
  assumes it symmetric); only the sum is written.
* Rate loop per axis, from the body-rate setpoints sent to the rates in ATTITUDE (each sample's own
  PX4 stamp mapped to the companion clock at the typical age it arrives with,
  :func:`~.fit.stamp_offset_s`): a first-order lag ``tau`` after a dead time ``D`` with unit gain
  (PX4's rate integrator), and a second-order model beside it (chosen where it explains clearly
  more). ``D`` is the whole setpoint -> response delay; ``D - latency`` is the rate loop's own dead
  time (``controller.lateral.rate_delay_s``; up link, PX4's scheduling, gyro filter and motor lag
  are in it together and not separable further); ``controller.lateral.rate_tau_s`` = ``tau``
  (pitch, roll). ``controller.vehicle.rate_tau_s`` (the paper-mode model, no dead time of its own)
  is, where the second order is chosen, its equivalent lag ``2 zeta / wn``, else the first-order
  lag fitted with the dead time fixed to the link latency.
* Thrust: the sent collective -> the IMU's specific force along body -z (``-acc_z``, which is the
  rotor thrust per mass, ``K T_felt``, plus body-z drag fitted as ``c * v_down``): gain ``K`` (m/s^2
  per unit), lag and delay. ``controller.vehicle.hover_thrust_norm = g / K`` (level, out of ground
  effect); ``controller.lateral.thrust_delay_s`` = the thrust path's dead time beyond the link plus
  its lag (the height observer models the lag as a dead time); ``touchdown.thrust_lag_s`` = link +
  dead time + 2 lags (the vehicle still feels ~14 % of an older thrust after that).
* Noise levels in the hover (white part, :func:`~.fit.white_noise_std`): rangefinder
  (``touchdown.range_std_m``, from the ground measurement when there is one), vertical position and
  velocity (``estimator.kf_height_std_m``, ``kf_vel_std_m_s``), horizontal ones
  (``controller.lateral.obs_pos_std_m``, ``obs_vel_std_m_s``), their sample period
  (``obs_sample_s``); attitude, gyro and accelerometer noise are reported only. An EKF's output is
  smooth and correlated, which reads low: the written values are floored (:data:`NOISE_FLOORS`).
* Horizontal drag (``controller.lateral.drag_1_s``, 1/s): a level multirotor's thrust has no body
  x/y component, so the accelerometer's body x/y specific force is the horizontal drag per mass:
  ``acc_xy = -c v_xy_body + bias`` (the NED velocity rotated into the body by the attitude, both
  interpolated to the IMU samples), least squares over the OFFBOARD flight (the doublets move the
  vehicle at 0.1-0.5 m/s). Written when the vehicle moved enough for a fit uncertain by at most
  :data:`DRAG_MAX_REL_STD` (else noted, the configured drag kept). The lateral plan's drag model:
  PX4 SIH's 1 1/s against the default 0.19 put the landing point 6-8 cm off on a 10 deg slope.
* Rest height (ground start only): mean rangefinder reading at rest + the mount's body z
  (``estimator.rangefinder_pos_frd_m``) = the CoM height at touchdown on flat ground, written as
  ``gear.height_m`` (feet below the CoM), so the estimator's height at touchdown equals the
  controller's touchdown height whatever the mount's offset. A reading under the sensor's minimum
  at rest (a CoM-mounted sensor) cannot give it: not written, said why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.identify.config import IdentifyConfig
from companion.identify.fit import (FIRST_ORDER, SECOND_ORDER, ResponseFit, RoundTrip, fit_response,
                                    round_trip, stamp_offset_s, white_noise_std)
from companion.identify.procedure import FlightData

G = 9.80665
AXES = ("roll", "pitch", "yaw")
#: written noise levels are at least these (an EKF's smoothed output reads low), SI units
NOISE_FLOORS = {"touchdown.range_std_m": 0.002, "estimator.kf_height_std_m": 0.005,
                "estimator.kf_vel_std_m_s": 0.01, "controller.lateral.obs_pos_std_m": 0.005,
                "controller.lateral.obs_vel_std_m_s": 0.01}
#: the horizontal drag is written when its fit is uncertain by at most this fraction (one sigma)
DRAG_MAX_REL_STD = 0.2
#: and the (averaged) body velocity it is fitted on spans at least this (std, m/s)
DRAG_MIN_SPEED_STD_M_S = 0.01
#: s, moving average on the accelerometer and the velocity before the drag fit
DRAG_SMOOTH_S = 0.5
#: a second-order rate model is chosen when its residual variance is below this fraction of the first order's
SECOND_ORDER_GAIN = 0.7


#: a fit whose residual is within this factor of the output's white noise explains all but the noise
NOISE_RATIO = 1.5


def adequate(fit: ResponseFit, min_r2: float, noise: float) -> bool:
    """A fit is good when it explains ``min_r2`` of the output variance, or when what it leaves is
    the sensor's noise (residual <= :data:`NOISE_RATIO` x its white noise in the hover): a small,
    safe excitation on a noisy sensor (PX4 SIH's IMU: 0.56 m/s^2) gives a low r2 with a precise fit."""
    return fit.r2 >= min_r2 or (math.isfinite(noise) and fit.rmse <= NOISE_RATIO * noise)


def _hover_noise(sig: "Signals", blocks: dict[str, tuple[float, float]], stream: str, col: int) -> float:
    if "hover" not in blocks:
        return math.nan
    w = _window(getattr(sig, stream), *blocks["hover"])
    return white_noise_std(w[:, col]) if w.shape[0] >= 5 else math.nan


@dataclass
class Signals:
    """FlightData as arrays, with PX4 stamps mapped to the companion clock (``t`` columns)."""

    sp: np.ndarray
    att: np.ndarray
    imu: np.ndarray
    pos: np.ndarray
    rng: np.ndarray
    offsets_s: dict[str, float]


def signals(d: FlightData) -> Signals:
    def arr(rows: list, ncol: int) -> np.ndarray:
        return np.asarray(rows, dtype=float).reshape(-1, ncol)
    sp = arr(d.sp, 5)
    out, offs = {}, {}
    for name, ncol in (("att", 8), ("imu", 8), ("pos", 8), ("rng", 4)):
        a = arr(getattr(d, name), ncol)
        if a.shape[0]:
            offs[name] = stamp_offset_s(a[:, 0], a[:, 1])
            a = a.copy()
            a[:, 1] = a[:, 0] + offs[name]
        out[name] = a
    return Signals(sp=sp, offsets_s=offs, **out)


def _window(a: np.ndarray, t0: float, t1: float, col: int = 1) -> np.ndarray:
    return a[(a[:, col] >= t0) & (a[:, col] < t1)] if a.size else a


@dataclass
class IdentifyResult:
    """What identify found: ``values`` config key -> value, ``std`` key -> one-sigma uncertainty,
    ``fits`` name -> ResponseFit, ``measured`` other figures (reported, not written), ``refused``
    reasons (empty: accepted), ``notes``."""

    values: dict[str, Any] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)
    fits: dict[str, ResponseFit] = field(default_factory=dict)
    measured: dict[str, Any] = field(default_factory=dict)
    refused: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    timesync: RoundTrip | None = None

    @property
    def ok(self) -> bool:
        return not self.refused


def _set(res: IdentifyResult, key: str, value: float, std: float = math.nan) -> None:
    res.values[key] = float(value)
    res.std[key] = float(std)


def rate_fits(sig: Signals, blocks: dict[str, tuple[float, float]], latency_s: float
              ) -> dict[str, ResponseFit]:
    """Per axis: ``<axis>`` first order + dead time, ``<axis>_so`` second order + dead time,
    ``<axis>_fo`` first order with the dead time fixed to ``latency_s``."""
    out: dict[str, ResponseFit] = {}
    for ax, name in enumerate(AXES):
        if name not in blocks:
            continue
        t0, t1 = blocks[name]
        w = _window(sig.att, t0, t1 + 0.3)
        u = _window(sig.sp, t0 - 1.0, t1 + 0.3, col=0)
        if w.shape[0] < 10 or u.shape[0] < 2:
            continue
        args = (u[:, 0], u[:, 1 + ax], w[:, 1], w[:, 5 + ax])
        big = 0.6 if ax == 2 else 0.3
        out[name] = fit_response(*args, model=FIRST_ORDER, gain=1.0, delay_bounds_s=(0.0, big),
                                 tau_bounds_s=(0.005, 1.0))
        out[f"{name}_so"] = fit_response(*args, model=SECOND_ORDER, gain=1.0, delay_bounds_s=(0.0, big),
                                         tau_bounds_s=(0.005, 1.0))
        out[f"{name}_fo"] = fit_response(*args, model=FIRST_ORDER, gain=1.0, delay_s=latency_s,
                                         tau_bounds_s=(0.005, 1.5))
    return out


def thrust_fit(sig: Signals, blocks: dict[str, tuple[float, float]]) -> ResponseFit | None:
    """Sent collective -> ``-acc_z`` over the hover and thrust blocks (drag on ``v_down`` fitted)."""
    if "hover" not in blocks:
        return None
    t0 = blocks["hover"][0]
    t1 = blocks.get("thrust", blocks["hover"])[1]
    w = _window(sig.imu, t0, t1 + 0.3)
    u = _window(sig.sp, t0 - 1.0, t1 + 0.3, col=0)
    if w.shape[0] < 10 or u.shape[0] < 2 or sig.pos.shape[0] < 2:
        return None
    vd = np.interp(w[:, 1], sig.pos[:, 1], sig.pos[:, 7])
    return fit_response(u[:, 0], u[:, 4], w[:, 1], -w[:, 4], model=FIRST_ORDER, fit_offset=False,
                        regressors=vd[:, None], delay_bounds_s=(0.0, 0.15), tau_bounds_s=(0.003, 0.3))


def drag_fit(sig: Signals, blocks: dict[str, tuple[float, float]]) -> tuple[float, float, float] | None:
    """``(c, c_std, v_std)``: the horizontal drag per mass (1/s) from the accelerometer's body x/y
    against the body-frame horizontal velocity over the OFFBOARD flight (module docstring), its
    one-sigma uncertainty, and the body speed's spread it was fitted on (m/s); None without data."""
    if "offboard" not in blocks or sig.imu.shape[0] < 50 or sig.pos.shape[0] < 10 or sig.att.shape[0] < 10:
        return None
    t0, t1 = blocks["offboard"]
    w = _window(sig.imu, max(t0, sig.pos[0, 1], sig.att[0, 1]), min(t1, sig.pos[-1, 1], sig.att[-1, 1]))
    if w.shape[0] < 50:
        return None
    t = w[:, 1]
    vn, ve, vd = (np.interp(t, sig.pos[:, 1], sig.pos[:, c]) for c in (5, 6, 7))
    roll, pitch = (np.interp(t, sig.att[:, 1], sig.att[:, c]) for c in (2, 3))
    yaw = np.interp(t, sig.att[:, 1], np.unwrap(sig.att[:, 4]))
    cr, sr, cp, spi, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    # body x and y axes in NED (columns 1 and 2 of R_ned_from_body, ZYX Euler)
    vbx = cy * cp * vn + sy * cp * ve - spi * vd
    vby = (cy * spi * sr - sy * cr) * vn + (sy * spi * sr + cy * cr) * ve + cp * sr * vd
    # the same moving average on both sides (a linear filter keeps the linear relation): the
    # velocity's white noise (~0.02 m/s, as large as the doublets' speeds) would otherwise bias the
    # slope low by var(v) / (var(v) + var(noise)), about half (measured: 0.52 for SIH's 1.0)
    k = max(1, int(round(DRAG_SMOOTH_S / float(np.median(np.diff(t))))))
    box = np.ones(k) / k
    ax_, ay_, vbx, vby = (np.convolve(x, box, mode="valid") for x in (w[:, 2], w[:, 3], vbx, vby))
    n = ax_.shape[0]
    if n < 50:
        return None
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[n:, 0] = -vbx, -vby
    a[:n, 1], a[n:, 2] = 1.0, 1.0          # accelerometer biases per axis
    y = np.concatenate([ax_, ay_])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    dof = max(1, 2 * n - 3)
    # the averaged samples are correlated over k: k times fewer independent ones
    cov = np.linalg.inv(a.T @ a) * float(resid @ resid) / dof * k
    return float(coef[0]), float(math.sqrt(cov[0, 0])), float(np.std(np.concatenate([vbx, vby])))


def analyse(d: FlightData, cfg: IdentifyConfig, rangefinder_z_m: float) -> IdentifyResult:
    """Fit everything :class:`FlightData` allows (module docstring) and decide acceptance.

    ``rangefinder_z_m`` is the rangefinder mount's body z below the CoM (the configuration's
    ``estimator.rangefinder_pos_frd_m[2]``), m.
    """
    res = IdentifyResult()
    if d.stopped:
        res.refused.append(f"the identification flight stopped: {d.stopped}")
    if not d.sp:
        res.refused.append("no setpoint was flown")
        return res
    sig = signals(d)
    res.measured["stamp_offsets_s"] = sig.offsets_s
    res.measured["air_time_s"] = d.air_time_s()
    # -------- link latency
    latency = math.nan
    if d.timesync:
        ts = np.asarray(d.timesync, float)
        rt = round_trip(ts[:, 0], ts[:, 1], ts[:, 2])
        res.timesync = rt
        latency = rt.rtt_s
        _set(res, "controller.latency_s", latency, rt.rtt_std_s / math.sqrt(rt.n))
        if rt.rtt_s > cfg.max_rtt_s:
            res.refused.append(f"TIMESYNC round trip {rt.rtt_s * 1e3:.0f} ms > {cfg.max_rtt_s * 1e3:.0f} ms")
    else:
        res.refused.append("no TIMESYNC answer: the link latency is unknown (pymavlink backend needed)")
    lat0 = latency if math.isfinite(latency) else 0.0
    # -------- thrust
    tf = thrust_fit(sig, d.blocks)
    if tf is None:
        res.refused.append("no hover/thrust data to fit the thrust response")
    else:
        res.fits["thrust"] = tf
        k, sk = tf.gain, tf.std["gain"]
        hover = G / k
        _set(res, "controller.vehicle.hover_thrust_norm", hover, hover * sk / k)
        res.measured["thrust_gain_m_s2"] = {"value": k, "std": sk}
        res.measured["thrust_tau_s"] = {"value": tf.tau_s, "std": tf.std["tau_s"]}
        res.measured["thrust_delay_total_s"] = {"value": tf.delay_s, "std": tf.std["delay_s"]}
        res.measured["vertical_drag_1_s"] = tf.extra[0] if tf.extra else math.nan
        dead = max(0.0, tf.delay_s - lat0)
        _set(res, "controller.lateral.thrust_delay_s", dead + tf.tau_s, math.hypot(tf.std["delay_s"], tf.std["tau_s"]))
        _set(res, "touchdown.thrust_lag_s", lat0 + dead + 2 * tf.tau_s,
             math.hypot(tf.std["delay_s"], 2 * tf.std["tau_s"]))
        noise = _hover_noise(sig, d.blocks, "imu", 4)
        if not adequate(tf, cfg.min_r2, noise):
            res.refused.append(f"thrust response fit explains {tf.r2:.2f} of the variance < {cfg.min_r2} "
                               f"and its residual {tf.rmse:.3g} exceeds {NOISE_RATIO} x the IMU noise {noise:.3g}")
        if hover * sk / k / hover > cfg.max_hover_rel_std:
            res.refused.append(f"hover thrust uncertain by {100 * sk / k:.1f} % > {100 * cfg.max_hover_rel_std:.1f} %")
        px4 = d.px4_params.get("MPC_THR_HOVER")
        if px4 is not None:
            res.measured["px4_MPC_THR_HOVER"] = px4
            res.notes.append(f"hover thrust measured {hover:.4f}, PX4's MPC_THR_HOVER {px4:.4f} "
                             f"({100 * (px4 - hover) / hover:+.1f} %); PX4 streams no hover_thrust_estimate over MAVLink")
        if d.px4_thrust:
            res.measured["px4_hover_collective"] = float(np.median([th for _, th in d.px4_thrust[-20:]]))
    # -------- hover thrust as the hold flew it (cross-check)
    if "hover" in d.blocks and sig.att.shape[0]:
        t0, t1 = d.blocks["hover"]
        u = _window(sig.sp, t0, t1, col=0)
        a = _window(sig.att, t0, t1)
        if u.shape[0] and a.shape[0]:
            c = np.mean(np.cos(a[:, 2]) * np.cos(a[:, 3]))
            res.measured["hover_thrust_hold_mean"] = float(np.mean(u[:, 4]) * c)
    # -------- rate loop
    rf = rate_fits(sig, d.blocks, lat0)
    res.fits.update(rf)
    for name in AXES:
        if name not in rf:
            res.refused.append(f"no {name} doublet data")
            continue
        fo, so = rf[name], rf[f"{name}_so"]
        better = so.rmse ** 2 < SECOND_ORDER_GAIN * fo.rmse ** 2
        res.measured[f"{name}_rate_model"] = SECOND_ORDER if better else FIRST_ORDER
        best = so if better else fo
        noise = _hover_noise(sig, d.blocks, "att", 5 + AXES.index(name))
        if not adequate(best, cfg.min_r2, noise):
            res.refused.append(f"{name} rate response fit explains {best.r2:.2f} of the variance < {cfg.min_r2} "
                               f"and its residual {best.rmse:.3g} exceeds {NOISE_RATIO} x the rate noise {noise:.3g}")
        if name != "yaw" and fo.rel_std("tau_s") > cfg.max_rel_std:
            res.refused.append(f"{name} rate-loop lag uncertain by {100 * fo.rel_std('tau_s'):.0f} % "
                               f"> {100 * cfg.max_rel_std:.0f} %")
    if all(n in rf for n in AXES):
        _set(res, "controller.vehicle.rate_tau_s", 0.0)
        # the paper-mode lag: where the second order is chosen its equivalent lag 2 zeta / wn (its
        # step response's mean delay), else the first order after the link latency. On the SITL's
        # yaw (~20 % overshoot) the latter read 0.26 s and the landing's touchdown attitude error
        # doubled (0.76 -> 1.57 mrad, 3 seeds) against 0.18 s
        pick = [rf[f"{n}_so"] if res.measured[f"{n}_rate_model"] == SECOND_ORDER else rf[f"{n}_fo"] for n in AXES]
        res.values["controller.vehicle.rate_tau_s"] = [f.tau_s for f in pick]
        res.std["controller.vehicle.rate_tau_s"] = [f.std["tau_s"] for f in pick]
        r, p = rf["roll"], rf["pitch"]
        res.values["controller.lateral.rate_tau_s"] = [p.tau_s, r.tau_s]     # (pitch, roll)
        res.std["controller.lateral.rate_tau_s"] = [p.std["tau_s"], r.std["tau_s"]]
        dead = 0.5 * (r.delay_s + p.delay_s) - lat0
        _set(res, "controller.lateral.rate_delay_s", max(0.0, dead),
             0.5 * math.hypot(r.std["delay_s"], p.std["delay_s"]))
    # -------- horizontal drag
    df = drag_fit(sig, d.blocks)
    if df is not None:
        c, c_std, v_std = df
        res.measured["horizontal_drag_1_s"] = {"value": c, "std": c_std, "speed_std_m_s": v_std}
        if v_std >= DRAG_MIN_SPEED_STD_M_S and c > 0.0 and c_std <= DRAG_MAX_REL_STD * c:
            _set(res, "controller.lateral.drag_1_s", c, c_std)
        else:
            res.notes.append(f"horizontal drag {c:.3g} ± {c_std:.2g} 1/s on a body speed spread of "
                             f"{v_std:.3f} m/s: too uncertain, controller.lateral.drag_1_s not written")
    # -------- noise levels in the hover
    if "hover" in d.blocks:
        t0, t1 = d.blocks["hover"]
        pos, att, imu, rng = (_window(x, t0, t1) for x in (sig.pos, sig.att, sig.imu, sig.rng))
        noise: dict[str, float] = {}
        if pos.shape[0] >= 5:
            noise.update({"pos_n_m": white_noise_std(pos[:, 2]), "pos_e_m": white_noise_std(pos[:, 3]),
                          "pos_d_m": white_noise_std(pos[:, 4]), "vel_n_m_s": white_noise_std(pos[:, 5]),
                          "vel_e_m_s": white_noise_std(pos[:, 6]), "vel_d_m_s": white_noise_std(pos[:, 7])})
            dt = float(np.median(np.diff(pos[:, 0])))
            _set(res, "controller.lateral.obs_sample_s", dt)
            _floor(res, "estimator.kf_height_std_m", noise["pos_d_m"])
            _floor(res, "estimator.kf_vel_std_m_s", noise["vel_d_m_s"])
            _floor(res, "controller.lateral.obs_pos_std_m", 0.5 * (noise["pos_n_m"] + noise["pos_e_m"]))
            _floor(res, "controller.lateral.obs_vel_std_m_s", 0.5 * (noise["vel_n_m_s"] + noise["vel_e_m_s"]))
        if att.shape[0] >= 5:
            noise.update({f"att_{n}_rad": white_noise_std(att[:, 2 + i]) for i, n in enumerate(AXES)})
            noise.update({f"rate_{n}_rad_s": white_noise_std(att[:, 5 + i]) for i, n in enumerate(AXES)})
        if imu.shape[0] >= 5:
            noise.update({f"acc_{c}_m_s2": white_noise_std(imu[:, 2 + i]) for i, c in enumerate("xyz")})
            noise.update({f"gyro_{c}_rad_s": white_noise_std(imu[:, 5 + i]) for i, c in enumerate("xyz")})
        ok = rng[np.isfinite(rng[:, 2])] if rng.shape[0] else rng
        if ok.shape[0] >= 5:
            noise["range_m"] = white_noise_std(ok[:, 2])
        res.measured["noise_hover"] = noise
    # -------- rest height
    if "ground" in d.blocks:
        t0, t1 = d.blocks["ground"]
        g = _window(sig.rng, t0, t1)
        valid = g[np.isfinite(g[:, 2])] if g.shape[0] else g
        if valid.shape[0] >= 5:
            r_mean, r_std = float(np.mean(valid[:, 2])), float(np.std(valid[:, 2]))
            res.measured["range_at_rest_m"] = {"mean": r_mean, "std": r_std, "n": int(valid.shape[0])}
            _set(res, "gear.height_m", r_mean + rangefinder_z_m, r_std / math.sqrt(valid.shape[0]))
            _floor(res, "touchdown.range_std_m", r_std)
        elif g.shape[0] and np.any(g[:, 3] > 0):
            res.notes.append("rangefinder under its minimum at rest: the rest height is not measurable "
                             "(gear.height_m not written)")
        else:
            res.notes.append("no rangefinder reading at rest: gear.height_m not written")
    if "touchdown.range_std_m" not in res.values and "range_m" in res.measured.get("noise_hover", {}):
        _floor(res, "touchdown.range_std_m", res.measured["noise_hover"]["range_m"])
    return res


def _floor(res: IdentifyResult, key: str, value: float) -> None:
    if not math.isfinite(value):
        return
    floor = NOISE_FLOORS.get(key, 0.0)
    if value < floor:
        res.notes.append(f"{key}: measured {value:.4g}, written as the floor {floor:g}")
    _set(res, key, max(value, floor))
