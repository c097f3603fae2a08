"""Robust compensator (RC, eqs. 16-30) built from the channel's matrix-fraction description.

For a SISO channel the left MFD ``D^{-1}(s) N(s) = C (sI - A)^{-1} B`` is a ratio of coprime
polynomials (computed from ``(A, B, C)`` with common roots cancelled, ``D`` monic). The equivalent
input disturbance (17) and the RC (19)-(20) reduce to::

    delta_hat = N^{-1}(s) D(s) y - u,      v = -F(s) delta_hat,      F(s) = (f / (s + f))^d

with ``d = deg D - deg N`` the relative degree, so ``F D / N`` is proper and ``F`` strictly
proper. Eqs. (21)-(30) are one particular state-space realisation of exactly this map (the
``x(t0)`` terms of (22)-(30) set the initial filter state, here replaced by the warm start). We
realise ``v = G_vy(s) y + G_vu(s) u`` with

    G_vy = -f^d D(s) / ((s + f)^d N(s)),      G_vu = f^d / (s + f)^d = f^d N(s) / ((s + f)^d N(s))

over the common denominator ``(s + f)^d N(s)`` (order ``deg D = n``; the zeros of ``N`` are poles of
the filter, hence Assumption 2, minimum phase, is checked). This covers the paper's double
integrators (``N = b``, ``D = s^2``) and the PX4 rate-interface channels
(``N = 1/tau``, ``D = s^2 + s/tau``) alike; for both ``d = 2`` and the RC has two states.

Discretisation (pitfall 5)
--------------------------
The ``y`` path contains ``D/N`` (two differentiations for ``d = 2``, inside ``F``). Sampling it with a
zero-order hold misaligns ``y`` by half a period against ``u``, which leaves an error of about
``f^d dt / (2 b) * y'`` in ``delta_hat``: order one at the speeds of a landing. We discretise the
``y`` path with a first-order (triangle) hold (``y`` piecewise linear between samples; error
``O((w dt)^2)``) and the ``u`` path with a zero-order hold, which is exact because the plant's
input *is* piecewise constant::

    x[k] = phi x[k-1] + g_prev y[k-1] + g_next y[k] + g_u u[k-1],      v[k] = c x[k] + d_y y[k]

``u[k-1]`` must be the input the plant actually got over the last period: after saturation
(converted back to the channel's virtual input by the actuation) and delayed by the link latency
(:func:`delay_taps`; pitfall 9).

Warm start (pitfall 7): :func:`rc_warm_state` is the filter's steady state for a constant ``y``
and ``u`` (``delta_hat = 0`` for an integrating channel at ``u = 0``); the pipeline starts it at the
first tick of the hover so ``delta_hat`` has converged by ``t0``.

Only SISO channels are supported (``p = m = 1``, any ``n``); a coupled channel whose RC output is
one angle (e.g. horizontal position + roll, output roll) is SISO and works unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from companion.controller.models import LinearModel, hold_matrices, is_controllable
from companion.errors import ConfigError

__all__ = [
    "Mfd",
    "RobustCompensator",
    "mfd_siso",
    "design_rc",
    "rc_warm_state",
    "rc_step",
    "rc_output",
    "rc_frequency_response",
    "rc_continuous_response",
    "delay_taps",
]


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class Mfd:
    """SISO MFD ``y = N(s)/D(s) (u + delta)``: coefficients in descending powers of ``s``.

    Attributes
    ----------
    num : (deg N + 1,) ndarray
        ``N(s)``.
    den : (deg D + 1,) ndarray
        ``D(s)``, monic.
    relative_degree : int
        ``d = deg D - deg N``.
    """

    num: np.ndarray
    den: np.ndarray
    relative_degree: int


def _trim(p: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    p = np.asarray(p, dtype=float).ravel()
    scale = np.max(np.abs(p)) if p.size else 0.0
    if scale == 0.0:
        return np.zeros(1)
    nz = np.nonzero(np.abs(p) > tol * scale)[0]
    return p[nz[0]:]


def mfd_siso(model: LinearModel, *, cancel_tol: float = 1e-7) -> Mfd:
    """``N(s)``, ``D(s)`` of a SISO model, with numerically common roots cancelled.

    Raises
    ------
    ConfigError
        Not SISO, zero transfer function.
    """
    if model.p != 1 or model.m != 1:
        raise ConfigError(f"rc: only SISO channels are supported, got p={model.p}, m={model.m}")
    num, den = scipy.signal.ss2tf(model.a, model.b, model.c, np.zeros((1, 1)))
    num = _trim(num[0])
    den = np.asarray(den, dtype=float)
    if num.size == 1 and num[0] == 0.0:
        raise ConfigError("rc: the channel's transfer function is zero (no input reaches the output)")
    zeros = list(np.roots(num)) if num.size > 1 else []
    poles = list(np.roots(den))
    cancelled = False
    for z in list(zeros):
        dists = [abs(z - p) for p in poles]
        j = int(np.argmin(dists)) if dists else -1
        if j >= 0 and dists[j] <= cancel_tol * max(1.0, abs(z)):
            zeros.remove(z)
            poles.pop(j)
            cancelled = True
    if cancelled:
        lead = num[0]
        num = lead * np.real(np.poly(zeros)) if zeros else np.array([lead])
        den = np.real(np.poly(poles)) if poles else np.array([1.0])
    den0 = den[0]
    return Mfd(_ro(num / den0), _ro(den / den0), int(den.size - num.size))


@dataclass(frozen=True, slots=True, eq=False)
class RobustCompensator:
    """The RC of one SISO channel, continuous realisation and its discretisation.

    Attributes
    ----------
    mfd : Mfd
    f_rad_s : float
        Robust filter bandwidth ``f``.
    a : (r, r) ndarray
    b_y, b_u : (r,) ndarray
    c : (r,) ndarray
    d_y : float
        Continuous realisation ``x' = a x + b_y y + b_u u``, ``v = c x + d_y y``.
    dt_s : float
    phi : (r, r) ndarray
    g_prev, g_next, g_u : (r,) ndarray
        Discretisation (FOH on ``y``, ZOH on ``u``).
    """

    mfd: Mfd
    f_rad_s: float
    a: np.ndarray
    b_y: np.ndarray
    b_u: np.ndarray
    c: np.ndarray
    d_y: float
    dt_s: float
    phi: np.ndarray
    g_prev: np.ndarray
    g_next: np.ndarray
    g_u: np.ndarray

    @property
    def order(self) -> int:
        """Number of filter states."""
        return self.a.shape[0]


def design_rc(model: LinearModel, f_rad_s: float, dt_s: float, *, order: int | None = None) -> RobustCompensator:
    """Build the RC of a SISO channel.

    Parameters
    ----------
    model : LinearModel
        SISO channel model (9).
    f_rad_s : float
        ``f`` of (20), rad/s (> 0).
    dt_s : float
        Loop period, s.
    order : int, optional
        Order of the robust filter ``F = (f/(s+f))^order``; default (and minimum) the relative
        degree ``d`` as in (20). One more than ``d`` makes ``F D/N`` strictly proper, so white
        measurement noise on ``y`` is not passed at full gain ``f^d`` (used for the lateral channels,
        whose output is the measured velocity).

    Raises
    ------
    ConfigError
        ``f <= 0``, non-SISO, uncontrollable channel, non-minimum-phase ``N`` (Assumption 2).
    """
    f = float(f_rad_s)
    if not math.isfinite(f) or f <= 0.0:
        raise ConfigError(f"rc_f_rad_s: expected finite > 0, got {f_rad_s!r}")
    if not math.isfinite(dt_s) or dt_s <= 0.0:
        raise ConfigError(f"dt_s: expected finite > 0, got {dt_s!r}")
    if model.p != 1 or model.m != 1:
        raise ConfigError(f"rc: only SISO channels are supported, got p={model.p}, m={model.m}")
    if not is_controllable(model.a, model.b):
        raise ConfigError("rc: (A, B) is not controllable")
    mfd = mfd_siso(model)
    d = mfd.relative_degree
    if d < 1:
        raise ConfigError(f"rc: expected a strictly proper channel (relative degree >= 1), got {d}")
    o = d if order is None else int(order)
    if o < d:
        raise ConfigError(f"rc: filter order {o} is below the relative degree {d} (F D/N not proper)")
    if mfd.num.size > 1:
        z = np.roots(mfd.num)
        if np.any(z.real >= -1e-9):
            raise ConfigError(f"rc: channel is not minimum phase (zeros {z.tolist()}); Assumption 2 fails")
    lead = mfd.num[0]
    fpoly = np.real(np.poly([-f] * o))                  # (s + f)^o
    den = np.polymul(fpoly, mfd.num) / lead            # monic, degree n + o - d
    num_y = -(f ** o) * mfd.den / lead                 # degree n (biproper for o = d)
    num_u = (f ** o) * mfd.num / lead                  # degree n - d
    width = den.size
    nums = np.zeros((2, width))
    nums[0, width - num_y.size:] = num_y
    nums[1, width - num_u.size:] = num_u
    while nums.shape[1] > 1 and not np.any(nums[:, 0]):  # strictly proper in both paths (order > d):
        nums = nums[:, 1:]                                   # drop exact leading zeros (tf2ss warns)
    a_s, b_s, c_s, d_s = scipy.signal.tf2ss(nums, den)  # SIMO (1 input, outputs y-path, u-path) ...
    a_r, b_r, c_r, d_r = a_s.T, c_s.T, b_s.T, d_s.T      # ... its dual is the MISO filter (y, u) -> v
    if abs(d_r[0, 1]) > 1e-12 * max(1.0, abs(d_r[0, 0])):
        raise ConfigError("rc: internal error, u path must be strictly proper")
    eig = np.linalg.eigvals(a_r)
    if not np.all(eig.real < 0.0):
        raise ConfigError(f"rc: filter is not stable (eigenvalues {eig.tolist()})")
    hm = hold_matrices(a_r, b_r[:, :1], b_r[:, 1:], dt_s)
    return RobustCompensator(mfd, f, _ro(a_r), _ro(b_r[:, 0]), _ro(b_r[:, 1]), _ro(c_r[0]), float(d_r[0, 0]),
                             float(dt_s), hm.phi, _ro(hm.g_prev[:, 0]), _ro(hm.g_next[:, 0]), _ro(hm.g_zoh[:, 0]))


def rc_warm_state(rc: RobustCompensator, y: float, u: float = 0.0) -> np.ndarray:
    """Steady state of the filter for constant ``y`` and ``u`` (r,): ``-a^{-1}(b_y y + b_u u)``."""
    return -np.linalg.solve(rc.a, rc.b_y * float(y) + rc.b_u * float(u))


def rc_output(rc: RobustCompensator, x: np.ndarray, y: float) -> float:
    """``v = c x + d_y y``."""
    return float(rc.c @ x + rc.d_y * y)


def rc_step(rc: RobustCompensator, x: np.ndarray, u_prev: float, y_prev: float, y: float) -> tuple[np.ndarray, float]:
    """One period of the discrete RC.

    Parameters
    ----------
    rc : RobustCompensator
    x : (r,) ndarray
        Filter state at the previous tick.
    u_prev : float
        Input the plant got over the last period (applied, delayed), channel units.
    y_prev, y : float
        Output at the previous and the current tick.

    Returns
    -------
    x_new : (r,) ndarray
    v : float
        RC output at the current tick (``-F delta_hat``).
    """
    x_new = rc.phi @ x + rc.g_prev * y_prev + rc.g_next * y + rc.g_u * u_prev
    return x_new, rc_output(rc, x_new, y)


def rc_continuous_response(rc: RobustCompensator, w_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G_vy(jw) = -F D/N`` and ``G_vu(jw) = F`` (complex, (k,))."""
    s = 1j * np.asarray(w_rad_s, dtype=float)
    d = rc.order - (rc.mfd.num.size - 1)    # filter order (realisation order = order + deg N)
    fs = (rc.f_rad_s / (s + rc.f_rad_s)) ** d
    return -fs * np.polyval(rc.mfd.den, s) / np.polyval(rc.mfd.num, s), fs


def rc_frequency_response(rc: RobustCompensator, w_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frequency response of the *discrete* RC at ``z = exp(j w dt)`` from ``y`` and from ``u``.

    ``H_y(z) = c (zI - phi)^{-1} (g_prev + z g_next) + d_y``, ``H_u(z) = c (zI - phi)^{-1} g_u``.
    """
    w = np.asarray(w_rad_s, dtype=float)
    r = rc.order
    hy = np.empty(w.shape, dtype=complex)
    hu = np.empty(w.shape, dtype=complex)
    for i, wi in enumerate(w.ravel()):
        z = np.exp(1j * wi * rc.dt_s)
        m = z * np.eye(r) - rc.phi
        hy.flat[i] = rc.c @ np.linalg.solve(m, rc.g_prev + z * rc.g_next) + rc.d_y
        hu.flat[i] = rc.c @ np.linalg.solve(m, rc.g_u)
    return hy, hu


def delay_taps(latency_s: float, dt_s: float) -> tuple[int, float]:
    """Split a latency into whole periods and a fraction: ``latency = (ticks + frac) dt``.

    The input the plant got over the period ending at tick ``k`` is then
    ``(1 - frac) u[k - 1 - ticks] + frac u[k - 2 - ticks]`` (``u[j]`` = command sent at tick ``j``).

    Raises
    ------
    ConfigError
        Negative or non-finite latency.
    """
    if not math.isfinite(latency_s) or latency_s < 0.0:
        raise ConfigError(f"latency_s: expected finite >= 0, got {latency_s!r}")
    q = latency_s / dt_s
    ticks = int(math.floor(q + 1e-9))
    frac = q - ticks
    if frac < 1e-9:
        frac = 0.0
    return ticks, float(frac)

