"""The controller's per-tick record (:class:`Diagnostics`) and its flat name -> float layouts.

Channel tuples are ordered as :data:`companion.controller.config.CHANNELS` (height, roll, pitch,
yaw); the lateral block per axis of :data:`LATERAL_AXES` as :data:`LATERAL_DIAG_FIELDS`. The flat
layouts are what the recorder writes (``as_dict`` names, ``as_flat_dict`` Foxglove paths).
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.controller.config import CHANNELS
from companion.controller.lateral import AXES

__all__ = ["Diagnostics", "PHASE_BEFORE", "PHASE_TRACKING", "PHASE_AFTER", "LATERAL_AXES", "LATERAL_DIAG_FIELDS"]

PHASE_BEFORE = 0    # before t0 (or holding without a plan)
PHASE_TRACKING = 1  # t0 <= t < tf
PHASE_AFTER = 2     # t >= tf

LATERAL_AXES = AXES
LATERAL_DIAG_FIELDS = ("pos", "vel", "dist_acc", "pos_ref", "thrust_acc")


@dataclass(slots=True)
class Diagnostics:
    """Every internal of one tick, for recording. Channel tuples are ordered (height, roll, pitch, yaw).

    A per-tick record, read-only by convention: not a frozen dataclass, whose ``__init__`` goes
    through ``object.__setattr__`` once per field, several times the cost of this one, every tick.

    Attributes
    ----------
    t_s : float
        Controller time of the tick, s.
    plan_index : int
        Row of the LQT plan used (0 = before t0, N + 1 = after tf).
    phase : int
        :data:`PHASE_BEFORE`, :data:`PHASE_TRACKING` or :data:`PHASE_AFTER`.
    estimate_ok : bool
        The estimate was valid and finite (else the observer predicted and the RC held).
    y : (4,) tuple of float
        Measured outputs: height m, roll, pitch, yaw (unwrapped) rad.
    y_ref : (4,) tuple of float
        Reference at this tick.
    x_bar : (8,) tuple of float
        Observer state (z m, vz m/s, roll rad, roll' rad/s, pitch, pitch', yaw, yaw').
    u0 : (4,) tuple of float
        LQT input (thrust deviation; Euler-rate commands rad/s).
    v : (4,) tuple of float
        RC contribution added to ``u0`` (zeros when the RC is disabled).
    delta_hat : (4,) tuple of float
        The RC's filtered equivalent-input-disturbance estimate ``F delta_hat`` (= minus its output),
        in input units, also when the RC is disabled.
    u_cmd : (4,) tuple of float
        Requested virtual input ``u0 + v``.
    u_applied : (4,) tuple of float
        Virtual input actually applied after limits.
    saturated : (4,) tuple of bool
        (thrust, roll rate p, pitch rate q, yaw rate r) clipped.
    rc_enabled : bool
    lateral : (10,) tuple of float or None
        Lateral mode only: per axis (forward, right) of the touchdown heading frame, the observer's
        position (m) and velocity (m/s), the RC's disturbance acceleration (m/s^2), the planned
        position (m) and the thrust-direction acceleration used by the RC (m/s^2)
        (:data:`LATERAL_DIAG_FIELDS`).
    """

    t_s: float
    plan_index: int
    phase: int
    estimate_ok: bool
    y: tuple[float, float, float, float]
    y_ref: tuple[float, float, float, float]
    x_bar: tuple[float, ...]
    u0: tuple[float, float, float, float]
    v: tuple[float, float, float, float]
    delta_hat: tuple[float, float, float, float]
    u_cmd: tuple[float, float, float, float]
    u_applied: tuple[float, float, float, float]
    saturated: tuple[bool, bool, bool, bool]
    rc_enabled: bool
    lateral: tuple[float, ...] | None = None

    def as_dict(self) -> dict[str, float]:
        """Flat ``name -> float`` mapping (e.g. ``"u0.roll"``, ``"x_bar.height.1"``) for a recorder."""
        return self._flat(".")

    def as_flat_dict(self) -> dict[str, float]:
        """:meth:`as_dict` with ``_`` for ``.`` in the names (``u0_roll``: Foxglove message paths)."""
        return self._flat("_")

    def _flat(self, sep: str) -> dict[str, float]:
        lat = self.lateral
        shape = (len(self.y), len(self.y_ref), len(self.u0), len(self.v), len(self.delta_hat), len(self.u_cmd),
                 len(self.u_applied), len(self.x_bar), len(self.saturated), -1 if lat is None else len(lat), sep)
        keys = _DIAG_KEYS.get(shape)
        if keys is None:
            d = self._as_dict_any_shape()
            if shape[:7] != (4,) * 7 or shape[7] != 8 or shape[8] != 4 or shape[9] not in (-1, 10):
                return d if sep == "." else {k.replace(".", sep): v for k, v in d.items()}
            keys = _DIAG_KEYS[shape] = tuple(k.replace(".", sep) for k in d)
        return dict(zip(keys, map(float, (self.t_s, self.plan_index, self.phase, self.estimate_ok, self.rc_enabled,
                                          *self.y, *self.y_ref, *self.u0, *self.v, *self.delta_hat, *self.u_cmd,
                                          *self.u_applied, *self.x_bar, *self.saturated, *(lat or ())))))

    def _as_dict_any_shape(self) -> dict[str, float]:
        """:meth:`as_dict` built name by name (the layout of the usual shapes is cached from it)."""
        out: dict[str, float] = {"t_s": float(self.t_s), "plan_index": float(self.plan_index),
                                 "phase": float(self.phase), "estimate_ok": float(self.estimate_ok),
                                 "rc_enabled": float(self.rc_enabled)}
        for nm in ("y", "y_ref", "u0", "v", "delta_hat", "u_cmd", "u_applied"):
            for ch, val in zip(CHANNELS, getattr(self, nm)):
                out[f"{nm}.{ch}"] = float(val)
        for i, val in enumerate(self.x_bar):
            out[f"x_bar.{CHANNELS[i // 2]}.{i % 2}"] = float(val)
        for ax, val in zip(("thrust", "p", "q", "r"), self.saturated):
            out[f"saturated.{ax}"] = float(val)
        if self.lateral is not None:
            for j, ax in enumerate(LATERAL_AXES):
                for k, nm in enumerate(LATERAL_DIAG_FIELDS):
                    out[f"lateral.{ax}.{nm}"] = float(self.lateral[len(LATERAL_DIAG_FIELDS) * j + k])
        return out


#: :meth:`Diagnostics.as_dict` names of the controller's tuple shapes (lateral mode or not)
_DIAG_KEYS: dict[tuple[int, ...], tuple[str, ...]] = {}
