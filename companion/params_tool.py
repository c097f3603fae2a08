"""Check / apply ``.params`` files on a vehicle, and the parameter preflight check of ``companion fly``.

Logic behind ``companion params check FILE --connect URL`` and ``companion params apply FILE
--connect URL`` (the CLI only opens the link, calls these and prints :func:`format_diff_table`).
Everything talks to the vehicle through two methods of :class:`companion.link.base.AutopilotLink`:

* ``await link.param_read(name) -> (value, MAV_PARAM_TYPE)``; raises :class:`LinkTimeout` when no
  PARAM_VALUE comes back, which for an existing link means the vehicle has no such parameter. That is
  reported as "missing on vehicle", never skipped.
* ``await link.param_set(name, value, type) -> echoed value``; the link does the byte-wise INT32
  encoding (see :func:`companion.px4params.encode_param_float`).

Values are compared as PX4 stores them: integers exactly, REAL32 after rounding both sides to float32
(plus a 1e-6 relative slack for values typed into QGC). A type that differs between file and vehicle
is never written: a REAL32 write to an INT32 parameter (or the reverse) stores garbage bits
(PX4-Autopilot#19274).
"""

from __future__ import annotations

import fnmatch
import logging
import math
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from companion.errors import ConfigError, LinkError, LinkTimeout
from companion.px4params import (MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_REAL64, PARAM_TYPE_NAMES,
                                 ParamEntry, encode_param_float)

__all__ = [
    "ParamDiff", "check_params", "apply_params", "format_diff_table", "format_apply_summary",
    "REBOOT_REQUIRED", "is_reboot_required", "SafetyRequirement", "SAFETY_REQUIREMENTS",
    "RATE_GAIN_NAMES", "PX4_DEFAULT_RATE_GAINS", "HOVER_THRUST_TOLERANCE", "RATE_GAIN_REL_TOLERANCE",
    "expected_requirements", "expected_for_preflight", "preflight_param_check",
]

log = logging.getLogger(__name__)

Value = int | float

#: fnmatch patterns of parameters PX4 only applies after a reboot (``@reboot_required true``):
#: MAVLink instance and serial port configuration, EKF2 height reference and sensor delays (buffer
#: sizes), airframe / autostart, control-allocation geometry, driver enables.
REBOOT_REQUIRED: frozenset[str] = frozenset({
    "MAV_*_CONFIG", "MAV_*_MODE", "MAV_*_RATE", "MAV_*_FORWARD", "MAV_*_FLOW_CTRL",
    "MAV_*_RADIO_CTL", "MAV_*_UDP_PRT", "MAV_*_REMOTE_PRT", "MAV_*_BROADCAST", "MAV_SYS_ID",
    "MAV_COMP_ID", "MAV_ETH_EN",
    "SER_*",
    "*_CONFIG", "*_CFG",           # port assignments of drivers (GPS_1_CONFIG, SENS_TFMINI_CFG, ...)
    "SENS_EN_*",                   # driver enables
    "EKF2_HGT_REF", "EKF2_*_DELAY", "EKF2_EN", "EKF2_MULTI_IMU", "EKF2_MULTI_MAG",
    "SYS_AUTOSTART", "SYS_AUTOCONFIG", "SYS_MC_EST_GROUP", "SYS_HITL", "SYS_USE_IO",
    "CA_*",
})


def is_reboot_required(name: str) -> bool:
    """True if ``name`` matches one of :data:`REBOOT_REQUIRED`."""
    return any(fnmatch.fnmatchcase(name, pat) for pat in REBOOT_REQUIRED)


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _same_value(expected: Value, actual: Value, ptype: int) -> bool:
    if ptype in (MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_REAL64):
        try:
            e, a = float(expected), float(actual)
            if ptype == MAV_PARAM_TYPE_REAL32:
                e, a = _f32(e), _f32(a)
        except (OverflowError, TypeError, ValueError):
            return False
        return math.isfinite(a) and math.isclose(e, a, rel_tol=1e-6, abs_tol=1e-12)
    try:
        return float(actual).is_integer() and int(actual) == int(expected)
    except (OverflowError, TypeError, ValueError):
        return False


def _fmt(v: Value | None) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        text = f"{v:.7g}"
        return text if any(c in text for c in ".eni") else text + ".0"   # keep floats looking float
    return str(v)


@dataclass(frozen=True)
class ParamDiff:
    """One parameter compared (check) or written and verified (apply).

    Attributes
    ----------
    name : str
    expected : int or float
        Value from the file.
    actual : int or float or None
        Value on the vehicle (after the write, for apply); ``None`` = missing on vehicle.
    type : int
        ``MAV_PARAM_TYPE`` from the file.
    ok : bool
        The vehicle holds the expected value with the expected type.
    reboot_required : bool
        PX4 applies this parameter only after a reboot (:data:`REBOOT_REQUIRED`).
    previous : int or float or None
        Apply only: value read before writing (``None`` for check, or when missing).
    note : str
        Why it is not ok (type mismatch, wrong echo, link error), or "" if nothing to add.
    """

    name: str
    expected: Value
    actual: Value | None
    type: int
    ok: bool
    reboot_required: bool
    previous: Value | None = None
    note: str = ""

    @property
    def missing(self) -> bool:
        """The vehicle did not answer for this name: it has no such parameter."""
        return self.actual is None

    @property
    def changed(self) -> bool:
        """Apply only: the write changed the vehicle's value."""
        return (self.previous is not None and self.actual is not None
                and not _same_value(self.previous, self.actual, self.type))


def _timeout_kw(timeout_s: float | None) -> dict[str, float]:
    return {} if timeout_s is None else {"timeout_s": float(timeout_s)}


async def _read(link: Any, name: str, retries: int, timeout_s: float | None = None
                ) -> tuple[Value, int] | None:
    """param_read with retries; None if every attempt timed out (= missing on vehicle)."""
    for attempt in range(max(1, retries)):
        try:
            value, ptype = await link.param_read(name, **_timeout_kw(timeout_s))
            return value, int(ptype)
        except LinkTimeout:
            log.debug("param_read %s: timeout (attempt %d)", name, attempt + 1)
    return None


def _missing_note(tries: int) -> str:
    return f"missing on vehicle (no PARAM_VALUE after {tries} request{'s' if tries != 1 else ''})"


def _type_note(e: ParamEntry, vtype: int) -> str:
    return (f"type mismatch: file {PARAM_TYPE_NAMES.get(e.type, e.type)}, vehicle "
            f"{PARAM_TYPE_NAMES.get(vtype, vtype)} (wrong firmware version or file?)")


async def check_params(link: Any, entries: Iterable[ParamEntry], *, retries: int = 1,
                       timeout_s: float | None = None) -> list[ParamDiff]:
    """Read every entry's parameter from the vehicle and compare; writes nothing.

    Parameters
    ----------
    link : AutopilotLink
        Anything with ``async param_read(name) -> (value, type)``.
    entries : iterable of ParamEntry
    retries : int
        ``param_read`` calls per parameter before it counts as missing (the real links already
        resend PARAM_REQUEST_READ themselves, so 1 is enough there).
    timeout_s : float, optional
        Passed to ``param_read`` (per request); default: the link's own.

    Returns
    -------
    list of ParamDiff
        In entry order; ``actual is None`` for parameters the vehicle does not have.

    Raises
    ------
    LinkError
        The link failed in another way than a timeout (propagated).
    """
    diffs: list[ParamDiff] = []
    for e in entries:
        reboot = is_reboot_required(e.name)
        got = await _read(link, e.name, retries, timeout_s)
        if got is None:
            diffs.append(ParamDiff(e.name, e.value, None, e.type, False, reboot,
                                   note=_missing_note(max(1, retries))))
            continue
        value, vtype = got
        if vtype != e.type:
            diffs.append(ParamDiff(e.name, e.value, value, e.type, False, reboot,
                                   note=_type_note(e, vtype)))
            continue
        ok = _same_value(e.value, value, e.type)
        diffs.append(ParamDiff(e.name, e.value, value, e.type, ok, reboot))
    return diffs


async def apply_params(link: Any, entries: Iterable[ParamEntry], retries: int = 3, *,
                       timeout_s: float | None = None) -> list[ParamDiff]:
    """Write the entries that differ (PARAM_SET via ``link.param_set``) and verify each echo.

    Per entry: read the current value (missing -> reported, not written; type differs -> reported,
    not written); equal -> left alone; else ``param_set``, repeated up to ``retries`` times while it
    times out, until the echoed value equals the expected one. A vehicle that answers with another
    value (refused or clamped; the pymavlink link raises LinkError for that) is not asked again; a
    final read decides whether a write whose echo was lost has landed. ``timeout_s`` is passed to
    ``param_read`` / ``param_set`` (default: the link's own).

    Nothing is saved or rebooted here: PX4 saves parameters set over MAVLink by itself; the ones
    with ``reboot_required`` take effect after the next reboot (see :func:`format_apply_summary`).

    Returns
    -------
    list of ParamDiff
        ``previous`` = value before, ``actual`` = echoed value after (or the unchanged value).

    Raises
    ------
    LinkError
        A non-timeout link failure while reading (writes retry on any LinkError).
    """
    retries = max(1, int(retries))
    diffs: list[ParamDiff] = []
    for e in entries:
        reboot = is_reboot_required(e.name)
        try:
            encode_param_float(e.value, e.type)  # refuse what cannot travel in param_value
        except ConfigError as exc:
            diffs.append(ParamDiff(e.name, e.value, None, e.type, False, reboot,
                                   note=f"not sent: {exc}"))
            continue
        got = await _read(link, e.name, 1, timeout_s)   # the links resend requests themselves
        if got is None:
            diffs.append(ParamDiff(e.name, e.value, None, e.type, False, reboot,
                                   note=_missing_note(1) + "; not written"))
            continue
        before, vtype = got
        if vtype != e.type:
            diffs.append(ParamDiff(e.name, e.value, before, e.type, False, reboot, previous=before,
                                   note=_type_note(e, vtype) + "; not written"))
            continue
        if _same_value(e.value, before, e.type):
            diffs.append(ParamDiff(e.name, e.value, before, e.type, True, reboot, previous=before))
            continue
        echo: Value | None = None
        note = ""
        for attempt in range(retries):
            try:
                echo = await link.param_set(e.name, e.value, e.type, **_timeout_kw(timeout_s))
            except LinkTimeout as exc:
                note = f"PARAM_SET failed after {attempt + 1} attempt(s): {exc}"
                log.debug("param_set %s attempt %d: %s", e.name, attempt + 1, exc)
                continue
            except LinkError as exc:  # the vehicle answered, but not with our value
                note = f"vehicle refused the value: {exc}"
                break
            if _same_value(e.value, echo, e.type):
                note = ""
                break
            note = f"vehicle echoed {_fmt(echo)} instead of {_fmt(e.value)}"
            break
        if note:
            # the write may have landed with its echo lost: read back once before calling it failed
            after = await _read(link, e.name, 1, timeout_s)
            if after is not None and after[1] == e.type and _same_value(e.value, after[0], e.type):
                echo, note = after[0], ""
        ok = echo is not None and not note
        actual = echo if echo is not None else before
        diffs.append(ParamDiff(e.name, e.value, actual, e.type, ok, reboot, previous=before,
                               note=note))
        if ok:
            log.info("set %s: %s -> %s", e.name, _fmt(before), _fmt(echo))
    return diffs


def _status(d: ParamDiff) -> str:
    if d.missing:
        return "MISSING on vehicle"
    if not d.ok:
        return d.note or "DIFFERENT"
    if d.changed:
        return f"changed (was {_fmt(d.previous)})"
    return "ok"


def format_diff_table(diffs: Sequence[ParamDiff]) -> str:
    """Plain-text table ``NAME  EXPECTED  VEHICLE  REBOOT  STATUS`` plus a one-line summary."""
    head = ("NAME", "EXPECTED", "VEHICLE", "REBOOT", "STATUS")
    rows = [(d.name, _fmt(d.expected), _fmt(d.actual), "yes" if d.reboot_required else "",
             _status(d)) for d in diffs]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(4)]
    lines = []
    for r in [head, *rows]:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + "  " + r[4])
    n_missing = sum(d.missing for d in diffs)
    n_bad = sum((not d.ok) and not d.missing for d in diffs)
    n_ok = sum(d.ok for d in diffs)
    lines.append(f"{len(diffs)} parameters: {n_ok} ok, {n_bad} different/failed, {n_missing} missing "
                 "on vehicle")
    return "\n".join(lines)


def format_apply_summary(diffs: Sequence[ParamDiff]) -> str:
    """What ``apply`` changed, what failed and which changes need a reboot (human text)."""
    changed = [d for d in diffs if d.ok and d.changed]
    unchanged = [d for d in diffs if d.ok and not d.changed]
    failed = [d for d in diffs if not d.ok]
    reboot = [d.name for d in changed if d.reboot_required]
    out = [f"changed {len(changed)}: " + (", ".join(f"{d.name} {_fmt(d.previous)} -> {_fmt(d.actual)}"
                                                   for d in changed) or "none"),
           f"already set {len(unchanged)}"]
    if failed:
        out.append(f"FAILED {len(failed)}: " + "; ".join(f"{d.name} ({_status(d)})" for d in failed))
    if reboot:
        out.append("REBOOT the vehicle for these to take effect: " + ", ".join(reboot))
    else:
        out.append("no reboot needed")
    return "\n".join(out)


# --------------------------------------------------------------------------- preflight


@dataclass(frozen=True)
class SafetyRequirement:
    """A parameter value ``companion fly`` insists on before take-off.

    ``check(value) -> bool``; ``fix`` is the human instruction printed when it fails.
    """

    name: str
    check: Callable[[Value], bool]
    fix: str
    what: str = ""   # the rule in words, for the message


def _is_int(v: Value, *allowed: int) -> bool:
    try:
        return float(v).is_integer() and int(v) in allowed
    except (OverflowError, TypeError, ValueError):
        return False


def _in_range(v: Value, lo_open: float, hi: float) -> bool:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return False
    return math.isfinite(f) and lo_open < f <= hi * (1 + 1e-6)


_FS = "firmware_params/offboard_failsafe.params"
_LINK = "firmware_params/companion_link.params"
_LAND = "firmware_params/land_detector.params"

#: Requirements that do not depend on the companion's configuration.
SAFETY_REQUIREMENTS: tuple[SafetyRequirement, ...] = (
    SafetyRequirement(
        "COM_OF_LOSS_T", lambda v: _in_range(v, 0.0, 1.0),
        f"set COM_OF_LOSS_T to 0.5 ({_FS}); 0 or > 1 s keeps a stale rate setpoint too long",
        "offboard-loss timeout must be in (0, 1.0] s"),
    SafetyRequirement(
        "COM_OBL_RC_ACT", lambda v: _is_int(v, 4, 5),
        f"set COM_OBL_RC_ACT to 4 = Land ({_FS}); 0/1/2 need a pilot on the sticks, 3 climbs to the "
        "RTL altitude, 6/7 drop the vehicle",
        "offboard-loss action must be 4 (Land) or 5 (Hold)"),
    SafetyRequirement(
        "MAV_FWDEXTSP", lambda v: _is_int(v, 1),
        f"set MAV_FWDEXTSP to 1 ({_LINK}); with 0 PX4 ignores SET_ATTITUDE_TARGET",
        "external setpoints must be forwarded (1)"),
    SafetyRequirement(
        "COM_DISARM_LAND", lambda v: _in_range(v, 0.0, math.inf),
        f"set COM_DISARM_LAND to 1.0 ({_LAND}); <= 0 never auto-disarms after touchdown",
        "auto-disarm after landing must be enabled (> 0 s)"),
)

#: Rate-loop gains the controller's first-order lag tau was identified with (roll and pitch).
RATE_GAIN_NAMES: tuple[str, ...] = tuple(
    f"MC_{ax}RATE_{g}" for ax in ("ROLL", "PITCH") for g in ("P", "I", "D", "K"))

#: PX4 v1.14 - v1.16 defaults (mc_rate_control_params), = firmware_params/rate_gains_paper_quad.params.
PX4_DEFAULT_RATE_GAINS: Mapping[str, float] = {
    "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003, "MC_ROLLRATE_K": 1.0,
    "MC_PITCHRATE_P": 0.15, "MC_PITCHRATE_I": 0.2, "MC_PITCHRATE_D": 0.003, "MC_PITCHRATE_K": 1.0,
}

HOVER_THRUST_TOLERANCE = 0.1      # |MPC_THR_HOVER - companion hover thrust|, normalised thrust
RATE_GAIN_REL_TOLERANCE = 0.10    # relative, for the rate gains (and any other expected value)


def expected_for_preflight(hover_thrust_norm: float,
                           rate_gains: Mapping[str, float] | None = None) -> dict[str, float]:
    """The ``expected`` dict for :func:`preflight_param_check` from the companion's configuration.

    Parameters
    ----------
    hover_thrust_norm : float
        The hover thrust the controller uses (0..1), checked against MPC_THR_HOVER.
    rate_gains : mapping, optional
        MC_ROLLRATE_P/I/D/K, MC_PITCHRATE_P/I/D/K the controller's tau was identified with;
        default :data:`PX4_DEFAULT_RATE_GAINS`.
    """
    out = {"MPC_THR_HOVER": float(hover_thrust_norm)}
    out.update({k: float(v) for k, v in (rate_gains or PX4_DEFAULT_RATE_GAINS).items()})
    return out


def expected_requirements(expected: Mapping[str, float]) -> tuple[SafetyRequirement, ...]:
    """Requirements built from the companion's configuration.

    ``expected`` must hold ``MPC_THR_HOVER`` (checked to ±:data:`HOVER_THRUST_TOLERANCE`) and all of
    :data:`RATE_GAIN_NAMES` (each within :data:`RATE_GAIN_REL_TOLERANCE` relative); any other name is
    checked within the relative tolerance too.

    Raises
    ------
    ConfigError
        A required name is missing or a value is not finite.
    """
    missing = [n for n in ("MPC_THR_HOVER", *RATE_GAIN_NAMES) if n not in expected]
    if missing:
        raise ConfigError("preflight expected values missing: " + ", ".join(missing)
                          + " (the controller's hover thrust and the rate gains its tau assumes)")
    reqs: list[SafetyRequirement] = []
    for name, exp in expected.items():
        exp = float(exp)
        if not math.isfinite(exp):
            raise ConfigError(f"preflight expected {name} = {exp!r}: must be finite")
        if name == "MPC_THR_HOVER":
            tol = HOVER_THRUST_TOLERANCE
            reqs.append(SafetyRequirement(
                name, (lambda e: lambda v: _close_abs(v, e, tol))(exp),
                f"set MPC_THR_HOVER to {exp:.3g} ({_LAND}), or fix the companion's hover thrust: PX4's "
                "land detector and its Land/Hold failsafe start from MPC_THR_HOVER",
                f"must be within ±{tol:g} of the companion's hover thrust {exp:.3g}"))
        else:
            tol = RATE_GAIN_REL_TOLERANCE
            reqs.append(SafetyRequirement(
                name, (lambda e: lambda v: _close_rel(v, e, tol))(exp),
                f"set {name} to {exp:.4g} (firmware_params/rate_gains_paper_quad.params), or "
                "re-identify the controller's rate-loop lag tau for the new gains",
                f"must be within {tol:.0%} of {exp:.4g} (the gains the controller's tau assumes)"))
    return tuple(reqs)


def _close_abs(v: Value, e: float, tol: float) -> bool:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return False
    return math.isfinite(f) and abs(f - e) <= tol + 1e-6


def _close_rel(v: Value, e: float, tol: float) -> bool:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return False
    return math.isfinite(f) and abs(f - e) <= tol * abs(e) * (1 + 1e-6) + 1e-9


async def preflight_param_check(link: Any, expected: Mapping[str, float], *, retries: int = 1,
                                timeout_s: float | None = None) -> list[str]:
    """Check :data:`SAFETY_REQUIREMENTS` and :func:`expected_requirements` on the vehicle.

    Parameters
    ----------
    link : AutopilotLink
    expected : mapping
        See :func:`expected_for_preflight` (``MPC_THR_HOVER`` + the 8 roll/pitch rate gains).
    retries : int
        ``param_read`` calls per parameter before it counts as missing.
    timeout_s : float, optional
        Passed to ``param_read``; default: the link's own.

    Returns
    -------
    list of str
        One message per failed requirement naming the parameter, its value and the fix; empty = ok.
        A parameter the vehicle does not have is a failure, not a skip.

    Raises
    ------
    ConfigError
        ``expected`` is incomplete.
    LinkError
        Non-timeout link failure.
    """
    problems: list[str] = []
    for req in (*SAFETY_REQUIREMENTS, *expected_requirements(expected)):
        got = await _read(link, req.name, retries, timeout_s)
        if got is None:
            problems.append(f"{req.name}: {_missing_note(max(1, retries))}; {req.what}. Fix: {req.fix}")
            continue
        value, _ = got
        if not req.check(value):
            problems.append(f"{req.name} = {_fmt(value)} on the vehicle: {req.what}. Fix: {req.fix}")
    return problems
