"""Landing plans as pure functions of the controller's fixed design and a :class:`~.plan.PlanRequest`.

:func:`plan_landing` is the heavy part of :meth:`~.pipeline.Controller.plan`: the reference with
the leg-clearance search and the LQT sweeps (paper mode), or in lateral mode the altitude sigmoid,
the planned attitude histories of the two coupled axes and their time-varying laws. Nothing here
reads or writes the controller's changing state, so a plan can be solved in a worker thread or
process and replays bit for bit. Also the hold laws (:func:`hold_plans`, :func:`lateral_hold_laws`)
and the nominal closed-loop prediction of a coupled axis (:func:`predict_lateral`).
"""

from __future__ import annotations

import numpy as np

from companion.controller.config import CHANNELS
from companion.controller.design import ControllerDesign
from companion.controller.lateral import (
    AXES,
    AxisLaw,
    CoupledDiscretisation,
    LawWeights,
    axis_laws,
    hold_rows,
    plan_lateral,
)
from companion.controller.lqt import LqtPlan, hold_plan, sweep, sweep_ltv
from companion.controller.plan import AxisState, LandingPlan, PlanRequest
from companion.controller.reference import (
    LandingReference,
    SampledSegment,
    SigmoidSegment,
    check_clearance,
    plan_landing_reference,
)

__all__ = ["LATERAL_PLAN_ROUNDS", "height_sweep", "hold_plans", "lateral_hold_laws", "plan_landing",
           "predict_lateral", "sink_beta"]

#: Lateral mode: rounds of (lateral plan -> height delay for leg clearance) before giving up on
#: consistency (the last lateral plan is then used with the last height reference).
LATERAL_PLAN_ROUNDS = 4


def plan_landing(d: ControllerDesign, req: PlanRequest, lateral_rounds: int = LATERAL_PLAN_ROUNDS) -> LandingPlan:
    """The landing plan of a request: reference from ``req.y0`` at ``req.t0_s`` over the design's
    ``n_steps`` periods, and the laws that track it (see :meth:`~.pipeline.Controller.plan`).

    Raises
    ------
    PlanError
        Leg clearance infeasible from this state.
    """
    n = d.n_steps
    dur = n * d.dt
    cfg = d.config
    t0_s, y0 = req.t0_s, req.y0
    if d.lateral is not None:
        assert req.x0 is not None
        return _plan_lateral(d, req.x0, req.hover_eff, t0_s, y0, n, dur, lateral_rounds, req.latency_s)
    ref = plan_landing_reference(y0, d.slope, d.gear, float(t0_s), dur, d.shapes, margin_m=cfg.clearance_margin_m)
    t = t0_s + d.dt * np.arange(n + 1)
    yr, _, _ = ref.evaluate(t)
    plans = tuple(sweep(d.discrete[ch], cfg.channel(ch).q1, cfg.channel(ch).s1, cfg.channel(ch).r,
                        yr[:, i], float(t0_s), stationary=d.stationary[ch])
                  for i, ch in enumerate(CHANNELS))
    return LandingPlan(ref, plans, check_clearance(ref, d.slope, d.gear), n_steps=n)


def _plan_lateral(d: ControllerDesign, x0: dict[str, AxisState], hover_eff: float, t0: float,
                  y0: tuple[float, float, float, float], n: int, dur: float, rounds: int,
                  latency_s: float | None = None) -> LandingPlan:
    """Lateral mode of :func:`plan_landing`: altitude sigmoid + planned attitude histories + coupled LQTs.

    The height reference is the altitude sigmoid plus the change of the height above the slope
    that the planned horizontal motion causes (:meth:`LateralGeometry.height_offset`), so the
    altitude profile stays the smooth sigmoid whatever the swoop. Rounds: plan the lateral axes
    for the current sigmoid (its ``z''`` scales the thrust direction's acceleration, its sink
    rate sets the touchdown velocity), then let the leg-clearance search delay the sigmoid for
    those attitude histories; repeat with the delayed sigmoid until it no longer changes.
    """
    ld = d.lateral
    assert ld is not None
    cfg = d.config
    lc = cfg.lateral
    dt = d.dt
    g = ld.g
    geo = ld.geometry
    sh = d.shapes[0]
    h_td = d.touchdown_height
    t = t0 + dt * np.arange(n + 1)
    thrust_limit = cfg.limits.thrust_max_norm - lc.thrust_reserve_norm
    p_star, _ = geo.targets(0.0)
    off0 = float(geo.height_offset(x0["forward"].pos, x0["right"].pos, p_star))
    h0 = float(y0[0])
    beta = sink_beta(d, h0 - off0, t0, dur, lc.min_touchdown_sink_m_s)
    ref = None
    res = None
    for _ in range(rounds):
        hseg = SigmoidSegment(h0 - off0, h_td, t0 + sh.start_fraction * dur,
                              t0 + sh.end_fraction * dur, sh.alpha_1_s, beta)
        _, _, ddz = hseg.evaluate(t)
        _, dz_tf, _ = hseg.evaluate(t0 + dur - 1e-9)
        res = plan_lateral(geo, ld.discrete, g + ddz[:n], float(-dz_tf[0]), x0,
                           dt_s=dt, match_window_s=lc.match_window_s, maneuver_s=lc.maneuver_s,
                           max_accel=lc.max_att_accel_rad_s2, thrust_limit=thrust_limit, hover_eff=hover_eff,
                           g=g, iterations=lc.plan_iterations, excursion_weight=lc.excursion_weight,
                           max_excursion_m=lc.max_excursion_m, jerk_weight_s2=lc.jerk_weight_s2)
        pf, pr = res.plans["forward"], res.plans["right"]
        off = SampledSegment(t0, dt, geo.height_offset(pf.x[:, 0], pr.x[:, 0], p_star))
        att = (SampledSegment(t0, dt, pr.x[:, 2]), SampledSegment(t0, dt, pf.x[:, 2]), t0 + res.k_match * dt)
        ref = plan_landing_reference(y0, d.slope, d.gear, t0, dur, d.shapes,
                                     margin_m=cfg.clearance_margin_m, attitude=att, height_beta=beta,
                                     height_offset=off)
        if ref.height_beta == beta:
            break
        beta = ref.height_beta
    assert ref is not None and res is not None
    yr, _, _ = ref.evaluate(t)
    _, _, ddz = ref.segments[0].base.evaluate(t)
    g_arr = g + ddz[:n]
    plans = []
    for i, ch in enumerate(CHANNELS):
        cc = cfg.channel(ch)
        if ch == "height":
            plans.append(height_sweep(d, ref, t, yr[:, i], t0))
        elif ch == "yaw":
            plans.append(sweep(d.discrete[ch], cc.q1, cc.s1, cc.r, yr[:, i], t0, stationary=d.stationary[ch]))
        else:   # stationary hold of the slope attitude: the law after tf
            plans.append(hold_plan(d.discrete[ch], cc.q1, cc.r, [ref.yd[i]], t0 + dur, stationary=d.stationary[ch]))
    weights = LawWeights(q=(lc.q_pos_1_m2_s, lc.q_vel_1_m2_s3, lc.q_att_1_rad2_s, lc.q_rate_s_rad2),
                         q_att_matched=lc.q_att_matched_1_rad2_s, r=lc.r_s_rad2,
                         s=(lc.s_pos_1_m2, lc.s_vel_s2_m2, lc.s_att_1_rad2, lc.s_rate_s2_rad2),
                         s_tf_fraction=lc.s_tf_fraction, deadline_steps=int(round(lc.correction_deadline_s / dt)),
                         lead_steps=((cfg.latency_s if latency_s is None else latency_s)
                                     + lc.rate_delay_s) / dt)
    pre, post, post_ang = [], [], []
    for ax, ch in zip(AXES, ("pitch", "roll")):
        st = d.stationary[ch]
        a_s = ref.yd[CHANNELS.index(ch)]
        post.append((np.array([0.0, 0.0, st.k[0, 0], st.k[0, 1], 0.0]), float(st.ff_per_y[0, 0] * a_s)))
        pre.append(hold_rows(ld.hold[ax], float(x0[ax].pos), g))
        post_ang.append(a_s)
    laws = axis_laws([res.plans[ax] for ax in AXES], [ld.discrete[ax] for ax in AXES], g_arr,
                     weights, pre, post, post_ang)
    lat = (laws[0], laws[1])
    return LandingPlan(ref, tuple(plans), check_clearance(ref, d.slope, d.gear), lat, res,
                       n_steps=n, hover_eff=hover_eff)


def height_sweep(d: ControllerDesign, ref: LandingReference, t: np.ndarray, y_ref: np.ndarray,
                 t0: float) -> LqtPlan:
    """Lateral mode: the height LQT; with ``lateral.height_q_rate`` > 0 it also weights the height-rate
    error against the planned rate over the last ``height_rate_window_s`` (and at ``tf``)."""
    ld = d.lateral
    assert ld is not None
    cfg = d.config
    lc = cfg.lateral
    cc = cfg.channel("height")
    dm = d.discrete["height"]
    st = ld.height_stationary
    if lc.height_q_rate == 0.0 and lc.height_s_rate == 0.0:
        return sweep(dm, lc.height_q1, cc.s1, cc.r, y_ref, t0, stationary=st)
    dt = d.dt
    n = len(y_ref) - 1
    _, dyr, _ = ref.evaluate(t)
    x_ref = np.stack([y_ref, dyr[:, 0]], axis=1)
    k_w = int(round(lc.height_rate_window_s / dt))
    q_seq = np.zeros((n, 2, 2))
    q_seq[:, 0, 0] = lc.height_q1 * dt
    if k_w > 0:
        q_seq[max(n - k_w, 0):, 1, 1] = lc.height_q_rate * dt
    s_mat = np.diag([float(np.asarray(cc.s1, dtype=float).reshape(-1)[0]), lc.height_s_rate])
    r_mat = np.asarray(cc.r, dtype=float).reshape(1, 1) * dt
    gains, ff, p0 = sweep_ltv(np.repeat(dm.ad[None], n, axis=0), np.repeat(dm.bd[None], n, axis=0), q_seq,
                              r_mat, s_mat, x_ref, np.zeros((n, 1)))
    k_inf = st.k[None]
    all_gains = np.concatenate([k_inf, gains, k_inf], axis=0)
    all_ff = np.concatenate([(st.ff_per_y @ y_ref[:1])[None], ff, (st.ff_per_y @ y_ref[-1:])[None]], axis=0)
    yy = y_ref.reshape(-1, 1)
    all_y = np.concatenate([yy[:1], yy[:-1], yy[-1:]], axis=0)
    return LqtPlan(float(t0), dt, n, all_gains, all_ff, all_y, p0, np.zeros(2), st)


def sink_beta(d: ControllerDesign, z0: float, t0: float, dur: float, sink: float) -> float:
    """Smallest height ``beta >= shapes[0].beta`` whose sigmoid descends at least ``sink`` m/s at ``tf``
    (bisection; the sink rate grows with ``beta`` up to the mid-point at ``tf``)."""
    sh = d.shapes[0]
    h_td = d.touchdown_height
    ts, te = t0 + sh.start_fraction * dur, t0 + sh.end_fraction * dur
    b_max = 0.5 * sh.alpha_1_s * (te - ts)

    def rate(beta: float) -> float:
        _, dz, _ = SigmoidSegment(z0, h_td, ts, te, sh.alpha_1_s, beta).evaluate(t0 + dur - 1e-9)
        return float(-dz[0])

    lo = sh.beta
    if z0 <= h_td or rate(lo) >= sink:
        return lo
    hi = b_max
    if rate(hi) < sink:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if rate(mid) >= sink:
            hi = mid
        else:
            lo = mid
    return hi


def hold_plans(d: ControllerDesign, target: tuple[float, float, float, float], t_s: float) -> tuple[LqtPlan, ...]:
    """Stationary laws holding ``target`` (height, roll, pitch, yaw) per channel."""
    cfg = d.config
    return tuple(hold_plan(d.discrete[ch], cfg.channel(ch).q1, cfg.channel(ch).r, [target[i]], t_s,
                           stationary=d.stationary[ch])
                 for i, ch in enumerate(CHANNELS))


def lateral_hold_laws(d: ControllerDesign, p_hold: dict[str, float], angle_ref: tuple[float, float]
                      ) -> tuple[AxisLaw, AxisLaw]:
    """Two-row (pre = post) laws of the position hold at ``p_hold`` per axis, attitude ``angle_ref``
    (forward, right)."""
    ld = d.lateral
    assert ld is not None
    out = []
    g = ld.g
    for ax, a_ref in zip(AXES, angle_ref):
        law = ld.hold[ax]
        gains, ff = hold_rows(law, p_hold[ax], g)
        z2 = np.zeros(2)
        out.append(AxisLaw(np.stack([gains, gains]), np.array([ff, ff]), np.array([a_ref, a_ref]),
                           np.full(2, p_hold[ax]), z2, np.full(2, g), np.full(2, law.b)))
    return out[0], out[1]


def predict_lateral(law: AxisLaw, disc: CoupledDiscretisation, x: np.ndarray, row: int) -> np.ndarray:
    """Nominal closed loop of a coupled axis from state ``x`` (5,) at plan row ``row`` to ``tf``."""
    plan = law.plan
    if plan is None:
        return x
    g_off = disc.ad0[:, 4].copy()
    g_off[4] = 0.0                      # the affine term acts like a known acceleration
    for j in range(max(row, 1), law.n_steps + 1):
        b = float(law.b[j])
        u = float(law.ff[j] - law.gains[j] @ x)
        x = disc.ad(b) @ x + disc.bd(b) * u + g_off * float(plan.off[j - 1])
    return x
