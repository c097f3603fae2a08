"""Linear channel models in the paper's general form (9): ``x' = A x + B (u + delta)``, ``y = C x``.

Two families, channel by channel for ``("height", "roll", "pitch", "yaw")``:

* :func:`torque_models` -- the paper's model (3): four double integrators, inputs the force /
  torque terms of (2): ``b1 = 1/m`` (input N), ``b2 = l/Ix``, ``b3 = l/Iy`` (inputs force
  differences in N, pitfall 4), ``b4 = 1/Iz`` (input N m).
* :func:`rate_interface_models` -- what the companion flies through PX4's SET_ATTITUDE_TARGET
  body-rate interface (pitfall 8):

  - height: state ``(z, vz)`` with z the height *up* (NED down is ``-z``), input the deviation of
    the tilt-compensated collective thrust from hover, ``u = thrust_norm cos(roll) cos(pitch) -
    hover_thrust``; linearising ``z'' = (T_max/m) thrust_norm cos(roll) cos(pitch) - g`` about hover
    gives ``z'' = (T_max/m) u``;
  - roll / pitch / yaw: state ``(angle, angle rate)``, input the Euler-rate command; PX4's rate loop
    is a first-order lag ``rate' = (u - rate)/tau``, so ``N/D = (1/tau) / (s (s + 1/tau))``.

The type :class:`LinearModel` is general (any n, p, m) so coupled channels (horizontal position with
roll/pitch) can be added later; :func:`block_diag_models` stacks channels.

Discretisation helpers: :func:`discretize_zoh` (the plant seen through a zero-order hold) and
:func:`hold_matrices` (one exact discretisation with first-order-hold and zero-order-hold inputs,
shared by the observer and the robust compensator).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from companion.controller.config import VehicleParams
from companion.errors import ConfigError, DimensionError

__all__ = [
    "LinearModel",
    "DiscreteModel",
    "double_integrator",
    "rate_lag_channel",
    "torque_models",
    "rate_interface_models",
    "block_diag_models",
    "discretize_zoh",
    "hold_matrices",
    "HoldMatrices",
    "uncontrollable_modes",
    "unobservable_modes",
    "is_controllable",
    "is_observable",
]


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class LinearModel:
    """Continuous LTI channel model ``x' = A x + B (u + delta)``, ``y = C x`` (eq. 9).

    Attributes
    ----------
    a : (n, n) ndarray
    b : (n, p) ndarray
    c : (m, n) ndarray
        Tracking / RC output (the paper's positions).
    state_names, input_names, output_names : tuple of str
        Labels with units, e.g. ``"z_up_m"``, ``"roll_rate_cmd_rad_s"``.

    Raises
    ------
    DimensionError
        Inconsistent shapes or names.
    ConfigError
        Non-finite entries.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        a, b, c = (np.atleast_2d(np.array(v, dtype=float)) for v in (self.a, self.b, self.c))
        for nm, v in (("A", a), ("B", b), ("C", c)):
            if v.ndim != 2:
                raise DimensionError(f"model.{nm}: expected a 2-D matrix, got shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ConfigError(f"model.{nm}: expected finite entries")
        n = a.shape[0]
        if a.shape != (n, n):
            raise DimensionError(f"model.A: expected a square matrix instead of shape {a.shape}")
        if b.shape[0] != n:
            raise DimensionError(f"model.B: expected {n} rows (as A) instead of {b.shape[0]}")
        if c.shape[1] != n:
            raise DimensionError(f"model.C: expected {n} columns (as A) instead of {c.shape[1]}")
        object.__setattr__(self, "a", _ro(a))
        object.__setattr__(self, "b", _ro(b))
        object.__setattr__(self, "c", _ro(c))
        for nm, names, k in (("state_names", self.state_names, n), ("input_names", self.input_names, b.shape[1]),
                             ("output_names", self.output_names, c.shape[0])):
            names = tuple(names) if names else tuple(f"{nm[0]}{i}" for i in range(k))
            if len(names) != k:
                raise DimensionError(f"model.{nm}: expected {k} names instead of {len(names)}")
            object.__setattr__(self, nm, names)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.a.shape[0]

    @property
    def p(self) -> int:
        """Number of inputs."""
        return self.b.shape[1]

    @property
    def m(self) -> int:
        """Number of (tracking) outputs."""
        return self.c.shape[0]

    def with_output(self, c: np.ndarray, output_names: tuple[str, ...] = ()) -> "LinearModel":
        """The same dynamics with another output matrix ``C``."""
        return LinearModel(self.a, self.b, c, self.state_names, self.input_names, output_names)


@dataclass(frozen=True, slots=True, eq=False)
class DiscreteModel:
    """ZOH-sampled model ``x[k+1] = Ad x[k] + Bd u[k]``, ``y = C x`` at period ``dt_s``."""

    ad: np.ndarray  # (n, n)
    bd: np.ndarray  # (n, p)
    c: np.ndarray   # (m, n)
    dt_s: float
    continuous: LinearModel

    @property
    def n(self) -> int:
        return self.ad.shape[0]

    @property
    def p(self) -> int:
        return self.bd.shape[1]

    @property
    def m(self) -> int:
        return self.c.shape[0]


def double_integrator(gain: float, *, position: str = "y", unit: str = "", input_name: str = "u") -> LinearModel:
    """``y'' = gain * u``: state ``(y, y')``, output ``y``.

    Parameters
    ----------
    gain : float
        Input gain ``b`` (> 0).
    """
    if not np.isfinite(gain) or gain <= 0.0:
        raise ConfigError(f"double_integrator.gain: expected finite > 0, got {gain!r}")
    return LinearModel(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [float(gain)]]),
                       np.array([[1.0, 0.0]]), (f"{position}{unit}", f"{position}_rate{unit}_s"),
                       (input_name,), (f"{position}{unit}",))


def rate_lag_channel(tau_s: float, *, angle: str = "angle") -> LinearModel:
    """Angle driven by a rate command through a first-order rate loop of time constant ``tau_s``.

    State ``(angle_rad, rate_rad_s)``, input rate command (rad/s), output the angle:
    ``A = [[0, 1], [0, -1/tau]]``, ``B = [[0], [1/tau]]``, so ``N/D = (1/tau) / (s (s + 1/tau))``.
    """
    if not np.isfinite(tau_s) or tau_s <= 0.0:
        raise ConfigError(f"rate_lag_channel.tau_s: expected finite > 0, got {tau_s!r}")
    k = 1.0 / float(tau_s)
    return LinearModel(np.array([[0.0, 1.0], [0.0, -k]]), np.array([[0.0], [k]]), np.array([[1.0, 0.0]]),
                       (f"{angle}_rad", f"{angle}_rate_rad_s"), (f"{angle}_rate_cmd_rad_s",), (f"{angle}_rad",))


def torque_models(vehicle: VehicleParams) -> dict[str, LinearModel]:
    """The paper's torque model (3) per channel (keys :data:`~.config.CHANNELS`).

    Gains (5): height ``1/m`` (input: net vertical force ``u1``, N), roll ``l/Ix`` and pitch
    ``l/Iy`` (inputs: rotor force differences ``u2``, ``u3``, N), yaw ``1/Iz`` (input: torque, N m).
    """
    m = vehicle.mass_kg
    ix, iy, iz = vehicle.inertia_kg_m2
    arm = vehicle.arm_length_m
    return {
        "height": double_integrator(1.0 / m, position="z_up", unit="_m", input_name="force_n"),
        "roll": double_integrator(arm / ix, position="roll", unit="_rad", input_name="force_diff_n"),
        "pitch": double_integrator(arm / iy, position="pitch", unit="_rad", input_name="force_diff_n"),
        "yaw": double_integrator(1.0 / iz, position="yaw", unit="_rad", input_name="torque_n_m"),
    }


def rate_interface_models(vehicle: VehicleParams) -> dict[str, LinearModel]:
    """PX4 rate-interface models per channel (keys :data:`~.config.CHANNELS`).

    height: double integrator with gain ``T_max/m`` (= g / hover_thrust), input the thrust
    deviation from hover (normalised, tilt-compensated); roll / pitch / yaw:
    :func:`rate_lag_channel` with ``vehicle.rate_tau_s``.
    """
    tr, tp, ty = vehicle.rate_tau_s
    return {
        "height": double_integrator(vehicle.thrust_gain_m_s2, position="z_up", unit="_m",
                                    input_name="thrust_dev_norm"),
        "roll": rate_lag_channel(tr, angle="roll"),
        "pitch": rate_lag_channel(tp, angle="pitch"),
        "yaw": rate_lag_channel(ty, angle="yaw"),
    }


def block_diag_models(*models: LinearModel) -> LinearModel:
    """Stack decoupled channels into one model (block-diagonal A, B, C)."""
    if not models:
        raise DimensionError("block_diag_models: expected at least one model")
    return LinearModel(scipy.linalg.block_diag(*(m.a for m in models)),
                       scipy.linalg.block_diag(*(m.b for m in models)),
                       scipy.linalg.block_diag(*(m.c for m in models)),
                       sum((m.state_names for m in models), ()),
                       sum((m.input_names for m in models), ()),
                       sum((m.output_names for m in models), ()))


def discretize_zoh(model: LinearModel, dt_s: float) -> DiscreteModel:
    """Exact ZOH discretisation: ``Ad = e^{A dt}``, ``Bd = int_0^dt e^{A s} ds B``."""
    if not np.isfinite(dt_s) or dt_s <= 0.0:
        raise ConfigError(f"dt_s: expected finite > 0, got {dt_s!r}")
    n, p = model.n, model.p
    mat = np.zeros((n + p, n + p))
    mat[:n, :n] = model.a
    mat[:n, n:] = model.b
    e = scipy.linalg.expm(mat * dt_s)
    return DiscreteModel(_ro(e[:n, :n]), _ro(e[:n, n:]), model.c, float(dt_s), model)


@dataclass(frozen=True, slots=True, eq=False)
class HoldMatrices:
    """Exact discretisation of ``x' = A x + B_foh w + B_zoh u`` over one period.

    ``w`` is treated as piecewise *linear* between samples (first-order / triangle hold), ``u`` as
    piecewise constant (zero-order hold)::

        x[k+1] = phi x[k] + g_prev w[k] + g_next w[k+1] + g_zoh u[k]

    Attributes
    ----------
    phi : (n, n) ndarray
        ``e^{A dt}``.
    g_prev, g_next : (n, q) ndarray
        FOH input matrices for the sample at the start / end of the period.
    g_zoh : (n, p) ndarray
        ZOH input matrix.
    """

    phi: np.ndarray
    g_prev: np.ndarray
    g_next: np.ndarray
    g_zoh: np.ndarray


def hold_matrices(a: np.ndarray, b_foh: np.ndarray, b_zoh: np.ndarray, dt_s: float) -> HoldMatrices:
    """Discretise with FOH on ``b_foh`` inputs and ZOH on ``b_zoh`` inputs (Van Loan block exponential).

    With ``G0 = int_0^dt e^{A s} ds`` and ``G1 = int_0^dt e^{A (dt - s)} s/dt ds``, a linear ramp
    ``w(t_k + s) = w_k + s/dt (w_{k+1} - w_k)`` gives ``x[k+1] = phi x + G0 B w_k + G1 B (w_{k+1} - w_k)``;
    both come from ``expm([[A, I, 0], [0, 0, I/dt], [0, 0, 0]] dt) = [[phi, G0, G1], ...]``.

    Parameters
    ----------
    a : (n, n) array_like
    b_foh : (n, q) array_like
    b_zoh : (n, p) array_like
    dt_s : float
        Period, s.
    """
    a = np.asarray(a, dtype=float)
    b_foh = np.asarray(b_foh, dtype=float).reshape(a.shape[0], -1)
    b_zoh = np.asarray(b_zoh, dtype=float).reshape(a.shape[0], -1)
    n = a.shape[0]
    big = np.zeros((3 * n, 3 * n))
    big[:n, :n] = a * dt_s
    big[:n, n:2 * n] = np.eye(n) * dt_s
    big[n:2 * n, 2 * n:] = np.eye(n)
    e = scipy.linalg.expm(big)
    phi, g0, g1 = e[:n, :n], e[:n, n:2 * n], e[:n, 2 * n:]
    return HoldMatrices(_ro(phi), _ro((g0 - g1) @ b_foh), _ro(g1 @ b_foh), _ro(g0 @ b_zoh))


def uncontrollable_modes(a: np.ndarray, b: np.ndarray, *, tol: float = 1e-9) -> list[complex]:
    """Eigenvalues of ``A`` that ``B`` does not reach (PBH test: ``rank [A - lambda I, B] < n``).

    The smallest singular value of ``[A - lambda I, B]`` is compared with ``tol`` times the norm of
    ``[A, B]`` (the Kalman matrix ``[B, AB, ...]`` is too ill-conditioned for a rank test beyond a
    few states).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    n = a.shape[0]
    scale = max(float(np.linalg.norm(np.hstack([a, b]), 2)), 1e-300)
    out = []
    for lam in np.linalg.eigvals(a):
        m = np.hstack([a - lam * np.eye(n), b])
        if np.linalg.svd(m, compute_uv=False)[-1] <= tol * scale:
            out.append(complex(lam))
    return out


def unobservable_modes(a: np.ndarray, c: np.ndarray, *, tol: float = 1e-9) -> list[complex]:
    """Eigenvalues of ``A`` invisible in ``C x`` (PBH test on the dual pair)."""
    return uncontrollable_modes(np.asarray(a, dtype=float).T, np.asarray(c, dtype=float).T, tol=tol)


def is_controllable(a: np.ndarray, b: np.ndarray) -> bool:
    """``(A, B)`` controllable (PBH, see :func:`uncontrollable_modes`)."""
    return not uncontrollable_modes(a, b)


def is_observable(a: np.ndarray, c: np.ndarray) -> bool:
    """``(A, C)`` observable (PBH, see :func:`unobservable_modes`)."""
    return not unobservable_modes(a, c)
