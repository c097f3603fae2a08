"""Finite-horizon LQ tracking (eqs. 12-14), discrete-time at the loop rate, with the beta sign fixed.

Why discrete
------------
The companion applies ``u`` through a zero-order hold at the loop period ``dt`` (250 Hz), so the
plant it controls *is* the ZOH-sampled model ``x[k+1] = Ad x[k] + Bd u[k]``. Solving the tracking
problem for that sampled model is exact for what is flown (no Euler error in the Riccati
integration, no step-size choice), costs one recursion step per control step, and its long-horizon
limit is exactly ``scipy.linalg.solve_discrete_are`` (tested to 1e-8). The cost is the Riemann sum
of (12)::

    J = 1/2 e_N' S1 e_N + 1/2 sum_k (e_k' Q1 e_k + u_k' R u_k) dt,     e_k = C x_k - yhat_k

i.e. ``Qd = C' Q1 C dt``, ``Rd = R dt``, ``S = C' S1 C`` (the weights keep the paper's meaning).

Derivation and sign (pitfall 1)
-------------------------------
Let ``V_{k+1}(x) = 1/2 x' P x - beta' x + c`` (``P = P_{k+1}``, ``beta = beta_{k+1}``). Minimising
``1/2 (x - xh_k)' Qd (x - xh_k) + 1/2 u' Rd u + V_{k+1}(Ad x + Bd u)`` over ``u`` gives::

    M_k = Rd + Bd' P Bd,   K_k = M_k^{-1} Bd' P Ad,   u_k = -K_k x + M_k^{-1} Bd' beta_{k+1}
    P_k = Qd + Ad' P Ad - Ad' P Bd K_k,                P_N = S
    beta_k = (Ad - Bd K_k)' beta_{k+1} + Qd xh_k,       beta_N = + S xh_N

with ``xh = L yhat``, ``L = C'(CC')^{-1}`` (so ``Qd xh = C' Q1 dt yhat``). This is the discrete
twin of ``u0 = -R^{-1} B'(P x - beta)``, ``beta' = -(A - B R^{-1} B' P)' beta - Q xh``,
``beta(tf) = +S xh(tf)``: the paper's printed signs (``+Q xh``, ``-S xh``) make the loop track
``-yhat``. A test keeps the nominal loop following ``+yhat``.

Plan layout
-----------
:func:`sweep` runs the recursion once per landing (or re-plan) and stores per step the gain
``K_k`` and the feed-forward ``ff_k = M_k^{-1} Bd' beta_{k+1}`` so ``u0 = -K x + ff`` is O(1) at run
time. Arrays have ``N + 2`` rows: row 0 is the *pre* law used before ``t0``, rows ``1..N`` the
steps ``k = 0..N-1`` at ``t0 + k dt``, row ``N + 1`` the *post* law from ``tf`` on. Pre and post are
the stationary (infinite-horizon) law tracking the constant end values ``yhat(t0)`` / ``yhat(tf)``:
holding the finite-horizon gain of the last step indefinitely is not stabilising in general
(it is a one-step terminal-weight gain), and before ``t0`` the first step's feed-forward would
already anticipate the coming transition. :meth:`LqtPlan.index` is
``clamp(round((t - t0)/dt) + 1, 0, N + 1)``.

Speed: for the 2-state, 1-input, 1-output channels the recursion runs in plain Python floats
(about 1 us per step); other shapes use a numpy loop (same algorithm, used as the test oracle).
:func:`sweep_ltv` does the same for 2 states and 1 input; :func:`sweep_ltv_batch` regroups the
affine tracking recursion as a plain LQR step on ``(x, 1, u)`` (6 batched numpy calls per step
instead of about 30; the ``(P, beta)`` loop stays as its oracle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from companion.controller.models import DiscreteModel, uncontrollable_modes, unobservable_modes
from companion.errors import ConfigError, DimensionError

__all__ = ["LqtPlan", "StationaryLaw", "stationary_law", "sweep", "hold_plan", "predict_outputs", "sweep_ltv",
           "sweep_ltv_batch", "stationary_disturbance_law"]


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class StationaryLaw:
    """Infinite-horizon LQ tracking law for a constant reference.

    Attributes
    ----------
    p : (n, n) ndarray
        Stabilising DARE solution for ``(Ad, Bd, Qd, Rd)``.
    k : (p, n) ndarray
        ``(Rd + Bd' P Bd)^{-1} Bd' P Ad``.
    ff_per_y : (p, m) ndarray
        Feed-forward per unit constant reference: ``ff = ff_per_y @ y_ref`` with
        ``beta = (I - (Ad - Bd K)')^{-1} C' Q1 dt y_ref``.
    """

    p: np.ndarray
    k: np.ndarray
    ff_per_y: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class LqtPlan:
    """Per-step gains and feed-forward of one landing (see module docstring for the layout).

    Attributes
    ----------
    t0_s : float
        Start of the horizon, s (controller clock).
    dt_s : float
        Step, s.
    n_steps : int
        ``N`` (``tf = t0 + N dt``); 0 for a pure hold plan.
    gains : (N + 2, p, n) ndarray
    ff : (N + 2, p) ndarray
    y_ref : (N + 2, m) ndarray
        Reference at each row (pre: ``yhat(t0)``, steps, post: ``yhat(tf)``).
    p_start : (n, n) ndarray
        Riccati matrix ``P_0`` at ``t0``.
    beta_start : (n,) ndarray
        ``beta_0``.
    stationary : StationaryLaw
    """

    t0_s: float
    dt_s: float
    n_steps: int
    gains: np.ndarray
    ff: np.ndarray
    y_ref: np.ndarray
    p_start: np.ndarray
    beta_start: np.ndarray
    stationary: StationaryLaw

    @property
    def tf_s(self) -> float:
        """End of the horizon, s."""
        return self.t0_s + self.n_steps * self.dt_s

    def index(self, t_s: float) -> int:
        """Row of ``gains``/``ff`` in force at time ``t_s`` (clamped to ``[0, N + 1]``)."""
        i = int(round((t_s - self.t0_s) / self.dt_s)) + 1
        return 0 if i < 0 else (self.n_steps + 1 if i > self.n_steps + 1 else i)

    def control(self, t_s: float, x: np.ndarray) -> np.ndarray:
        """``u0 = -K x + ff`` at ``t_s`` for state ``x`` (n,)."""
        i = self.index(t_s)
        return -self.gains[i] @ np.asarray(x, dtype=float) + self.ff[i]


def _weights(dm: DiscreteModel, q1, s1, r) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q1 = np.atleast_2d(np.asarray(q1, dtype=float))
    s1 = np.atleast_2d(np.asarray(s1, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    m, p = dm.m, dm.p
    for nm, w, k in (("q1", q1, m), ("s1", s1, m), ("r", r, p)):
        if w.shape != (k, k):
            raise DimensionError(f"lqt.{nm}: expected shape {(k, k)} instead of {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ConfigError(f"lqt.{nm}: expected finite entries")
    if np.any(np.linalg.eigvalsh(0.5 * (r + r.T)) <= 0.0):
        raise ConfigError("lqt.r: expected a positive definite matrix")
    if np.any(np.linalg.eigvalsh(0.5 * (q1 + q1.T)) <= 0.0):
        raise ConfigError("lqt.q1: expected a positive definite matrix")
    if np.any(np.linalg.eigvalsh(0.5 * (s1 + s1.T)) < -1e-12 * max(1.0, float(np.abs(s1).max()))):
        raise ConfigError("lqt.s1: expected a positive semi-definite matrix")
    return q1, s1, r


def _check_pair(dm: DiscreteModel) -> None:
    bad = uncontrollable_modes(dm.ad, dm.bd)
    if bad:
        raise ConfigError(f"lqt: (A, B) is not controllable (modes {bad} of the discrete model)")
    bad = unobservable_modes(dm.ad, dm.c)
    if bad:
        raise ConfigError(f"lqt: (A, C) is not observable (modes {bad} of the discrete model)")
    if np.linalg.matrix_rank(dm.c) < dm.m:
        raise ConfigError("lqt: C must have full row rank (L = C'(CC')^-1)")


def stationary_law(dm: DiscreteModel, q1, r) -> StationaryLaw:
    """Stationary tracking law (DARE) for the discrete model and continuous-cost weights.

    Parameters
    ----------
    dm : DiscreteModel
    q1 : (m, m) array_like
        Output weight (positive definite), per second.
    r : (p, p) array_like
        Input weight (positive definite), per second.

    Raises
    ------
    ConfigError
        Uncontrollable / unobservable pair, non-definite weights.
    """
    _check_pair(dm)
    q1, _, r = _weights(dm, q1, np.zeros_like(np.atleast_2d(q1)), r)
    dt = dm.dt_s
    c = dm.c
    qd = c.T @ q1 @ c * dt
    rd = r * dt
    p = scipy.linalg.solve_discrete_are(dm.ad, dm.bd, qd, rd)
    p = 0.5 * (p + p.T)
    mm = rd + dm.bd.T @ p @ dm.bd
    k = np.linalg.solve(mm, dm.bd.T @ p @ dm.ad)
    phi = dm.ad - dm.bd @ k
    if np.max(np.abs(np.linalg.eigvals(phi))) >= 1.0:
        raise ConfigError("lqt: stationary closed loop is not stable (check the weights)")
    beta_per_y = np.linalg.solve(np.eye(dm.n) - phi.T, c.T @ q1 * dt)
    ff_per_y = np.linalg.solve(mm, dm.bd.T @ beta_per_y)
    return StationaryLaw(_ro(p), _ro(k), _ro(ff_per_y))


def _sweep_numpy(ad, bd, c, qd_c, rd, s, s1c, y_ref):
    """Generic recursion. Returns gains (N, p, n), ff (N, p), P_0, beta_0."""
    n_steps = y_ref.shape[0] - 1
    n, p = bd.shape
    gains = np.empty((n_steps, p, n))
    ff = np.empty((n_steps, p))
    pm = s.copy()
    beta = s1c @ y_ref[-1]
    for k in range(n_steps - 1, -1, -1):
        pb = pm @ bd
        mm = rd + bd.T @ pb
        kk = np.linalg.solve(mm, pb.T @ ad)
        ff[k] = np.linalg.solve(mm, bd.T @ beta)
        gains[k] = kk
        pm = qd_c @ c + ad.T @ pm @ ad - ad.T @ pb @ kk
        pm = 0.5 * (pm + pm.T)
        beta = (ad - bd @ kk).T @ beta + qd_c @ y_ref[k]
    return gains, ff, pm, beta


def _sweep_2x1(ad, bd, c, q, s, rd, y_ref):
    """Plain-float recursion for n = 2, p = 1, m = 1 (same algebra as :func:`_sweep_numpy`)."""
    a11, a12 = float(ad[0, 0]), float(ad[0, 1])
    a21, a22 = float(ad[1, 0]), float(ad[1, 1])
    b1, b2 = float(bd[0, 0]), float(bd[1, 0])
    c1, c2 = float(c[0, 0]), float(c[0, 1])
    qc1, qc2 = q * c1, q * c2          # C' Q1 dt
    q11, q12, q22 = qc1 * c1, qc1 * c2, qc2 * c2
    ys = y_ref.tolist()
    n_steps = len(ys) - 1
    p11, p12, p22 = s * c1 * c1, s * c1 * c2, s * c2 * c2
    yn = ys[n_steps]
    be1, be2 = s * c1 * yn, s * c2 * yn
    k1s = [0.0] * n_steps
    k2s = [0.0] * n_steps
    ffs = [0.0] * n_steps
    for k in range(n_steps - 1, -1, -1):
        g1 = p11 * b1 + p12 * b2
        g2 = p12 * b1 + p22 * b2
        inv_m = 1.0 / (rd + b1 * g1 + b2 * g2)
        h1 = g1 * a11 + g2 * a21
        h2 = g1 * a12 + g2 * a22
        k1 = h1 * inv_m
        k2 = h2 * inv_m
        bb = b1 * be1 + b2 * be2
        k1s[k] = k1
        k2s[k] = k2
        ffs[k] = bb * inv_m
        pa11 = p11 * a11 + p12 * a21
        pa12 = p11 * a12 + p12 * a22
        pa21 = p12 * a11 + p22 * a21
        pa22 = p12 * a12 + p22 * a22
        p11 = a11 * pa11 + a21 * pa21 - h1 * k1 + q11
        p12 = a11 * pa12 + a21 * pa22 - h1 * k2 + q12
        p22 = a12 * pa12 + a22 * pa22 - h2 * k2 + q22
        yk = ys[k]
        be1, be2 = a11 * be1 + a21 * be2 - k1 * bb + qc1 * yk, a12 * be1 + a22 * be2 - k2 * bb + qc2 * yk
    gains = np.empty((n_steps, 1, 2))
    gains[:, 0, 0] = k1s
    gains[:, 0, 1] = k2s
    ff = np.array(ffs).reshape(n_steps, 1)
    return gains, ff, np.array([[p11, p12], [p12, p22]]), np.array([be1, be2])


def sweep(dm: DiscreteModel, q1, s1, r, y_ref: np.ndarray, t0_s: float, *,
          stationary: StationaryLaw | None = None, force_numpy: bool = False) -> LqtPlan:
    """Backward sweep of the discrete LQT over a sampled reference.

    Parameters
    ----------
    dm : DiscreteModel
        ZOH model at the loop period.
    q1, s1 : (m, m) array_like
        Output and terminal weights of (12).
    r : (p, p) array_like
        Input weight of (12).
    y_ref : (N + 1, m) or (N + 1,) array_like
        ``yhat(t0 + k dt)`` for ``k = 0..N``.
    t0_s : float
        Time of ``y_ref[0]``, s.
    stationary : StationaryLaw, optional
        Precomputed :func:`stationary_law` for these weights (saves a DARE solve per re-plan).
    force_numpy : bool
        Use the generic numpy recursion even for 2-state SISO channels (test oracle).

    Returns
    -------
    LqtPlan

    Raises
    ------
    DimensionError
        Wrong weight or reference shapes.
    ConfigError
        Non-definite weights, uncontrollable / unobservable pair, non-finite reference.
    """
    q1, s1, r = _weights(dm, q1, s1, r)
    y_ref = np.asarray(y_ref, dtype=float)
    if y_ref.ndim == 1:
        y_ref = y_ref.reshape(-1, 1)
    if y_ref.ndim != 2 or y_ref.shape[1] != dm.m or y_ref.shape[0] < 2:
        raise DimensionError(f"lqt.y_ref: expected shape (N + 1 >= 2, {dm.m}) instead of {y_ref.shape}")
    if not np.all(np.isfinite(y_ref)):
        raise ConfigError("lqt.y_ref: expected finite values")
    if not math.isfinite(t0_s):
        raise ConfigError(f"lqt.t0_s: expected finite, got {t0_s!r}")
    if stationary is None:
        stationary = stationary_law(dm, q1, r)
    dt = dm.dt_s
    c = dm.c
    if dm.n == 2 and dm.p == 1 and dm.m == 1 and not force_numpy:
        gains, ff, p0, beta0 = _sweep_2x1(dm.ad, dm.bd, c, float(q1[0, 0]) * dt, float(s1[0, 0]),
                                          float(r[0, 0]) * dt, y_ref[:, 0])
    else:
        gains, ff, p0, beta0 = _sweep_numpy(dm.ad, dm.bd, c, c.T @ q1 * dt, r * dt, c.T @ s1 @ c, c.T @ s1, y_ref)
    n_steps = y_ref.shape[0] - 1
    k_inf = stationary.k[None]
    all_gains = np.concatenate([k_inf, gains, k_inf], axis=0)
    all_ff = np.concatenate([(stationary.ff_per_y @ y_ref[0])[None], ff, (stationary.ff_per_y @ y_ref[-1])[None]],
                            axis=0)
    all_y = np.concatenate([y_ref[:1], y_ref[:-1], y_ref[-1:]], axis=0)
    return LqtPlan(float(t0_s), dt, n_steps, _ro(all_gains), _ro(all_ff), _ro(all_y), _ro(p0), _ro(beta0),
                   stationary)


def hold_plan(dm: DiscreteModel, q1, r, y_hold, t0_s: float = 0.0, *,
              stationary: StationaryLaw | None = None) -> LqtPlan:
    """A plan with no transition: the stationary law tracking the constant ``y_hold`` (m,).

    ``n_steps = 0``: both rows (pre and post) are the same law.
    """
    if stationary is None:
        stationary = stationary_law(dm, q1, r)
    y = np.atleast_1d(np.asarray(y_hold, dtype=float)).reshape(1, -1)
    if y.shape[1] != dm.m:
        raise DimensionError(f"lqt.y_hold: expected {dm.m} values instead of {y.shape[1]}")
    if not np.all(np.isfinite(y)):
        raise ConfigError("lqt.y_hold: expected finite values")
    ff = stationary.ff_per_y @ y[0]
    return LqtPlan(float(t0_s), dm.dt_s, 0, _ro(np.stack([stationary.k, stationary.k])), _ro(np.stack([ff, ff])),
                   _ro(np.concatenate([y, y])), _ro(stationary.p), _ro(np.zeros(dm.n)), stationary)


def predict_outputs(plan: LqtPlan, dm: DiscreteModel, x0: np.ndarray, t_s: float) -> np.ndarray:
    """Nominal closed-loop prediction ``x[k+1] = Ad x + Bd u0`` from ``x0`` at ``t_s`` to ``tf``.

    Before ``t0`` the state is assumed held at ``x0`` until ``t0``.

    Returns
    -------
    (m,) ndarray
        Predicted output at ``tf`` (at ``t_s`` itself if ``t_s >= tf``).
    """
    x = np.asarray(x0, dtype=float).copy()
    i = max(plan.index(t_s), 1)  # before t0: assume the hold keeps x until t0
    while i <= plan.n_steps:
        x = dm.ad @ x + dm.bd @ (-plan.gains[i] @ x + plan.ff[i])
        i += 1
    return dm.c @ x


# --------------------------------------------------------------------------- time-varying models
def _sweep_ltv_2x1(ad_seq: np.ndarray, bd_seq: np.ndarray, q_seq: np.ndarray, r0: float, s: np.ndarray,
                   x_ref: np.ndarray, u_ref: np.ndarray, c_seq: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-float recursion of :func:`sweep_ltv` for ``n = 2``, ``p = 1`` (same algebra as its numpy loop).

    ``P`` is carried as ``p11, p12, p22`` (the weights are symmetric; an asymmetric ``S`` or ``Q_k``
    would enter ``P`` through its symmetric part, ``S xr_N`` and ``Q_k xr_k`` through the full matrix).
    """
    n_steps = ad_seq.shape[0]
    a_rows = ad_seq.reshape(n_steps, 4).tolist()
    b_rows = bd_seq.reshape(n_steps, 2).tolist()
    q_rows = q_seq.reshape(n_steps, 4).tolist()
    x_rows = x_ref.tolist()
    u_vals = u_ref[:, 0].tolist()
    c_rows = c_seq.tolist()
    (s11, s12), (s21, s22) = s.tolist()
    p11, p12, p22 = s11, 0.5 * (s12 + s21), s22
    xn1, xn2 = x_rows[n_steps]
    be1, be2 = s11 * xn1 + s12 * xn2, s21 * xn1 + s22 * xn2
    k1s = [0.0] * n_steps
    k2s = [0.0] * n_steps
    ffs = [0.0] * n_steps
    for k in range(n_steps - 1, -1, -1):
        a11, a12, a21, a22 = a_rows[k]
        b1, b2 = b_rows[k]
        c1, c2 = c_rows[k]
        g1 = p11 * b1 + p12 * b2                    # P b
        g2 = p12 * b1 + p22 * b2
        inv_m = 1.0 / (r0 + b1 * g1 + b2 * g2)
        k1 = (g1 * a11 + g2 * a21) * inv_m          # K = (P b)' A / M
        k2 = (g1 * a12 + g2 * a22) * inv_m
        w1 = be1 - p11 * c1 - p12 * c2              # beta - P c
        w2 = be2 - p12 * c1 - p22 * c2
        fk = (r0 * u_vals[k] + b1 * w1 + b2 * w2) * inv_m
        k1s[k] = k1
        k2s[k] = k2
        ffs[k] = fk
        v1 = w1 - g1 * fk                           # beta - P (b f + c)
        v2 = w2 - g2 * fk
        q11, q12, q21, q22 = q_rows[k]
        x1, x2 = x_rows[k]
        be1 = q11 * x1 + q12 * x2 + a11 * v1 + a21 * v2
        be2 = q21 * x1 + q22 * x2 + a12 * v1 + a22 * v2
        w11 = p11 * a11 + p12 * a21 - g1 * k1       # P A - (P b) K
        w12 = p11 * a12 + p12 * a22 - g1 * k2
        w21 = p12 * a11 + p22 * a21 - g2 * k1
        w22 = p12 * a12 + p22 * a22 - g2 * k2
        p11 = q11 + a11 * w11 + a21 * w21
        p12 = 0.5 * (q12 + q21 + a11 * w12 + a21 * w22 + a12 * w11 + a22 * w21)
        p22 = q22 + a12 * w12 + a22 * w22
    gains = np.empty((n_steps, 1, 2))
    gains[:, 0, 0] = k1s
    gains[:, 0, 1] = k2s
    return gains, np.array(ffs).reshape(n_steps, 1), np.array([[p11, p12], [p12, p22]])


def sweep_ltv(ad_seq: np.ndarray, bd_seq: np.ndarray, q_seq: np.ndarray, r: np.ndarray, s: np.ndarray,
              x_ref: np.ndarray, u_ref: np.ndarray, c_seq: np.ndarray | None = None, *,
              force_numpy: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite-horizon LQ tracking for a time-varying affine model with a state *and* input reference.

    Minimises ``1/2 (x_N - xr_N)' S (x_N - xr_N) + 1/2 sum_k [(x_k - xr_k)' Q_k (x_k - xr_k)
    + (u_k - ur_k)' R (u_k - ur_k)]`` for ``x_{k+1} = A_k x_k + B_k u_k + c_k``. With
    ``V_{k+1}(x) = 1/2 x' P x - beta' x``::

        M = R + B' P B,   K = M^{-1} B' P A,   u_k = -K x + M^{-1} (R ur_k + B' (beta - P c_k))
        P_k = Q_k + A' P (A - B K),   beta_k = Q_k xr_k + A' (beta - P (B f_k + c_k)),   f_k = u_k + K x
        P_N = S,  beta_N = S xr_N

    (the same algebra as :func:`sweep` with ``ur = 0``, ``c = 0``; for a reference that satisfies the
    model, ``u_k = ur_k - K_k (x_k - xr_k)`` exactly). The weights here are *discrete* (already
    multiplied by the period where they are densities).

    Parameters
    ----------
    ad_seq : (N, n, n) ndarray
    bd_seq : (N, n, p) ndarray
    q_seq : (N, n, n) ndarray
    r : (p, p) ndarray
    s : (n, n) ndarray
    x_ref : (N + 1, n) ndarray
    u_ref : (N, p) ndarray
    c_seq : (N, n) ndarray, optional
        Affine term (zeros if None).
    force_numpy : bool
        Use the numpy loop even for ``n = 2``, ``p = 1`` (which otherwise runs in plain Python floats,
        about 1 us per step; the numpy loop is the test oracle).

    Returns
    -------
    gains : (N, p, n) ndarray
    ff : (N, p) ndarray
        ``u_k = ff_k - gains_k @ x_k``.
    p0 : (n, n) ndarray
        ``P_0``.

    Raises
    ------
    DimensionError
        Inconsistent shapes.
    """
    ad_seq = np.asarray(ad_seq, dtype=float)
    bd_seq = np.asarray(bd_seq, dtype=float)
    n_steps, n, _ = ad_seq.shape
    p_in = bd_seq.shape[2]
    q_seq = np.asarray(q_seq, dtype=float)
    r = np.atleast_2d(np.asarray(r, dtype=float))
    s = np.asarray(s, dtype=float)
    x_ref = np.asarray(x_ref, dtype=float)
    u_ref = np.asarray(u_ref, dtype=float).reshape(n_steps, p_in)
    c_seq = np.zeros((n_steps, n)) if c_seq is None else np.asarray(c_seq, dtype=float)
    for nm, arr, shp in (("bd_seq", bd_seq, (n_steps, n, p_in)), ("q_seq", q_seq, (n_steps, n, n)),
                         ("r", r, (p_in, p_in)), ("s", s, (n, n)), ("x_ref", x_ref, (n_steps + 1, n)),
                         ("c_seq", c_seq, (n_steps, n))):
        if arr.shape != shp:
            raise DimensionError(f"lqt.{nm}: expected shape {shp} instead of {arr.shape}")
    if n == 2 and p_in == 1 and not force_numpy:
        return _sweep_ltv_2x1(ad_seq, bd_seq, q_seq, float(r[0, 0]), s, x_ref, u_ref, c_seq)
    gains = np.empty((n_steps, p_in, n))
    ff = np.empty((n_steps, p_in))
    pm = s.copy()
    beta = s @ x_ref[-1]
    if p_in == 1:   # scalar M: no solves (same algebra)
        r0 = float(r[0, 0])
        bv = bd_seq[:, :, 0]
        ur = u_ref[:, 0]
        qx = np.einsum("kij,kj->ki", q_seq, x_ref[:-1])
        for k in range(n_steps - 1, -1, -1):
            a = ad_seq[k]
            b = bv[k]
            c = c_seq[k]
            pb = pm @ b
            inv_m = 1.0 / (r0 + b @ pb)
            kk = (pb @ a) * inv_m
            fk = (r0 * ur[k] + b @ (beta - pm @ c)) * inv_m
            gains[k, 0] = kk
            ff[k, 0] = fk
            beta = qx[k] + (beta - pm @ (b * fk + c)) @ a
            pm = q_seq[k] + a.T @ (pm @ a - np.outer(pb, kk))
            pm = 0.5 * (pm + pm.T)
        return gains, ff, pm
    for k in range(n_steps - 1, -1, -1):
        a = ad_seq[k]
        b = bd_seq[k]
        pb = pm @ b
        mm = r + b.T @ pb
        kk = np.linalg.solve(mm, pb.T @ a)
        fk = np.linalg.solve(mm, r @ u_ref[k] + b.T @ (beta - pm @ c_seq[k]))
        gains[k] = kk
        ff[k] = fk
        beta = q_seq[k] @ x_ref[k] + a.T @ (beta - pm @ (b @ fk + c_seq[k]))
        pm = q_seq[k] + a.T @ (pm @ a - pb @ kk)
        pm = 0.5 * (pm + pm.T)
    return gains, ff, pm


def _sweep_ltv_batch_reference(ad_seq: np.ndarray, bd_seq: np.ndarray, q_seq: np.ndarray, r: np.ndarray,
                               s: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray, c_seq: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Batched ``(P, beta)`` loop of :func:`sweep_ltv` (about 30 numpy calls per step; the test oracle)."""
    nb, n_steps, n, _ = ad_seq.shape
    gains = np.empty((nb, n_steps, n))
    ff = np.empty((nb, n_steps))
    pm = s.copy()
    xr = x_ref[:, :, :, None]                                          # (B, N+1, n, 1)
    beta = pm @ xr[:, -1]                                              # (B, n, 1)
    qx = q_seq @ xr[:, :-1]                                            # (B, N, n, 1)
    bcol = bd_seq[:, :, :, None]                                       # (B, N, n, 1)
    brow = bd_seq[:, :, None, :]                                       # (B, N, 1, n)
    ccol = c_seq[:, :, :, None]
    ad_t = np.swapaxes(ad_seq, 2, 3)
    rr = r[:, None, None]
    ur = u_ref[:, :, None, None]
    for k in range(n_steps - 1, -1, -1):
        a = ad_seq[:, k]
        at = ad_t[:, k]
        bc = bcol[:, k]
        br = brow[:, k]
        pb = pm @ bc                                                   # (B, n, 1)
        inv_m = 1.0 / (rr + br @ pb)                                   # (B, 1, 1)
        kk = (np.swapaxes(pb, 1, 2) @ a) * inv_m                       # (B, 1, n)
        fk = (rr * ur[:, k] + br @ (beta - pm @ ccol[:, k])) * inv_m  # (B, 1, 1)
        gains[:, k] = kk[:, 0]
        ff[:, k] = fk[:, 0, 0]
        beta = qx[:, k] + at @ (beta - pm @ (bc * fk + ccol[:, k]))
        pm = q_seq[:, k] + at @ (pm @ a - pb @ kk)
        pm = 0.5 * (pm + np.swapaxes(pm, 1, 2))
    return gains, ff


def _sweep_ltv_batch_augmented(ad_seq: np.ndarray, bd_seq: np.ndarray, q_seq: np.ndarray, r: np.ndarray,
                               s: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray, c_seq: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sweep_ltv_batch` on the augmented vector ``w = (x, 1, u)`` (6 numpy calls per step).

    With the constant state the affine model is linear and the tracking cost a quadratic form, so
    (up to constants, which do not change the law) ``V_k(x) = 1/2 z' P_k z`` with ``z = (x, 1)`` and
    ``P_k = [[P_k, -beta_k], [-beta_k', .]]``, and each step is an LQR step with a cross term::

        H = F_k' P_{k+1} F_k + W_k,   F_k = [[A_k, c_k, B_k], [0, 1, 0], [0, 0, 0]],
        W_k = [[Q_k, -Q_k xr_k, 0], [-xr_k' Q_k, 0, -R ur_k], [0, -R ur_k, R]],
        H[u] / H[u, u] = (K_k, -ff_k, 1),   P_k = H - H[:, u] (K_k, -ff_k, 1)   (Schur complement)

    which is the algebra of :func:`sweep_ltv` regrouped (``H[u, u] = M``). ``P`` is kept at size
    ``n + 2``: its last row and column (about 0, not used) only meet the zero last row of ``F``.
    """
    nb, n_steps, n, _ = ad_seq.shape
    one, iu, m = n, n + 1, n + 2
    f = np.zeros((n_steps, nb, m, m))                                  # step-major: f[k] is contiguous
    f[:, :, :n, :n] = ad_seq.swapaxes(0, 1)
    f[:, :, :n, one] = c_seq.swapaxes(0, 1)
    f[:, :, :n, iu] = bd_seq.swapaxes(0, 1)
    f[:, :, one, one] = 1.0
    ft = np.ascontiguousarray(f.swapaxes(2, 3))
    qx = np.einsum("bkij,bkj->kbi", q_seq, x_ref[:, :-1])             # (N, B, n)
    w = np.zeros((n_steps, nb, m, m))
    w[:, :, :n, :n] = q_seq.swapaxes(0, 1)
    w[:, :, :n, one] = w[:, :, one, :n] = -qx
    w[:, :, one, iu] = w[:, :, iu, one] = -(r[:, None] * u_ref).T
    w[:, :, iu, iu] = r
    pm = np.zeros((nb, m, m))
    pm[:, :n, :n] = s
    pm[:, :n, one] = pm[:, one, :n] = -np.einsum("bij,bj->bi", s, x_ref[:, -1])
    rows = np.empty((n_steps, nb, 1, m))                               # (K, -ff, 1) per step
    t = np.empty((nb, m, m))
    h = np.empty((nb, m, m))
    h_u, h_col, h_uu = h[:, iu:], h[:, :, iu:], h[:, iu:, iu:]
    for fk, ftk, wk, row in zip(f[::-1], ft[::-1], w[::-1], rows[::-1]):
        np.matmul(pm, fk, out=t)
        np.matmul(ftk, t, out=h)
        np.add(h, wk, out=h)
        np.divide(h_u, h_uu, out=row)
        np.multiply(h_col, row, out=t)
        np.subtract(h, t, out=pm)
    return np.ascontiguousarray(rows[:, :, 0, :n].swapaxes(0, 1)), np.ascontiguousarray(-rows[:, :, 0, one].T)


def sweep_ltv_batch(ad_seq: np.ndarray, bd_seq: np.ndarray, q_seq: np.ndarray, r: np.ndarray, s: np.ndarray,
                    x_ref: np.ndarray, u_ref: np.ndarray, c_seq: np.ndarray, *,
                    force_reference: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sweep_ltv` for ``B`` independent single-input problems at once (same algebra, batched).

    Shapes: ``ad_seq (B, N, n, n)``, ``bd_seq (B, N, n)``, ``q_seq (B, N, n, n)``, ``r (B,)``,
    ``s (B, n, n)``, ``x_ref (B, N + 1, n)``, ``u_ref (B, N)``, ``c_seq (B, N, n)``. The weights are
    symmetric. The recursion runs on the augmented vector ``(x, 1, u)``
    (:func:`_sweep_ltv_batch_augmented`, a few batched products per step); ``force_reference``
    runs the ``(P, beta)`` loop of :func:`sweep_ltv` instead (the test oracle, about 4x slower).

    Returns
    -------
    gains : (B, N, n) ndarray
    ff : (B, N) ndarray
        ``u_k = ff_k - gains_k @ x_k`` per problem.

    Raises
    ------
    DimensionError
        Inconsistent shapes.
    """
    ad_seq = np.asarray(ad_seq, dtype=float)
    nb, n_steps, n, _ = ad_seq.shape
    bd_seq = np.asarray(bd_seq, dtype=float)
    q_seq = np.asarray(q_seq, dtype=float)
    r = np.asarray(r, dtype=float).reshape(nb)
    s = np.asarray(s, dtype=float)
    x_ref = np.asarray(x_ref, dtype=float)
    u_ref = np.asarray(u_ref, dtype=float)
    c_seq = np.asarray(c_seq, dtype=float)
    for nm, arr, shp in (("bd_seq", bd_seq, (nb, n_steps, n)), ("q_seq", q_seq, (nb, n_steps, n, n)),
                         ("s", s, (nb, n, n)), ("x_ref", x_ref, (nb, n_steps + 1, n)), ("u_ref", u_ref, (nb, n_steps)),
                         ("c_seq", c_seq, (nb, n_steps, n))):
        if arr.shape != shp:
            raise DimensionError(f"lqt.{nm}: expected shape {shp} instead of {arr.shape}")
    run = _sweep_ltv_batch_reference if force_reference else _sweep_ltv_batch_augmented
    return run(ad_seq, bd_seq, q_seq, r, s, x_ref, u_ref, c_seq)


def stationary_disturbance_law(ad: np.ndarray, bd: np.ndarray, e: np.ndarray, qd: np.ndarray, rd: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Infinite-horizon LQR ``u = -K x - K_d d`` for ``x+ = A x + B u + E d`` with a constant known ``d``.

    ``K`` from the DARE of ``(A, B, Qd, Rd)``; the disturbance feed-forward is the stationary limit
    of the augmented sweep (``d`` an uncontrollable constant state):
    ``K_d = M^{-1} B' (I - (A - B K)')^{-1} P E``.

    Parameters
    ----------
    ad, bd, qd, rd : ndarray
        Discrete model and (discrete) weights.
    e : (n, q) ndarray
        How the disturbance enters one step.

    Returns
    -------
    k : (p, n) ndarray
    k_d : (p, q) ndarray
    p : (n, n) ndarray

    Raises
    ------
    ConfigError
        No stabilising solution.
    """
    ad = np.asarray(ad, dtype=float)
    bd = np.asarray(bd, dtype=float)
    e = np.asarray(e, dtype=float).reshape(ad.shape[0], -1)
    try:
        p = scipy.linalg.solve_discrete_are(ad, bd, qd, rd)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"lqt: no stabilising stationary law: {exc}") from exc
    p = 0.5 * (p + p.T)
    mm = rd + bd.T @ p @ bd
    k = np.linalg.solve(mm, bd.T @ p @ ad)
    phi = ad - bd @ k
    if np.max(np.abs(np.linalg.eigvals(phi))) >= 1.0:
        raise ConfigError("lqt: stationary closed loop is not stable (check the weights)")
    k_d = np.linalg.solve(mm, bd.T @ np.linalg.solve(np.eye(ad.shape[0]) - phi.T, p @ e))
    return k, k_d, p
