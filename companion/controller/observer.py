"""Output-feedback observer (eq. 15), discretised exactly at the loop period.

Continuous observer (15) with a general measurement matrix ``Cm`` (``Cm`` selects any outputs; the
paper measures the positions only, the companion also gets vz from the EKF and body rates from
PX4)::

    xbar' = (A - H Cm) xbar + B u + H ym

``H`` comes from pole placement (:func:`place_observer_gain`) or a steady Kalman filter
(:func:`lqe_gain`); ``A - H Cm`` must be Hurwitz (checked, :class:`~companion.errors.ConfigError`
otherwise) and so must the discrete ``phi = e^{(A - H Cm) dt}`` be Schur (checked too).

Discretisation: the input path is exact under a zero-order hold (``u`` is piecewise constant);
the measurement path uses a first-order hold (``ym`` piecewise linear between samples, exact for
a ramp, error O(dt^2) for a smooth signal), so the estimate at tick ``k`` already uses ``ym[k]``::

    xbar[k] = phi xbar[k-1] + g_u u[k-1] + g_prev ym[k-1] + g_next ym[k]

``u[k-1]`` is the input the plant received over the last period (see the pipeline: the applied
input minus the RC part, delayed by the link latency; equal to the paper's ``u0`` when nothing
saturates).

Warm start (pitfall 7): :func:`observer_init` sets ``xbar = Cm^+ ym`` (the paper's
``xbar(t0) = L y(t0)`` generalised); the pipeline starts it at the first tick of the hover, not at
``t0``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from companion.controller.models import LinearModel, hold_matrices, unobservable_modes
from companion.errors import ConfigError, DimensionError

__all__ = [
    "Observer",
    "selection_matrix",
    "place_observer_gain",
    "lqe_gain",
    "design_observer",
    "observer_init",
    "observer_step",
    "observer_predict",
]


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class Observer:
    """Discretised observer of one channel.

    Attributes
    ----------
    model : LinearModel
    c_meas : (q, n) ndarray
        Measurement matrix ``Cm``.
    h : (n, q) ndarray
        Continuous observer gain.
    dt_s : float
    phi : (n, n) ndarray
        ``e^{(A - H Cm) dt}``.
    g_u : (n, p) ndarray
        ZOH input matrix.
    g_prev, g_next : (n, q) ndarray
        FOH measurement matrices.
    ad, bd : ndarray
        ZOH plant ``e^{A dt}``, ``int e^{A s} ds B`` (prediction without a measurement).
    pinv_c : (n, q) ndarray
        ``Cm^+`` for the warm start.
    """

    model: LinearModel
    c_meas: np.ndarray
    h: np.ndarray
    dt_s: float
    phi: np.ndarray
    g_u: np.ndarray
    g_prev: np.ndarray
    g_next: np.ndarray
    ad: np.ndarray
    bd: np.ndarray
    pinv_c: np.ndarray

    @property
    def continuous_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``A - H Cm`` (rad/s)."""
        return np.linalg.eigvals(self.model.a - self.h @ self.c_meas)

    @property
    def discrete_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``phi``."""
        return np.linalg.eigvals(self.phi)


def selection_matrix(n: int, measured: Sequence[int]) -> np.ndarray:
    """Rows of the ``n x n`` identity selecting the measured states, ``(q, n)``.

    Raises
    ------
    DimensionError
        An index outside ``[0, n)``.
    """
    idx = list(measured)
    if not idx or any(i < 0 or i >= n for i in idx):
        raise DimensionError(f"obs_measured: expected state indices in [0, {n}), got {tuple(idx)!r}")
    return np.eye(n)[idx]


def place_observer_gain(a: np.ndarray, c_meas: np.ndarray, poles: Sequence[float]) -> np.ndarray:
    """``H`` with ``eig(A - H Cm) = poles`` (dual pole placement, ``scipy.signal.place_poles``).

    Raises
    ------
    ConfigError
        Wrong number of poles or poles not placeable for this ``Cm``.
    """
    a = np.asarray(a, dtype=float)
    c_meas = np.atleast_2d(np.asarray(c_meas, dtype=float))
    poles = np.asarray(poles, dtype=float)
    if poles.shape != (a.shape[0],):
        raise DimensionError(f"obs_poles_rad_s: expected {a.shape[0]} poles instead of {poles.size}")
    try:
        res = scipy.signal.place_poles(a.T, c_meas.T, poles)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"obs_poles_rad_s: cannot place {poles.tolist()} with this measurement: {exc}") from exc
    return np.asarray(res.gain_matrix, dtype=float).T


def lqe_gain(a: np.ndarray, c_meas: np.ndarray, w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Steady Kalman (LQE) gain ``H = P Cm' V^{-1}`` for process noise ``W`` (n, n), measurement ``V`` (q, q)."""
    a = np.asarray(a, dtype=float)
    c_meas = np.atleast_2d(np.asarray(c_meas, dtype=float))
    w = np.atleast_2d(np.asarray(w, dtype=float))
    v = np.atleast_2d(np.asarray(v, dtype=float))
    n, q = a.shape[0], c_meas.shape[0]
    if w.shape != (n, n):
        raise DimensionError(f"obs_process_noise: expected shape {(n, n)} instead of {w.shape}")
    if v.shape != (q, q):
        raise DimensionError(f"obs_meas_noise: expected shape {(q, q)} instead of {v.shape}")
    if np.any(np.linalg.eigvalsh(0.5 * (v + v.T)) <= 0.0):
        raise ConfigError("obs_meas_noise: expected a positive definite matrix")
    try:
        p = scipy.linalg.solve_continuous_are(a.T, c_meas.T, w, v)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"obs_process_noise/obs_meas_noise: no stabilising Kalman gain: {exc}") from exc
    return p @ c_meas.T @ np.linalg.inv(v)


def design_observer(model: LinearModel, dt_s: float, *, measured: Sequence[int] | None = None,
                    c_meas: np.ndarray | None = None, poles: Sequence[float] | None = None,
                    process_noise: np.ndarray | None = None, meas_noise: np.ndarray | None = None,
                    h: np.ndarray | None = None) -> Observer:
    """Design ``H`` and discretise the observer.

    Parameters
    ----------
    model : LinearModel
    dt_s : float
        Loop period, s.
    measured : sequence of int, optional
        Measured state indices (``Cm`` = identity rows). Default: the model's ``C``.
    c_meas : (q, n) array_like, optional
        Explicit measurement matrix (instead of ``measured``).
    poles : sequence of float, optional
        Continuous observer poles (rad/s) for pole placement.
    process_noise, meas_noise : ndarray, optional
        ``W`` (n, n) and ``V`` (q, q) for an LQE gain (used when ``poles`` is None).
    h : (n, q) array_like, optional
        Use this gain directly.

    Raises
    ------
    ConfigError
        Unobservable ``(A, Cm)``, ``A - H Cm`` not Hurwitz, discrete observer not Schur.
    DimensionError
        Shapes.
    """
    if not np.isfinite(dt_s) or dt_s <= 0.0:
        raise ConfigError(f"dt_s: expected finite > 0, got {dt_s!r}")
    n = model.n
    if c_meas is not None and measured is not None:
        raise ConfigError("observer: give measured or c_meas, not both")
    if c_meas is None:
        cm = model.c.copy() if measured is None else selection_matrix(n, measured)
    else:
        cm = np.atleast_2d(np.asarray(c_meas, dtype=float))
        if cm.shape[1] != n:
            raise DimensionError(f"observer.c_meas: expected {n} columns instead of {cm.shape[1]}")
    if not np.all(np.isfinite(cm)):
        raise ConfigError("observer.c_meas: expected finite entries")
    bad = unobservable_modes(model.a, cm)
    if bad:
        raise ConfigError(f"obs_measured: (A, Cm) is not observable (modes {bad}); measure more outputs")
    if h is not None:
        hh = np.atleast_2d(np.asarray(h, dtype=float))
        if hh.shape != (n, cm.shape[0]):
            raise DimensionError(f"observer.h: expected shape {(n, cm.shape[0])} instead of {hh.shape}")
    elif poles is not None:
        hh = place_observer_gain(model.a, cm, poles)
    elif process_noise is not None and meas_noise is not None:
        hh = lqe_gain(model.a, cm, process_noise, meas_noise)
    else:
        raise ConfigError("observer: give poles, (process_noise, meas_noise) or h")
    if not np.all(np.isfinite(hh)):
        raise ConfigError("observer.h: non-finite gain")
    a_o = model.a - hh @ cm
    eig = np.linalg.eigvals(a_o)
    if not np.all(eig.real < 0.0):
        raise ConfigError(f"observer: A - H Cm is not Hurwitz (eigenvalues {eig.tolist()})")
    hm = hold_matrices(a_o, hh, model.b, dt_s)
    deig = np.abs(np.linalg.eigvals(hm.phi))
    if not np.all(deig < 1.0):
        raise ConfigError(f"observer: discrete observer is not stable (|eig| {deig.tolist()})")
    plant = hold_matrices(model.a, np.zeros((n, 1)), model.b, dt_s)
    return Observer(model, _ro(cm), _ro(hh), float(dt_s), hm.phi, hm.g_zoh, hm.g_prev, hm.g_next,
                    plant.phi, plant.g_zoh, _ro(np.linalg.pinv(cm)))


def observer_init(obs: Observer, y_meas: np.ndarray) -> np.ndarray:
    """Warm-start state ``Cm^+ ym`` (n,)."""
    y = np.atleast_1d(np.asarray(y_meas, dtype=float))
    if y.shape != (obs.c_meas.shape[0],):
        raise DimensionError(f"observer.y_meas: expected {obs.c_meas.shape[0]} values instead of {y.size}")
    return obs.pinv_c @ y


def observer_step(obs: Observer, x: np.ndarray, u_prev: np.ndarray, ym_prev: np.ndarray,
                  ym: np.ndarray) -> np.ndarray:
    """One period: ``phi x + g_u u_prev + g_prev ym_prev + g_next ym`` (n,)."""
    return (obs.phi @ x + obs.g_u @ np.atleast_1d(u_prev) + obs.g_prev @ np.atleast_1d(ym_prev)
            + obs.g_next @ np.atleast_1d(ym))


def observer_predict(obs: Observer, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """One period without a measurement: ``Ad x + Bd u_prev`` (n,)."""
    return obs.ad @ x + obs.bd @ np.atleast_1d(u_prev)
