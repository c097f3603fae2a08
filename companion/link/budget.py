"""Link budget: the bytes per second each direction of the autopilot link must carry, against what it can.

Pure functions, no I/O. Before the companion streams, :func:`plan_budget` adds up

- companion -> PX4: SET_ATTITUDE_TARGET at the loop rate and our HEARTBEAT (1 Hz);
- PX4 -> companion: the streams we request (SET_MESSAGE_INTERVAL) plus PX4's own default streams of
  an Onboard link (``MAV_x_MODE`` 2) that we leave alone,

each frame at its worst-case MAVLink 2 size (:func:`mavcommon.frames.frame_bytes`), against the
serial line (baud / 10 bytes/s each way, 8N1) and PX4's send budget ``MAV_x_RATE`` (0: baud / 20,
half the line, as ``Mavlink::task_main`` in PX4-Autopilot's src/modules/mavlink/mavlink_main.cpp
sets it). PX4 does not refuse more: ``Mavlink::update_rate_mult()`` slows every variable-rate
stream by ``(MAV_x_RATE - const-rate streams) / requested``, and ``send_start()`` drops a frame
that does not fit the UART's TX buffer. So the plan keeps the sum within ``margin`` of the budget:

1. the wanted rates (``[link] *_hz``) if they fit;
2. else PX4's default streams the controller does not read switched off;
3. else the needed streams lowered towards their minimum rates (:func:`stream_needs`);
4. else a refusal with a one-line reason (a lower ``loop.rate_hz`` or a faster link).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mavcommon.frames import frame_bytes, line_bytes_s

__all__ = ["PX4_ONBOARD_DEFAULT_HZ", "StreamNeed", "LinkLimits", "BudgetRow", "LinkBudget",
           "stream_needs", "plan_budget", "link_limits", "budget_for_config"]

# message ids (MAVLink common)
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, GPS_RAW_INT, SCALED_PRESSURE = 0, 1, 2, 24, 29
ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 30, 31, 32, 33
SERVO_OUTPUT_RAW, RC_CHANNELS, VFR_HUD, SET_ATTITUDE_TARGET, ATTITUDE_TARGET = 36, 65, 74, 82, 83
HIGHRES_IMU, TIMESYNC, DISTANCE_SENSOR, ALTITUDE, BATTERY_STATUS = 105, 111, 132, 141, 147
HOME_POSITION, EXTENDED_SYS_STATE, ESTIMATOR_STATUS, WIND_COV, VIBRATION, ODOMETRY = (
    242, 245, 230, 231, 241, 331)

#: PX4's default streams on an Onboard link (``configure_streams_to_default()``, case
#: MAVLINK_MODE_ONBOARD, mavlink_main.cpp), Hz: those whose uORB topics a quadrotor with GPS,
#: rangefinder and RC publishes (a stream without data sends nothing). HEARTBEAT is PX4's only
#: constant-rate stream here: ``update_rate_mult()`` never slows it and SET_MESSAGE_INTERVAL
#: cannot switch it off.
PX4_ONBOARD_DEFAULT_HZ: dict[int, float] = {
    HEARTBEAT: 1.0, SYS_STATUS: 5.0, SYSTEM_TIME: 1.0, GPS_RAW_INT: 5.0, SCALED_PRESSURE: 1.0,
    ATTITUDE: 100.0, ATTITUDE_QUATERNION: 50.0, LOCAL_POSITION_NED: 30.0, GLOBAL_POSITION_INT: 50.0,
    SERVO_OUTPUT_RAW: 10.0, RC_CHANNELS: 20.0, VFR_HUD: 10.0, ATTITUDE_TARGET: 10.0,
    HIGHRES_IMU: 50.0, TIMESYNC: 10.0, DISTANCE_SENSOR: 10.0, ALTITUDE: 10.0, BATTERY_STATUS: 0.5,
    HOME_POSITION: 0.5, EXTENDED_SYS_STATE: 5.0, ESTIMATOR_STATUS: 1.0, WIND_COV: 10.0,
    VIBRATION: 0.5, ODOMETRY: 30.0,
}
_CONST_RATE = frozenset({HEARTBEAT})
#: PX4 defaults slowed down rather than switched off when the plan trims the link (the full mission
#: reads GLOBAL_POSITION_INT once for its DO_REPOSITION target)
_KEEP_AT_HZ = {GLOBAL_POSITION_INT: 1.0}
_MIN_LOOP_HZ = 20.0  # loop.rate_hz's lower bound
_NAMES = {
    HEARTBEAT: "HEARTBEAT", SYS_STATUS: "SYS_STATUS", SYSTEM_TIME: "SYSTEM_TIME",
    GPS_RAW_INT: "GPS_RAW_INT", SCALED_PRESSURE: "SCALED_PRESSURE", ATTITUDE: "ATTITUDE",
    ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION", LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT", SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW",
    RC_CHANNELS: "RC_CHANNELS", VFR_HUD: "VFR_HUD", SET_ATTITUDE_TARGET: "SET_ATTITUDE_TARGET",
    ATTITUDE_TARGET: "ATTITUDE_TARGET", HIGHRES_IMU: "HIGHRES_IMU", TIMESYNC: "TIMESYNC",
    DISTANCE_SENSOR: "DISTANCE_SENSOR", ALTITUDE: "ALTITUDE", BATTERY_STATUS: "BATTERY_STATUS",
    HOME_POSITION: "HOME_POSITION", EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
    ESTIMATOR_STATUS: "ESTIMATOR_STATUS", WIND_COV: "WIND_COV", VIBRATION: "VIBRATION",
    ODOMETRY: "ODOMETRY",
}

#: largest phase lag (rad) a held measurement may add at the fastest pole it feeds (see stream_needs)
HOLD_PHASE_RAD = 0.1
#: samples per period of the height channel's fastest pole for the filtered measurements
FUSED_SAMPLES_PER_PERIOD = 5.0


def _name(msg_id: int) -> str:
    return _NAMES.get(msg_id, f"msg{msg_id}")


@dataclass(frozen=True, slots=True)
class StreamNeed:
    """A stream the companion reads: the rate it asks for, the lowest rate that still flies, and why."""

    msg_id: int
    want_hz: float
    min_hz: float
    why: str

    @property
    def name(self) -> str:
        return _name(self.msg_id)


@dataclass(frozen=True, slots=True)
class LinkLimits:
    """One link's capacity. ``baud`` 0: no limit (UDP unless configured)."""

    baud: int = 0
    mav_rate_bytes_s: float = 0.0   # PX4 MAV_x_RATE; 0: baud / 20
    signed: bool = False
    margin: float = 0.8             # fraction of each budget the plan may fill

    @property
    def limited(self) -> bool:
        return self.baud > 0

    @property
    def line_bytes_s(self) -> float:
        return line_bytes_s(self.baud) if self.baud > 0 else math.inf

    @property
    def px4_tx_bytes_s(self) -> float:
        """PX4's send budget: MAV_x_RATE (0: baud / 20), never more than the line carries."""
        if self.baud <= 0:
            return math.inf
        rate = self.mav_rate_bytes_s if self.mav_rate_bytes_s > 0 else self.baud / 20.0
        return min(rate, self.line_bytes_s)


@dataclass(frozen=True, slots=True)
class BudgetRow:
    direction: str      # "up" (companion -> PX4) or "down" (PX4 -> companion)
    name: str
    msg_id: int
    hz: float
    frame_bytes: int
    note: str = ""

    @property
    def bytes_s(self) -> float:
        return self.hz * self.frame_bytes


@dataclass(frozen=True)
class LinkBudget:
    """The plan: ``ok`` (or ``reason``), the rates to request, and the bytes/s of each direction."""

    ok: bool
    reason: str
    limits: LinkLimits
    mode: str                               # "as configured" | "unneeded PX4 streams off" | "reduced rates" | "refused"
    stream_rates: dict[int, float]          # msg id -> Hz to request (0: switch off)
    rows: tuple[BudgetRow, ...] = field(default_factory=tuple)

    def bytes_s(self, direction: str) -> float:
        return sum(r.bytes_s for r in self.rows if r.direction == direction)

    def limit_bytes_s(self, direction: str) -> float:
        """The line (companion -> PX4, "up") or PX4's send budget ("down"), bytes/s."""
        return self.limits.line_bytes_s if direction == "up" else self.limits.px4_tx_bytes_s

    def summary(self) -> str:
        """One line: the link, each direction's use of its budget, and the plan."""
        lim = self.limits
        link = f"{lim.baud} baud" if lim.limited else "no byte limit"
        up, down = self.bytes_s("up"), self.bytes_s("down")

        def part(label: str, used: float, cap: float) -> str:
            if math.isinf(cap):
                return f"{label} {used:.0f} B/s"
            return f"{label} {used:.0f}/{cap:.0f} B/s ({100 * used / cap:.0f}%)"
        text = (f"link budget ({link}): {part('companion->PX4', up, self.limit_bytes_s('up'))}, "
                f"{part('PX4->companion', down, self.limit_bytes_s('down'))}; {self.mode}")
        if not self.ok:
            text += f": {self.reason}"
        else:
            att = self.stream_rates.get(ATTITUDE)
            if att is not None:
                text += (f" (ATTITUDE {att:.0f} Hz, LOCAL_POSITION_NED {self.stream_rates.get(LOCAL_POSITION_NED, 0):.0f},"
                         f" DISTANCE_SENSOR {self.stream_rates.get(DISTANCE_SENSOR, 0):.0f},"
                         f" HIGHRES_IMU {self.stream_rates.get(HIGHRES_IMU, 0):.0f})")
        return text

    def table(self) -> str:
        """The rows as a fixed-width text table (what ``companion report`` shows)."""
        lines = [f"{'dir':4} {'message':22} {'Hz':>7} {'bytes':>5} {'B/s':>8}  note"]
        for r in self.rows:
            lines.append(f"{r.direction:4} {r.name:22} {r.hz:7.1f} {r.frame_bytes:5d} {r.bytes_s:8.0f}  {r.note}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        lim = self.limits

        def fin(x: float) -> float | None:
            return None if math.isinf(x) else round(x, 1)
        return {
            "ok": self.ok, "reason": self.reason, "mode": self.mode, "baud": lim.baud,
            "mav_rate_bytes_s": lim.mav_rate_bytes_s, "signed": lim.signed, "margin": lim.margin,
            "up_bytes_s": round(self.bytes_s("up"), 1), "up_limit_bytes_s": fin(self.limit_bytes_s("up")),
            "down_bytes_s": round(self.bytes_s("down"), 1),
            "down_limit_bytes_s": fin(self.limit_bytes_s("down")),
            "stream_rates_hz": {_name(k): v for k, v in sorted(self.stream_rates.items())},
            "rows": [{"dir": r.direction, "name": r.name, "hz": r.hz, "frame_bytes": r.frame_bytes,
                      "bytes_s": round(r.bytes_s, 1), "note": r.note} for r in self.rows],
            "summary": self.summary(),
        }


def _fastest_rad_s(channel: Any) -> float:
    """Fastest closed-loop frequency of a controller channel: its observer poles and RC filter, rad/s."""
    rc = channel.rc_f_rad_s
    rcs = rc if isinstance(rc, tuple) else (rc,)
    return max([abs(p) for p in channel.obs_poles_rad_s] + [float(f) for f in rcs])


def stream_needs(cfg: Any) -> tuple[StreamNeed, ...]:
    """What the estimator, the observer and the RC need from PX4, from the controller in ``cfg``.

    - ATTITUDE (attitude + body rates) feeds the attitude channels' observer and RC every tick. A
      sample held for 1/f adds on average 1/(2f) of delay, a phase lag of w/(2f) at the fastest
      pole w; keeping it within HOLD_PHASE_RAD gives f >= w / (2 * HOLD_PHASE_RAD) (50 rad/s: 250
      Hz), never more than the loop rate (a second sample per tick is not used).
    - DISTANCE_SENSOR, HIGHRES_IMU and LOCAL_POSITION_NED go through the height Kalman filter, which
      predicts between samples; they need FUSED_SAMPLES_PER_PERIOD samples per period of the height
      channel's fastest pole (25 rad/s: 20 Hz). Position/velocity propagates the height between
      rangefinder samples, so it gets 1.5x that.
    - Every rate stays above 3 / ``failsafe.stale_telemetry_s`` so no gap trips the stale failsafe.
    """
    loop = float(cfg.loop.rate_hz)
    c = cfg.controller
    link = cfg.link
    w_att = max(_fastest_rad_s(c.roll), _fastest_rad_s(c.pitch))
    w_h = _fastest_rad_s(c.height)
    floor = 3.0 / cfg.failsafe.stale_telemetry_s
    att_min = max(floor, min(loop, math.ceil(w_att / (2.0 * HOLD_PHASE_RAD))))
    fused_min = math.ceil(FUSED_SAMPLES_PER_PERIOD * w_h / (2.0 * math.pi))
    pos_min = math.ceil(1.5 * fused_min)
    return (
        StreamNeed(ATTITUDE, max(link.attitude_hz, att_min), att_min,
                   f"attitude observer/RC at {w_att:.0f} rad/s, held-sample lag <= {HOLD_PHASE_RAD} rad"),
        StreamNeed(HIGHRES_IMU, max(link.imu_hz, fused_min), fused_min,
                   f"height filter prediction, {FUSED_SAMPLES_PER_PERIOD:g} samples per {w_h:.0f} rad/s period"),
        StreamNeed(LOCAL_POSITION_NED, max(link.position_hz, pos_min), pos_min,
                   "velocity propagates the height between rangefinder samples"),
        StreamNeed(DISTANCE_SENSOR, max(link.distance_hz, fused_min), fused_min,
                   f"height measurement, {FUSED_SAMPLES_PER_PERIOD:g} samples per {w_h:.0f} rad/s period"),
        StreamNeed(EXTENDED_SYS_STATE, 5.0, 1.0, "landed state (touchdown, auto-disarm)"),
        StreamNeed(ATTITUDE_QUATERNION, 0.0, 0.0, "off: duplicates ATTITUDE"),
    )


def _down_rows(rates: Mapping[int, float], signed: bool, notes: Mapping[int, str]) -> list[BudgetRow]:
    return [BudgetRow("down", _name(m), m, hz, frame_bytes(m, signed), notes.get(m, ""))
            for m, hz in sorted(rates.items()) if hz > 0]


def plan_budget(needs: tuple[StreamNeed, ...], loop_rate_hz: float, limits: LinkLimits,
                px4_defaults: Mapping[int, float] = PX4_ONBOARD_DEFAULT_HZ) -> LinkBudget:
    """The rates to request and the budget of both directions (see the module docstring)."""
    signed = limits.signed
    up_rows = (BudgetRow("up", _name(SET_ATTITUDE_TARGET), SET_ATTITUDE_TARGET, loop_rate_hz,
                         frame_bytes(SET_ATTITUDE_TARGET, signed), "at the loop rate"),
               BudgetRow("up", _name(HEARTBEAT), HEARTBEAT, 1.0, frame_bytes(HEARTBEAT, signed), "companion"))
    want = {n.msg_id: n.want_hz for n in needs}
    notes = {n.msg_id: "requested" if n.want_hz > 0 else "" for n in needs}
    for m in px4_defaults:
        notes.setdefault(m, "slowed: the full mission reads it" if m in _KEEP_AT_HZ else "PX4 default")

    def plan(requested: dict[int, float], others_off: bool) -> dict[int, float]:
        on_link = {m: (0.0 if others_off and m not in _CONST_RATE else hz) for m, hz in px4_defaults.items()}
        on_link.update(requested)
        return on_link

    def down_bytes(on_link: Mapping[int, float]) -> float:
        return sum(hz * frame_bytes(m, signed) for m, hz in on_link.items() if hz > 0)

    def result(ok: bool, reason: str, mode: str, on_link: dict[int, float], requested: dict[int, float]
               ) -> LinkBudget:
        rows = tuple(up_rows) + tuple(_down_rows(on_link, signed, notes))
        return LinkBudget(ok, reason, limits, mode, requested, rows)

    if not limits.limited:
        return result(True, "", "as configured", plan(want, False), dict(want))

    lo = {n.msg_id: n.min_hz for n in needs}
    off = {m: _KEEP_AT_HZ.get(m, 0.0) for m in px4_defaults if m not in _CONST_RATE and m not in want}
    up_cap = limits.margin * limits.line_bytes_s
    down_cap = limits.margin * limits.px4_tx_bytes_s

    def lerp(lam: float) -> dict[int, float]:
        return {m: lo[m] + lam * (want[m] - lo[m]) for m in want}

    def on_link_off(requested: dict[int, float]) -> dict[int, float]:
        return {**plan(requested, True), **off}

    up = sum(r.bytes_s for r in up_rows)
    b_lo = down_bytes(on_link_off(lerp(0.0)))
    if up > up_cap or b_lo > down_cap:
        reason = _refusal(up, up_cap, b_lo, down_cap, loop_rate_hz, lo, limits)
        return result(False, reason, "refused", on_link_off(lerp(0.0)), {**lerp(0.0), **off})

    on_link = plan(want, False)
    if down_bytes(on_link) <= down_cap:
        return result(True, "", "as configured", on_link, dict(want))
    # switch off (or slow down) what we do not read: ask for it explicitly
    requested = {**want, **off}
    on_link = on_link_off(want)
    b_hi = down_bytes(on_link)
    if b_hi <= down_cap:
        return result(True, "", "unneeded PX4 streams off", on_link, requested)
    lam = (down_cap - b_lo) / (b_hi - b_lo)   # bytes are linear in the rates
    rates = {m: max(lo[m], float(math.floor(hz)) if hz >= 1 else hz) for m, hz in lerp(lam).items()}
    return result(True, "", "reduced rates", on_link_off(rates), {**rates, **off})


def _refusal(up: float, up_cap: float, down_min: float, down_cap: float, loop_rate_hz: float,
             lo: Mapping[int, float], limits: LinkLimits) -> str:
    """One line: which direction does not fit, and the highest loop rate that would (if any)."""
    signed = limits.signed
    sp, att = frame_bytes(SET_ATTITUDE_TARGET, signed), frame_bytes(ATTITUDE, signed)
    # loop rate L: up = L*sp + heartbeat; down = (rest at their minimum) + min(L, ATTITUDE min)*att
    down_rest = down_min - lo.get(ATTITUDE, 0.0) * att
    l_up = (up_cap - frame_bytes(HEARTBEAT, signed)) / sp
    l_down = (down_cap - down_rest) / att
    max_loop = math.floor(min(l_up, l_down))
    if up > up_cap:
        what = (f"SET_ATTITUDE_TARGET at {loop_rate_hz:.0f} Hz needs {up:.0f} B/s companion->PX4 > "
                f"{up_cap:.0f} B/s ({limits.margin:.0%} of the {limits.baud} baud line)")
    else:
        mav = "MAV_x_RATE 0 = baud/20" if limits.mav_rate_bytes_s <= 0 else "MAV_x_RATE"
        what = (f"PX4->companion needs {down_min:.0f} B/s at the lowest rates that still land > "
                f"{down_cap:.0f} B/s ({limits.margin:.0%} of PX4's {limits.px4_tx_bytes_s:.0f} B/s, {mav})")
    if max_loop >= _MIN_LOOP_HZ:
        fix = f"lower loop.rate_hz to <= {max_loop} Hz (not flight-tested) or use a faster link (TELEM2 at 921600)"
    else:
        fix = "no loop rate fits: use a faster link (TELEM2 at 921600)"
    if limits.mav_rate_bytes_s <= 0 and up <= up_cap:
        fix += f", or raise MAV_x_RATE towards baud/10 = {limits.line_bytes_s:.0f} B/s"
    return f"{limits.baud} baud cannot carry a safe landing: {what}; {fix}"


def link_limits(url: str, cfg: Any, signed: bool = False) -> LinkLimits:
    """The limits of ``url``: a serial URL's baud, else ``link.budget_baud`` (0: no limit)."""
    from companion.link.transport import parse_url

    ep = parse_url(url)
    baud = ep.baudrate if ep.scheme == "serial" else int(cfg.link.budget_baud)
    return LinkLimits(baud=baud, mav_rate_bytes_s=float(cfg.link.mav_rate_bytes_s), signed=signed,
                      margin=float(cfg.link.budget_margin))


def budget_for_config(cfg: Any, url: str | None = None, signed: bool = False) -> LinkBudget:
    """:func:`plan_budget` for the app config ``cfg`` on ``url`` (default ``cfg.link.url``)."""
    return plan_budget(stream_needs(cfg), float(cfg.loop.rate_hz),
                       link_limits(url or cfg.link.url, cfg, signed))
