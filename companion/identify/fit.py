"""Fits of ``companion identify``: pure functions of recorded arrays, no I/O, no clock.

Response models (input ``u``, piecewise constant between the times it was sent, as the companion
streams setpoints; output ``y`` sampled at other times)::

    y(t) = G * (s * u)(t - D) + offset + sum_j b_j r_j(t)

with ``s`` the unit-step response of

* ``"first_order"``: ``1 - exp(-t / tau)``,
* ``"second_order"``: ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` (under-damped, ``zeta < 1``),

``D`` a dead time and ``r_j`` optional extra regressors (e.g. the vertical velocity for drag). The
response to the piecewise-constant input is simulated exactly (zero-order-hold discretisation) on
a 0.25 ms grid and the dead time applied by interpolation, so the cost is smooth in ``D``. ``G``, ``offset`` and
``b_j`` enter linearly and are solved by least squares for each ``(tau, D)`` (variable projection);
``(tau, D)`` (or ``(wn, zeta, D)``) by :func:`scipy.optimize.least_squares` from the best point of
a coarse grid. Uncertainties are one standard deviation from the Jacobian at the optimum with the
residual variance: they assume white residuals and are optimistic when the model is wrong (the
fit quality ``r2`` and ``nrmse`` say how wrong).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter, lfilter_zi

__all__ = ["ResponseFit", "fit_response", "model_response", "white_noise_std",
           "RoundTrip", "round_trip", "stamp_offset_s", "FIRST_ORDER", "SECOND_ORDER"]

FIRST_ORDER = "first_order"
SECOND_ORDER = "second_order"


@dataclass(frozen=True, slots=True)
class ResponseFit:
    """One fitted response model and its quality.

    Attributes
    ----------
    model : str
        ``"first_order"`` or ``"second_order"``.
    gain : float
        ``G``, output unit per input unit.
    delay_s : float
        Dead time ``D``, s.
    tau_s : float
        First order: the time constant. Second order: the equivalent first-order lag
        ``2 zeta / wn`` (the same mean delay of the step response), s.
    wn_rad_s, zeta : float
        Second order only (NaN for first order).
    offset : float
        Constant output offset (0 when not fitted).
    extra : tuple of float
        Coefficients ``b_j`` of the extra regressors.
    std : dict
        One-sigma uncertainty per parameter name (``gain``, ``delay_s``, ``tau_s``, ...).
    rmse : float
        Root-mean-square residual, output unit.
    r2 : float
        Fraction of the output variance the model explains.
    n : int
        Number of output samples used.
    """

    model: str
    gain: float
    delay_s: float
    tau_s: float
    wn_rad_s: float = math.nan
    zeta: float = math.nan
    offset: float = 0.0
    extra: tuple[float, ...] = ()
    std: dict[str, float] = field(default_factory=dict)
    rmse: float = math.nan
    r2: float = math.nan
    n: int = 0

    def rel_std(self, name: str) -> float:
        """Uncertainty of ``name`` relative to its value (inf for a zero value)."""
        v = abs(getattr(self, name))
        s = self.std.get(name, math.nan)
        return s / v if v > 0 else math.inf

    def as_dict(self) -> dict[str, object]:
        return {"model": self.model, "gain": self.gain, "delay_s": self.delay_s, "tau_s": self.tau_s,
                "wn_rad_s": self.wn_rad_s, "zeta": self.zeta, "offset": self.offset,
                "extra": list(self.extra), "std": dict(self.std), "rmse": self.rmse, "r2": self.r2,
                "n": self.n}


#: grid step of the response simulation, s: an input change is seen up to this late (mean half)
GRID_S = 0.00025


def _discrete(model: str, shape: tuple[float, ...], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit-gain ``model`` discretised exactly for a held input (zero-order hold) at ``dt``."""
    if model == FIRST_ORDER:
        (tau,) = shape
        a = math.exp(-dt / tau)
        return np.array([0.0, 1.0 - a]), np.array([1.0, -a])
    if model == SECOND_ORDER:
        wn, zeta = shape
        num, den, _ = cont2discrete(([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), dt, method="zoh")
        return np.atleast_1d(np.squeeze(num)), np.asarray(den, float)
    raise ValueError(f"model: expected {FIRST_ORDER!r} or {SECOND_ORDER!r}, got {model!r}")


def _step_basis(t_u: np.ndarray, u: np.ndarray, t_y: np.ndarray, model: str, shape: tuple[float, ...],
                delay_s: float) -> np.ndarray:
    """Unit-gain response at ``t_y`` to ``u`` (value ``u[k]`` from ``t_u[k]`` on, ``u[0]`` before
    ``t_u[0]`` and in steady state there), delayed by ``delay_s``: simulated on a fine grid
    (:data:`GRID_S`) from 1 s before the first input or output time, the delay applied by
    interpolation (smooth in ``delay_s``)."""
    # a grid that does not move with the delay (else the delay would cancel out); delays <= 1 s
    t0 = min(float(t_u[0]), float(t_y[0])) - 1.0
    grid = np.arange(t0, float(t_y[-1]) + 2 * GRID_S, GRID_S)
    idx = np.searchsorted(t_u, grid, side="right") - 1
    ug = u[np.clip(idx, 0, None)]
    b, a = _discrete(model, shape, GRID_S)
    x, _ = lfilter(b, a, ug, zi=lfilter_zi(b, a) * ug[0])
    return np.interp(t_y - delay_s, grid, x)


def model_response(t_u: np.ndarray, u: np.ndarray, t_y: np.ndarray, fit: ResponseFit,
                   regressors: np.ndarray | None = None) -> np.ndarray:
    """The fitted model's output at ``t_y`` (for plots and residuals)."""
    shape = (fit.tau_s,) if fit.model == FIRST_ORDER else (fit.wn_rad_s, fit.zeta)
    y = fit.gain * _step_basis(np.asarray(t_u, float), np.asarray(u, float), np.asarray(t_y, float),
                               fit.model, shape, fit.delay_s) + fit.offset
    if regressors is not None and fit.extra:
        y = y + np.asarray(regressors, float).reshape(len(t_y), -1) @ np.asarray(fit.extra)
    return y


def fit_response(t_u: np.ndarray, u: np.ndarray, t_y: np.ndarray, y: np.ndarray, *,
                 model: str = FIRST_ORDER, fit_offset: bool = True,
                 regressors: np.ndarray | None = None, delay_s: float | None = None,
                 delay_bounds_s: tuple[float, float] = (0.0, 0.15),
                 tau_bounds_s: tuple[float, float] = (0.003, 1.0),
                 gain: float | None = None) -> ResponseFit:
    """Least-squares fit of ``y(t_y)`` as the response of ``model`` to ``u(t_u)``.

    Parameters
    ----------
    t_u, u : (n,) array_like
        Input times (s, increasing) and values (held until the next time).
    t_y, y : (m,) array_like
        Output sample times (s, same clock as ``t_u``) and values.
    model : str
        ``"first_order"`` or ``"second_order"``.
    fit_offset : bool
        Fit a constant output offset (else it is 0: the output is proportional to the input).
    regressors : (m, k) array_like, optional
        Extra signals at ``t_y`` entering linearly.
    delay_s : float, optional
        Fix the dead time instead of fitting it.
    delay_bounds_s, tau_bounds_s : (float, float)
        Search ranges, s (for the second order ``tau`` is ``2 zeta / wn``).
    gain : float, optional
        Fix ``G`` (a rate loop with an integrator tracks with unit gain) instead of fitting it.

    Raises
    ------
    ValueError
        Fewer than 10 output samples, mismatched lengths, a constant input.
    """
    t_u, u = np.asarray(t_u, float), np.asarray(u, float)
    t_y, y = np.asarray(t_y, float), np.asarray(y, float)
    if t_u.shape != u.shape or t_y.shape != y.shape:
        raise ValueError(f"fit_response: input {t_u.shape}/{u.shape} or output {t_y.shape}/{y.shape} "
                         "lengths differ")
    ok = np.isfinite(y) & np.isfinite(t_y)
    reg = None if regressors is None else np.asarray(regressors, float).reshape(len(t_y), -1)
    if reg is not None:
        ok &= np.all(np.isfinite(reg), axis=1)
        reg = reg[ok]
    t_y, y = t_y[ok], y[ok]
    if y.size < 10:
        raise ValueError(f"fit_response: expected at least 10 output samples instead of {y.size}")
    if not np.ptp(u) > 0:
        raise ValueError("fit_response: the input is constant (no excitation)")
    n_lin = int(gain is None) + int(fit_offset) + (0 if reg is None else reg.shape[1])

    def design(shape: tuple[float, ...], d: float) -> tuple[np.ndarray, np.ndarray]:
        """(design matrix of the linear parameters, the output less the fixed-gain response)"""
        basis = _step_basis(t_u, u, t_y, model, shape, d)
        cols = [basis] if gain is None else []
        if fit_offset:
            cols.append(np.ones_like(y))
        if reg is not None:
            cols.extend(reg.T)
        a = np.column_stack(cols) if cols else np.zeros((y.size, 0))
        return a, (y if gain is None else y - gain * basis)

    def linear(shape: tuple[float, ...], d: float) -> tuple[np.ndarray, np.ndarray]:
        a, target = design(shape, d)
        if a.shape[1] == 0:
            return np.zeros(0), target
        coef, *_ = np.linalg.lstsq(a, target, rcond=None)
        return coef, target - a @ coef

    def unpack(x: np.ndarray) -> tuple[tuple[float, ...], float]:
        if model == FIRST_ORDER:
            shape, rest = (float(x[0]),), x[1:]
        else:
            shape, rest = (float(x[0]), float(x[1])), x[2:]
        return shape, (float(rest[0]) if delay_s is None else float(delay_s))

    lo_d, hi_d = delay_bounds_s
    # coarse grid for the starting point
    taus = np.geomspace(tau_bounds_s[0], tau_bounds_s[1], 16)
    delays = [float(delay_s)] if delay_s is not None else list(np.linspace(lo_d, hi_d, 13))
    best = (math.inf, None)
    for tau in taus:
        shapes = [(tau,)] if model == FIRST_ORDER else [(2 * z / tau, z) for z in (0.4, 0.6, 0.8)]
        for shape in shapes:
            for d in delays:
                _, r = linear(shape, d)
                sse = float(r @ r)
                if sse < best[0]:
                    best = (sse, (*shape, *(() if delay_s is not None else (d,))))
    x0 = np.array(best[1], dtype=float)
    if model == FIRST_ORDER:
        lb, ub = [tau_bounds_s[0]], [tau_bounds_s[1]]
    else:
        lb, ub = [2 * 0.05 / tau_bounds_s[1], 0.05], [2 * 0.999 / tau_bounds_s[0], 0.999]
    if delay_s is None:
        lb.append(lo_d)
        ub.append(hi_d)
    x0 = np.clip(x0, np.array(lb) + 1e-9, np.array(ub) - 1e-9)
    sol = least_squares(lambda x: linear(*unpack(x))[1], x0, bounds=(lb, ub), x_scale="jac")
    shape, d = unpack(sol.x)
    coef, res = linear(shape, d)
    n, p = y.size, sol.x.size + n_lin
    s2 = float(res @ res) / max(1, n - p)
    # covariance of all parameters: nonlinear ones from the Jacobian of the projected residual,
    # the linear ones from their design matrix at the optimum (separately: the cross terms are
    # small next to the noise levels this is used for)
    std: dict[str, float] = {}
    try:
        cov_nl = np.linalg.pinv(sol.jac.T @ sol.jac) * s2
        sd_nl = np.sqrt(np.maximum(np.diag(cov_nl), 0.0))
    except np.linalg.LinAlgError:
        sd_nl = np.full(sol.x.size, math.nan)
    a, _ = design(shape, d)
    sd_lin = (np.sqrt(np.maximum(np.diag(np.linalg.pinv(a.T @ a)) * s2, 0.0)) if a.shape[1]
              else np.zeros(0))
    i = 0
    if gain is None:
        g_fit, std["gain"] = float(coef[0]), float(sd_lin[0])
        i = 1
    else:
        g_fit, std["gain"] = float(gain), 0.0
    offset = 0.0
    if fit_offset:
        offset, std["offset"] = float(coef[i]), float(sd_lin[i])
        i += 1
    extra = tuple(float(c) for c in coef[i:])
    if model == FIRST_ORDER:
        tau, wn, zeta = shape[0], math.nan, math.nan
        std["tau_s"] = float(sd_nl[0])
    else:
        wn, zeta = shape
        tau = 2.0 * zeta / wn
        std["wn_rad_s"], std["zeta"] = float(sd_nl[0]), float(sd_nl[1])
        # d tau = 2 dzeta / wn - 2 zeta dwn / wn^2 (independent errors assumed)
        std["tau_s"] = float(math.hypot(2 * sd_nl[1] / wn, 2 * zeta * sd_nl[0] / wn ** 2))
    std["delay_s"] = float(sd_nl[-1]) if delay_s is None else 0.0
    var = float(np.var(y))
    rmse = math.sqrt(float(res @ res) / n)
    return ResponseFit(model=model, gain=g_fit, delay_s=d, tau_s=float(tau), wn_rad_s=float(wn),
                       zeta=float(zeta), offset=offset, extra=extra, std=std, rmse=rmse,
                       r2=1.0 - rmse ** 2 / var if var > 0 else math.nan, n=int(n))


def white_noise_std(x: np.ndarray) -> float:
    """Standard deviation of the white noise on a smooth signal from its second differences,
    ``std(x[i+1] - 2 x[i] + x[i-1]) / sqrt(6)`` (a linear trend or a slow manoeuvre cancels; a
    correlated noise, as an EKF's output, reads low). NaN for fewer than 5 samples."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size < 5:
        return math.nan
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    return float(np.std(d2) / math.sqrt(6.0))


@dataclass(frozen=True, slots=True)
class RoundTrip:
    """TIMESYNC round trips: request sent at ``t_send`` (companion clock), answered by the autopilot
    with its own clock ``tc1``, the answer received at ``t_recv``.

    Attributes
    ----------
    rtt_s : float
        Median round trip, s (up + down link latency + the autopilot's handling).
    rtt_std_s : float
        Standard deviation of the round trips, s.
    rtt_min_s, rtt_max_s : float
    offset_s : float
        Autopilot clock minus companion clock, median, assuming equal up and down latency (the
        split is not observable without a common clock), s.
    n : int
    """

    rtt_s: float
    rtt_std_s: float
    rtt_min_s: float
    rtt_max_s: float
    offset_s: float
    n: int

    def as_dict(self) -> dict[str, float]:
        return {"rtt_s": self.rtt_s, "rtt_std_s": self.rtt_std_s, "rtt_min_s": self.rtt_min_s,
                "rtt_max_s": self.rtt_max_s, "offset_s": self.offset_s, "n": self.n}


def round_trip(t_send_s: np.ndarray, t_px4_s: np.ndarray, t_recv_s: np.ndarray) -> RoundTrip:
    """Round-trip statistics of TIMESYNC exchanges (see :class:`RoundTrip`).

    Raises
    ------
    ValueError
        No exchange, or a reply received before its request was sent.
    """
    a, p, b = (np.asarray(v, float) for v in (t_send_s, t_px4_s, t_recv_s))
    if a.size == 0:
        raise ValueError("round_trip: no TIMESYNC answer received")
    rtt = b - a
    if np.any(rtt < 0):
        raise ValueError("round_trip: a reply was received before its request was sent")
    return RoundTrip(rtt_s=float(np.median(rtt)), rtt_std_s=float(np.std(rtt)),
                     rtt_min_s=float(np.min(rtt)), rtt_max_s=float(np.max(rtt)),
                     offset_s=float(np.median(p - 0.5 * (a + b))), n=int(a.size))


def stamp_offset_s(t_px4_s: np.ndarray, t_rx_s: np.ndarray) -> float:
    """Companion receive time minus autopilot stamp, its median: the clock offset plus the typical
    age of a sample when it arrives (down link, the autopilot's own pipeline, queueing). Maps a
    sample's own stamp to the companion clock at the delay the companion typically sees it with,
    without the jitter of each reception. The minimum age itself is not observable."""
    d = np.asarray(t_rx_s, float) - np.asarray(t_px4_s, float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        raise ValueError("stamp_offset_s: no samples")
    return float(np.median(d))
