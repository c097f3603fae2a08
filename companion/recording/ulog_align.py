"""PX4's ULog beside the companion's MCAP: the ULog topics as arrays, and the clock alignment.

ULog timestamps are PX4 boot microseconds (hrt); the MCAP's log times are the companion's clock.
Every recorded MAVLink message that carries PX4's boot time (``ATTITUDE.time_boot_ms``,
``HIGHRES_IMU.time_usec``, ``TIMESYNC.ts1`` of PX4's requests, ...) gives a pair
``d = receive_time - boot_time = offset + latency`` with ``latency >= 0``, so the lower envelope of
``d`` is the offset (an upper bound of it, tight to the smallest one-way latency, which is well under
a millisecond on one host). PX4 SITL's clock does not run at the companion's rate (SIH lockstep
falls behind under CPU load, in steps), so the offset is not one constant: at each pair it is the
lowest ``d`` of the next short window of boot time, interpolated between pairs. The uncertainty is the jitter of
the window minima plus the resolution of the boot-time fields.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.recording.errors import ReplayError

__all__ = ["ULOG_TOPICS", "UlogData", "Alignment", "TruthTouchdown", "load_ulog", "fit_alignment",
           "alignment_pairs", "truth_touchdown", "quat_roll_pitch", "ULOG_MAGIC"]

ULOG_MAGIC = b"ULog\x01\x12\x35"
#: the topics the report reads (multi-instance 0); the ``*_groundtruth`` ones exist in SITL only
ULOG_TOPICS = ("vehicle_local_position", "vehicle_attitude", "vehicle_rates_setpoint",
               "vehicle_thrust_setpoint", "vehicle_angular_velocity", "vehicle_land_detected",
               "vehicle_status", "vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth",
               "vehicle_angular_velocity_groundtruth")
#: (MCAP topic, field, seconds per unit) of the received messages stamped with PX4 boot time
BOOT_TIME_FIELDS = (("/link/in/ATTITUDE", "time_boot_ms", 1e-3), ("/link/in/HIGHRES_IMU", "time_usec", 1e-6),
                    ("/link/in/LOCAL_POSITION_NED", "time_boot_ms", 1e-3),
                    ("/link/in/ODOMETRY", "time_usec", 1e-6), ("/link/in/SYSTEM_TIME", "time_boot_ms", 1e-3),
                    ("/link/in/TIMESYNC", "ts1", 1e-9))


@dataclass
class UlogData:
    """The needed ULog topics: topic -> field -> array; ``t_s`` is the timestamp in boot seconds."""

    path: Path
    topics: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    start_s: float = 0.0
    last_s: float = 0.0

    def has(self, topic: str, *names: str) -> bool:
        d = self.topics.get(topic)
        return d is not None and d["t_s"].size > 0 and all(n in d for n in names)

    def get(self, topic: str, name: str) -> tuple[np.ndarray, np.ndarray]:
        d = self.topics[topic]
        return d["t_s"], np.asarray(d[name], dtype=float)


def load_ulog(path: str | Path) -> UlogData:
    """Read :data:`ULOG_TOPICS` from a ULog file (a log cut short is read up to the cut).

    Raises
    ------
    ReplayError
        Missing or unreadable file, not a ULog, or none of the needed topics has data.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(ULOG_MAGIC))
    except FileNotFoundError:
        raise ReplayError(f"ULog file {p} not found") from None
    except IsADirectoryError:
        raise ReplayError(f"{p} is a directory, expected a PX4 .ulg file") from None
    except OSError as exc:
        raise ReplayError(f"cannot read ULog file {p}: {exc.strerror or exc}") from None
    if head != ULOG_MAGIC:
        raise ReplayError(f"{p} is not a PX4 ULog file (bad magic bytes)")
    try:
        from pyulog import ULog
        with open(p, "rb") as f:           # pyulog leaves a file it opened itself open on errors
            ulog = ULog(f, list(ULOG_TOPICS))
    except Exception as exc:  # noqa: BLE001 (pyulog raises many kinds on a damaged file)
        raise ReplayError(f"{p}: unreadable ULog ({type(exc).__name__}: {exc})") from None
    out = UlogData(path=p, start_s=ulog.start_timestamp * 1e-6, last_s=ulog.last_timestamp * 1e-6)
    for d in ulog.data_list:
        if d.multi_id != 0 or d.name in out.topics:
            continue
        arrays = {k: np.asarray(v) for k, v in d.data.items()}
        arrays["t_s"] = np.asarray(d.data["timestamp"], dtype=float) * 1e-6
        out.topics[d.name] = arrays
    if not any(v["t_s"].size for v in out.topics.values()):
        raise ReplayError(f"{p}: no data of {', '.join(ULOG_TOPICS[:3])}, ... (truncated or empty ULog)")
    return out


# ----------------------------------------------------------------------------- alignment
@dataclass(frozen=True)
class Alignment:
    """``companion_time = boot_time + offset(boot_time)``, offset interpolated between the knots (pairs)."""

    knots_boot_s: np.ndarray
    knots_offset_s: np.ndarray
    pairs: int
    uncertainty_s: float           # jitter of the window minima + boot-time field resolution
    latency_p50_s: float           # received - aligned: what the link + PX4's send path added
    latency_p99_s: float
    window_s: float

    def to_companion(self, boot_s: np.ndarray | float) -> np.ndarray:
        b = np.asarray(boot_s, dtype=float)
        return b + np.interp(b, self.knots_boot_s, self.knots_offset_s)

    def to_boot(self, companion_s: np.ndarray | float) -> np.ndarray:
        """The inverse (the mapped knots are non-decreasing since boot time advances)."""
        c = np.asarray(companion_s, dtype=float)
        return np.interp(c, self.knots_boot_s + self.knots_offset_s, self.knots_boot_s)

    @property
    def offset_first_s(self) -> float:
        return float(self.knots_offset_s[0])

    @property
    def offset_last_s(self) -> float:
        return float(self.knots_offset_s[-1])

    @property
    def px4_clock_lag_s(self) -> float:
        """How much PX4's clock fell behind the companion's over the overlap."""
        return self.offset_last_s - self.offset_first_s

    def to_dict(self) -> dict[str, Any]:
        return {"offset_first_s": self.offset_first_s, "offset_last_s": self.offset_last_s,
                "px4_clock_lag_s": self.px4_clock_lag_s, "uncertainty_s": self.uncertainty_s,
                "latency_p50_s": self.latency_p50_s, "latency_p99_s": self.latency_p99_s,
                "pairs": self.pairs, "knots": int(self.knots_boot_s.size), "window_s": self.window_s,
                "boot_first_s": float(self.knots_boot_s[0]), "boot_last_s": float(self.knots_boot_s[-1])}


def _forward_min(b: np.ndarray, d: np.ndarray, horizon_s: float) -> np.ndarray:
    """``out[i] = min(d[j] for b[i] <= b[j] <= b[i] + horizon_s)`` (b sorted), a monotone deque."""
    out = np.empty_like(d)
    q: deque[int] = deque()
    for i in range(b.size - 1, -1, -1):
        while q and d[q[-1]] >= d[i]:
            q.pop()
        q.append(i)
        while b[q[0]] > b[i] + horizon_s:
            q.popleft()
        out[i] = d[q[0]]
    return out


def fit_alignment(recv_s: np.ndarray, boot_s: np.ndarray, *, window_s: float = 0.25,
                  resolution_s: float = 1e-3) -> Alignment:
    """Offset of the companion's clock to PX4's boot clock from (receive time, boot time) pairs.

    The offset at a pair is the smallest ``recv - boot`` of the pairs up to ``window_s`` boot
    seconds later: latency is never negative and the offset does not shrink within a window (PX4's
    clock may stall, it does not run ahead), so a stall is a step right where it happens. The
    uncertainty is the robust jitter of the per-window minima plus ``resolution_s`` (the boot-time
    fields' resolution). Raises ValueError with fewer than 2 pairs.
    """
    recv = np.asarray(recv_s, dtype=float)
    boot = np.asarray(boot_s, dtype=float)
    ok = np.isfinite(recv) & np.isfinite(boot)
    recv, boot = recv[ok], boot[ok]
    if recv.size < 2:
        raise ValueError("fewer than 2 boot-time pairs to align the clocks")
    order = np.lexsort((recv - boot, boot))
    recv, boot = recv[order], boot[order]
    d = recv - boot
    first = np.r_[True, boot[1:] != boot[:-1]]          # one knot per boot time: its smallest d
    kb, kd = boot[first], d[first]
    env = _forward_min(kb, kd, window_s)
    lat = recv - (boot + np.interp(boot, kb, env))
    k = np.floor((kb - kb[0]) / window_s).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    steps = np.diff(np.minimum.reduceat(kd, starts))
    jitter = 1.4826 * float(np.median(np.abs(steps - np.median(steps)))) if steps.size else 0.0
    return Alignment(knots_boot_s=kb, knots_offset_s=env, pairs=int(d.size),
                     uncertainty_s=jitter + resolution_s,
                     latency_p50_s=float(np.percentile(lat, 50)), latency_p99_s=float(np.percentile(lat, 99)),
                     window_s=window_s)


def alignment_pairs(messages: Any, samples: Any = ()) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(receive s, boot s, pairs per source) from ``messages(topic) -> [(log_time_ns, fields)]``
    and ``samples``: ``(t_ns, sample)`` of the core's inputs (``sample.t_boot_s``, received at ``t_ns``).

    Sources: :data:`BOOT_TIME_FIELDS` (of TIMESYNC only PX4's requests, ``tc1 == 0``: ``ts1`` is its
    clock), the core's samples, and ``/estimate.t_boot_s`` at its tick (the newest sample it used,
    received before the tick). Every one is a sample stamped no later than it was received.
    """
    recv: list[float] = []
    boot: list[float] = []
    used: dict[str, int] = {}

    def add(source: str, t_ns: int, v: Any, scale: float = 1.0) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            recv.append(t_ns * 1e-9)
            boot.append(v * scale)
            used[source] = used.get(source, 0) + 1

    for topic, name, scale in BOOT_TIME_FIELDS:
        for t_ns, m in messages(topic):
            if not topic.endswith("TIMESYNC") or m.get("tc1") == 0:
                add(topic, t_ns, m.get(name), scale)
    for t_ns, smp in samples:
        add("/core/sample", t_ns, getattr(smp, "t_boot_s", None))
    for t_ns, m in messages("/estimate"):
        add("/estimate", t_ns, m.get("t_boot_s"))
    return np.asarray(recv), np.asarray(boot), used


# ----------------------------------------------------------------------------- ground truth
def quat_roll_pitch(q0: np.ndarray, q1: np.ndarray, q2: np.ndarray, q3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad) of PX4 quaternions (w, x, y, z; body FRD to NED)."""
    roll = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    pitch = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    return roll, pitch


@dataclass(frozen=True)
class TruthTouchdown:
    """PX4 ground truth at the first ground contact after a reference time."""

    t_boot_s: float
    v_down_m_s: float
    tilt_mrad: float
    drift_m: float


def truth_touchdown(u: UlogData, t_ref_boot_s: float) -> TruthTouchdown | None:
    """First ground-truth sample after ``t_ref_boot_s`` within 2 cm of the final resting height;
    speed: the largest downward speed in the 50 ms before it; tilt: body z vs world z; drift:
    horizontal distance from the position at ``t_ref_boot_s``. None without ground truth."""
    lp, att = "vehicle_local_position_groundtruth", "vehicle_attitude_groundtruth"
    if not (u.has(lp, "x", "y", "z", "vz") and u.has(att, "q[0]", "q[1]", "q[2]", "q[3]")):
        return None
    t, z = u.get(lp, "z")
    _, vz = u.get(lp, "vz")
    _, x = u.get(lp, "x")
    _, y = u.get(lp, "y")
    rest = float(np.median(z[-20:]))
    idx = np.flatnonzero((t >= t_ref_boot_s) & (z >= rest - 0.02))
    if idx.size == 0:
        return None
    i, i0 = int(idx[0]), min(int(np.searchsorted(t, t_ref_boot_s)), t.size - 1)
    win = (t >= t[i] - 0.05) & (t <= t[i])
    ta = u.topics[att]["t_s"]
    j = min(int(np.searchsorted(ta, t[i])), ta.size - 1)
    qx, qy = float(u.topics[att]["q[1]"][j]), float(u.topics[att]["q[2]"][j])
    tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy)))) * 1e3
    return TruthTouchdown(t_boot_s=float(t[i]), v_down_m_s=float(np.max(vz[win])), tilt_mrad=tilt,
                          drift_m=float(math.hypot(x[i] - x[i0], y[i] - y[i0])))
