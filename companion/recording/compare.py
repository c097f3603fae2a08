"""What a replay found: the :class:`ReplayReport`, the setpoint comparison and the predicted touchdown.

:func:`compare_setpoints` pairs each replayed tick's setpoint with the one recorded at the same
``t_ns`` and measures the differences (bit-identical means all zero, no missing or extra setpoint,
no phase mismatch). The predicted touchdown is the estimate against the reference at the last
landing tick, for the recorded and the replayed run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from companion.recording.jsonenc import as_float, finite_or_none
from companion.recording.log_reader import CALL_COMMAND, RecordedRun

__all__ = ["ReplayReport", "SETPOINT_FIELDS", "compare_setpoints", "reference_key", "touchdown",
           "estimate_dict", "recorded_touchdown", "touchdown_change"]

SETPOINT_FIELDS = ("roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s", "thrust_norm")
_SP_VALUES = operator.attrgetter(*SETPOINT_FIELDS)     # RateThrustSetpoint -> 4 values
_REC_VALUES = operator.itemgetter(0, 1, 2, 3)           # recorded (4 values, phase) -> 4 values


@dataclass
class ReplayReport:
    """Outcome of :func:`replay`. :meth:`to_dict` is the ``--json`` object."""

    ticks: int = 0
    compared_ticks: int = 0
    max_setpoint_abs_diff: float = 0.0
    field_max_abs_diff: dict[str, float] = field(default_factory=dict)
    field_rms_diff: dict[str, float] = field(default_factory=dict)
    differing_ticks: int = 0
    first_difference_t_s: float | None = None
    missing_setpoints: int = 0      # recorded a setpoint, the replay produced none
    extra_setpoints: int = 0        # the replay produced a setpoint where none was recorded
    phase_mismatches: int = 0
    identical: bool = False
    what_if: bool = False
    changed_keys: list[str] = field(default_factory=list)
    rc_enabled: bool = True
    truncated: bool = False
    notice: str | None = None
    samples: int = 0
    commands: int = 0
    command_errors: list[str] = field(default_factory=list)
    bad_samples: int = 0
    recorder_dropped: int | None = None
    same_code: bool | None = None   # companion sources identical to the recording's (None: unknown)
    final_phase: str | None = None
    fault: str | None = None
    recorded_touchdown: dict[str, Any] = field(default_factory=dict)
    replayed_touchdown: dict[str, Any] = field(default_factory=dict)
    touchdown_change: dict[str, Any] = field(default_factory=dict)
    flight_s: float = 0.0
    wall_s: float = 0.0
    rtf: float = 0.0
    parallel_read: bool = False     # the log was read by a forked process while the core replayed
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "trace"}
        return finite_or_none(d)



def reference_key(names: Iterable[str], channel: str) -> str | None:
    """Name of the reference field of ``channel`` among ``/control/diag`` field names.

    The controller writes ``y_ref_<channel>`` (height m; roll, pitch, yaw rad); ``ref_height_m`` /
    ``ref_<channel>_rad`` are accepted too.
    """
    names = set(names)
    unit = "m" if channel == "height" else "rad"
    for k in (f"y_ref_{channel}", f"ref_{channel}_{unit}", f"y_ref.{channel}"):
        if k in names:
            return k
    return None


def touchdown(t_ns: int | None, est: dict[str, Any] | None, diag: dict[str, Any] | None,
               t0_s: float | None, tf_s: float | None) -> dict[str, Any]:
    """Predicted touchdown at the last landing tick: estimate vs reference per channel."""
    out: dict[str, Any] = {"t0_s": t0_s, "tf_s": tf_s,
                           "last_landing_tick_s": None if t_ns is None else t_ns * 1e-9}
    if est is None:
        return out
    diag = diag or {}
    for ch, est_key, ref_name in (("height", "height_m", "ref_height_m"),
                                  ("roll", "roll_rad", "ref_roll_rad"),
                                  ("pitch", "pitch_rad", "ref_pitch_rad")):
        e = as_float(est.get(est_key))
        rk = reference_key(diag, ch)
        r = as_float(diag.get(rk)) if rk else math.nan
        ref_key = ref_name
        out[est_key] = e
        out[ref_key] = r
        unit = "m" if ch == "height" else "rad"
        out[f"{ch}_error_{unit}"] = e - r if math.isfinite(e) and math.isfinite(r) else None
    out["vz_up_m_s"] = as_float(est.get("vz_up_m_s"))
    return out


def estimate_dict(e: Any) -> dict[str, Any]:
    """The touchdown fields of a :class:`~companion.types.Estimate`."""
    return {"height_m": e.height_m, "roll_rad": e.roll_rad, "pitch_rad": e.pitch_rad,
            "vz_up_m_s": e.vz_up_m_s}



def compare_setpoints(rep: ReplayReport, tick_t: list[int], tick_sp: list[Any], tick_phase: list[Any],
                      recorded: dict[int, list[tuple]]) -> None:
    """Fill ``rep``'s comparison fields: the replayed ticks (time, RateThrustSetpoint or None,
    Phase) against the recorded setpoints (``{t_ns: [(4 values, phase), ...]}``, taken in order
    when a deadline repeats). Also sets ``rep.trace``."""
    used: dict[int, int] = {}
    nf = len(SETPOINT_FIELDS)
    t_list: list[int] = []
    sp_rep: list[Any] = []            # RateThrustSetpoint
    sp_rec: list[tuple] = []          # (4 values, phase); NaN values where none was recorded
    nan5 = (math.nan,) * nf + (None,)
    for t_ns, sp, phase in zip(tick_t, tick_sp, tick_phase):
        rl = recorded.get(t_ns)
        rec_sp = None
        if rl:
            k = used.get(t_ns, 0)
            if k < len(rl):
                rec_sp = rl[k]
                used[t_ns] = k + 1
        if sp is None:
            if rec_sp is not None:
                rep.missing_setpoints += 1
            continue
        t_list.append(t_ns)
        sp_rep.append(sp)
        if rec_sp is None:
            rep.extra_setpoints += 1
            sp_rec.append(nan5)
            continue
        sp_rec.append(rec_sp)
        if rec_sp[nf] is not None and rec_sp[nf] != phase.value:
            rep.phase_mismatches += 1
    # the comparison, vectorized: |replayed - recorded| per field; NaN on both sides is equal,
    # NaN on one side is an infinite difference
    a = np.asarray(list(map(_SP_VALUES, sp_rep)), dtype=float).reshape(-1, nf)
    b = np.asarray(list(map(_REC_VALUES, sp_rec)), dtype=float).reshape(-1, nf)
    compared = np.fromiter((r is not nan5 for r in sp_rec), dtype=bool, count=len(sp_rec))
    rep.compared_ticks = int(compared.sum())
    with np.errstate(invalid="ignore"):
        d = np.where(a == b, 0.0, np.abs(a - b))      # (a == b also for equal infinities)
    an, bn = np.isnan(a), np.isnan(b)
    d[an & bn] = 0.0
    d[an ^ bn] = math.inf
    d[~compared] = 0.0
    fmax = d.max(axis=0).tolist() if len(d) else [0.0] * nf
    fsq = (d * d).sum(axis=0).tolist() if len(d) else [0.0] * nf
    differ = (d > 0.0).any(axis=1)
    rep.differing_ticks = int(differ.sum())
    if rep.differing_ticks:
        rep.first_difference_t_s = t_list[int(np.argmax(differ))] * 1e-9
    rep.field_max_abs_diff = dict(zip(SETPOINT_FIELDS, fmax))
    n = max(1, rep.compared_ticks)
    rep.field_rms_diff = {k: math.sqrt(s / n) for k, s in zip(SETPOINT_FIELDS, fsq)}
    rep.max_setpoint_abs_diff = max(fmax) if fmax else 0.0
    rep.identical = (rep.max_setpoint_abs_diff == 0.0 and rep.missing_setpoints == 0
                     and rep.extra_setpoints == 0 and rep.phase_mismatches == 0)
    rep.trace = {"t_s": np.asarray(t_list, dtype=float) * 1e-9, "replayed": a, "recorded": b}


def touchdown_change(replayed: dict[str, Any], recorded: dict[str, Any]) -> dict[str, Any]:
    """Replayed minus recorded touchdown, for the numeric fields finite in both."""
    out: dict[str, Any] = {}
    for k, v in replayed.items():
        o = recorded.get(k)
        if isinstance(v, (int, float)) and isinstance(o, (int, float)) and math.isfinite(v - o):
            out[k] = v - o
    return out


def recorded_touchdown(run: RecordedRun) -> dict[str, Any]:
    """The predicted touchdown of the recorded run (last tick whose setpoint phase was landing)."""
    t_land = None
    for t_ns in sorted(run.setpoints):
        if any(sp[-1] == "landing" for sp in run.setpoints[t_ns]):
            t_land = t_ns
    t0 = next((c[1] * 1e-9 for c in run.calls if c[0] == CALL_COMMAND and c[2][0] == "land"), None)
    tf = None
    if t0 is not None:
        try:
            dur = json.loads(run.metadata["config_json"]["config"])["mission"]["landing_duration_s"]
            tf = t0 + float(dur)
        except (KeyError, ValueError, TypeError):
            tf = None
    if t_land is None:
        return touchdown(None, None, None, t0, tf)
    return touchdown(t_land, run.message_at("/estimate", t_land), run.message_at("/control/diag", t_land),
                     t0, tf)
