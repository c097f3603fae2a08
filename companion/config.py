"""Application configuration: TOML -> frozen dataclasses, validated once at start.

Every value is checked; an error names the key (``mission.settle_s``) and the allowed range.
``companion config --print-default`` prints the defaults as TOML.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.errors import ConfigError
from companion.estimation.estimator import EstimatorConfig
from companion.estimation.latency import LatencyConfig
from companion.estimation.survey import SurveyConfig
from companion.goaround import GoAroundConfig
from companion.identify.config import IdentifyConfig
from companion.touchdown import TouchdownConfig


def _check_range(section: str, obj: object, name: str, lo: float, hi: float,
                 lo_open: bool = False) -> None:
    v = getattr(obj, name)
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        lb = "(" if lo_open else "["
        raise ConfigError(f"{section}.{name} = {v!r}: allowed range {lb}{lo}, {hi}]")


@dataclass(frozen=True)
class LinkConfig:
    url: str = "udpin://0.0.0.0:14540"        # MAVSDK URL syntax
    backend: str = "pymavlink"                 # pymavlink | mavsdk
    sysid: int = 1                             # our MAVLink system id (same vehicle)
    compid: int = 191                          # MAV_COMP_ID_ONBOARD_COMPUTER
    attitude_hz: float = 250.0                 # requested stream rates
    position_hz: float = 100.0
    distance_hz: float = 50.0
    imu_hz: float = 50.0
    connect_timeout_s: float = 20.0
    heartbeat_timeout_s: float = 3.0           # no autopilot HEARTBEAT for this long = link lost
    require_signing: bool = True               # with --signing-key: drop unsigned/wrongly signed/replayed input
                                               # (PX4's unsigned whitelist excepted); False: accept, still sign
    lock_peer: bool = True                     # udpin + signing: talk only to the first validly signed sender
    budget_baud: int = 0                       # baud the link budget assumes for a non-serial URL (0: no limit; serial URLs: their own)
    mav_rate_bytes_s: float = 0.0              # PX4 MAV_x_RATE of that port, bytes/s (0: baud/20, as PX4)
    budget_margin: float = 0.8                 # fraction of each direction's bytes/s the streams may fill

    def __post_init__(self) -> None:
        if self.backend not in ("pymavlink", "mavsdk"):
            raise ConfigError(f"link.backend = {self.backend!r}: expected 'pymavlink' or 'mavsdk'")
        if "://" not in self.url:
            raise ConfigError(f"link.url = {self.url!r}: expected a URL such as udpin://0.0.0.0:14540")
        for n in ("sysid", "compid"):
            _check_range("link", self, n, 1, 255)
        for n in ("attitude_hz", "position_hz", "distance_hz", "imu_hz"):
            _check_range("link", self, n, 1.0, 1000.0)
        _check_range("link", self, "connect_timeout_s", 0.1, 600.0)
        _check_range("link", self, "heartbeat_timeout_s", 0.5, 30.0)
        _check_range("link", self, "budget_baud", 0, 20_000_000)
        _check_range("link", self, "mav_rate_bytes_s", 0.0, 10_000_000.0)
        _check_range("link", self, "budget_margin", 0.05, 1.0)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 250.0                     # control loop rate
    realtime_priority: int = 0                 # 1-98: SCHED_FIFO priority of the control thread (CAP_SYS_NICE); 0: normal
    gc_freeze: bool = True                     # freeze the startup heap before the loop (no long GC pauses in flight)

    def __post_init__(self) -> None:
        _check_range("loop", self, "rate_hz", 20.0, 1000.0)
        _check_range("loop", self, "realtime_priority", 0, 98)

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


@dataclass(frozen=True)
class SlopeConfig:
    roll_deg: float = 10.0                     # deg, slope inclination as the vehicle's landing attitude (yaw 0)
    pitch_deg: float = 0.0                     # deg; with source "auto" both are the prior (what the user
                                               # knows: inclinometer, map) the survey's estimate must be
                                               # within survey.prior_bound_deg of
    source: str = "given"                      # "given": land on roll_deg / pitch_deg as they are; "auto": fly
                                               # the [survey] pattern, fit the plane from the rangefinder(s) and
                                               # land on the estimate (`companion fly|demo --slope auto`)

    def __post_init__(self) -> None:
        # deg: +-45 is the SITL world's limit; the campaign's stress envelope goes to 35 deg
        _check_range("slope", self, "roll_deg", -45.0, 45.0)
        _check_range("slope", self, "pitch_deg", -45.0, 45.0)
        if self.source not in ("given", "auto"):
            raise ConfigError(f"slope.source = {self.source!r}: expected 'given' or 'auto'")


@dataclass(frozen=True)
class MissionConfig:
    prestream_s: float = 1.2                   # setpoints streamed before asking for OFFBOARD (PX4 needs > 1 s)
    settle_s: float = 2.0                      # hover in OFFBOARD before t0 (observer + RC warm-up)
    landing_duration_s: float = 4.0            # tf - t0
    min_start_height_m: float = 0.3            # takeover refused below this height
    max_start_height_m: float = 5.0
    max_start_tilt_deg: float = 10.0
    cut_thrust: float = 0.05                   # after touchdown (<= MPC_MANTHR_MIN + 0.01 for PX4's land detector)
    # gear down: ramp to cut_thrust over this time. 0 = step (the motors' own lag is the ramp). Physics: with
    # the body on the slope normal, friction holds the vehicle only once thrust T <= m g (cos θ - sin θ / μ)
    # (0.23 m g at 22°, μ 0.53): every ms of ramp above it accelerates it downhill at up to g sin θ. Measured on
    # 80 runs of the 1000-run campaign (40 slid, 40 ok): 0.05 s -> 0: slid 9 -> 17 of 40 ok, 37 -> 39 of 40 ok,
    # median slide 64 -> 32 mm, none worse (the 0.3 s ramp before lifted it off again: slid 25 mm at 10°)
    touchdown_hold_s: float = 0.0
    touchdown_timeout_hold_s: float = 0.5      # contact sensed after the planned touchdown came by timeout: the slower ramp
    touchdown_detect_m: float = 0.004          # from tf on: planned touchdown reached once height <= touchdown height + this
    touchdown_timeout_s: float = 0.5           # ... or this long after tf; then sink until contact is sensed ([touchdown])
    disarm_timeout_s: float = 6.0              # wait this long for PX4's auto-disarm, then disarm explicitly
    takeoff_height_m: float = 1.5              # full mission: AUTO_TAKEOFF to this height above the take-off point
    landing_point_ne_m: tuple[float, float] | None = None   # PX4 local NED; None: where the takeover happens
    reposition_tolerance_m: float = 0.15       # full mission: "above the landing point" within this
    offboard_ack_timeout_s: float = 2.0
    plan_lead_s: float = 0.25                  # the landing plan is solved this long before t0 (off the tick)
    max_plan_lead_s: float = 2.0               # s: a re-plan after a late solve may lead by at most this
    plan_worker: str = "process"               # real time: solve it in a worker "process", a "thread", or "inline"

    def __post_init__(self) -> None:
        _check_range("mission", self, "prestream_s", 1.0, 10.0)
        _check_range("mission", self, "plan_lead_s", 0.0, 2.0)
        _check_range("mission", self, "max_plan_lead_s", 0.0, 10.0)
        if self.plan_worker not in ("process", "thread", "inline"):
            raise ConfigError(f"mission.plan_worker = {self.plan_worker!r}: expected 'process', 'thread' or 'inline'")
        _check_range("mission", self, "settle_s", 0.0, 3600.0)
        _check_range("mission", self, "landing_duration_s", 0.5, 30.0)
        _check_range("mission", self, "min_start_height_m", 0.05, 10.0)
        _check_range("mission", self, "max_start_height_m", 0.1, 50.0)
        if self.max_start_height_m <= self.min_start_height_m:
            raise ConfigError("mission.max_start_height_m must be > mission.min_start_height_m")
        _check_range("mission", self, "max_start_tilt_deg", 0.5, 45.0)
        _check_range("mission", self, "cut_thrust", 0.0, 0.2)
        _check_range("mission", self, "touchdown_hold_s", 0.0, 5.0)
        _check_range("mission", self, "touchdown_timeout_hold_s", 0.0, 5.0)
        _check_range("mission", self, "touchdown_detect_m", 0.0, 0.2)
        _check_range("mission", self, "touchdown_timeout_s", 0.0, 5.0)
        _check_range("mission", self, "disarm_timeout_s", 0.5, 60.0)
        _check_range("mission", self, "takeoff_height_m", 0.3, 20.0)
        _check_range("mission", self, "reposition_tolerance_m", 0.01, 5.0)
        if self.landing_point_ne_m is not None and not all(math.isfinite(v) for v in self.landing_point_ne_m):
            raise ConfigError(f"mission.landing_point_ne_m = {self.landing_point_ne_m!r}: expected two finite numbers")
        _check_range("mission", self, "offboard_ack_timeout_s", 0.1, 10.0)


@dataclass(frozen=True)
class FailsafeConfig:
    stale_telemetry_s: float = 0.1             # no accepted attitude for this long (companion clock) -> abort
    max_height_error_m: float = 0.25           # |height - reference| during the landing -> abort
    max_attitude_error_deg: float = 15.0
    abort_action: str = "hold"                 # hold | land : which PX4 mode takes the vehicle on abort

    def __post_init__(self) -> None:
        _check_range("failsafe", self, "stale_telemetry_s", 0.01, 2.0)
        _check_range("failsafe", self, "max_height_error_m", 0.01, 5.0)
        _check_range("failsafe", self, "max_attitude_error_deg", 1.0, 90.0)
        if self.abort_action not in ("hold", "land"):
            raise ConfigError(f"failsafe.abort_action = {self.abort_action!r}: expected 'hold' or 'land'")


def _controller_default() -> Any:
    """Defaults for the paper airframe as the SITL flies it (hover thrust 0.549; PX4 rate-loop lags
    measured on the SITL's PX4-like rate controller with PX4's default MC_* gains)."""
    from companion.controller.config import VehicleParams, default_config
    vehicle = VehicleParams(mass_kg=1.6, hover_thrust_norm=0.549, arm_length_m=0.28,
                            inertia_kg_m2=(0.0387, 0.0351, 0.0563), rate_tau_s=(0.06, 0.06, 0.16))
    return default_config(vehicle)


@dataclass(frozen=True)
class GearConfig:
    """Landing gear as the controller and the leg-clearance planner see it (nominal vehicle)."""

    radius_m: float = 0.2                      # feet distance from the centre, horizontal
    height_m: float = 0.12                     # feet below the CoM along body z
    layout: str = "+"                          # '+': feet under the arms (front, right, back, left); 'x'

    def __post_init__(self) -> None:
        _check_range("gear", self, "radius_m", 0.02, 2.0)
        _check_range("gear", self, "height_m", 0.0, 1.0, lo_open=True)
        if self.layout not in ("+", "x"):
            raise ConfigError(f"gear.layout = {self.layout!r}: expected '+' or 'x'")


@dataclass(frozen=True)
class AppConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    slope: SlopeConfig = field(default_factory=SlopeConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    gear: GearConfig = field(default_factory=GearConfig)
    touchdown: TouchdownConfig = field(default_factory=TouchdownConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)   # online setpoint -> rate delay estimate
    controller: Any = field(default_factory=_controller_default)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)   # `companion identify` only
    survey: SurveyConfig = field(default_factory=SurveyConfig)   # slope survey (slope.source = "auto")
    goaround: GoAroundConfig = field(default_factory=GoAroundConfig)   # climb back and retry before the commit point

    def __post_init__(self) -> None:
        # one source of truth: the loop rate and the landing horizon are set in [loop] and
        # [mission]; the controller's copies follow them.
        c = self.controller
        if c.loop_rate_hz != self.loop.rate_hz or c.duration_s != self.mission.landing_duration_s:
            object.__setattr__(self, "controller", dataclasses.replace(
                c, loop_rate_hz=self.loop.rate_hz, duration_s=self.mission.landing_duration_s))


# --------------------------------------------------------------------------- loading
def _coerce(path: str, tp: Any, value: Any, base: Any = None) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {type(value).__name__}")
        return from_dict(tp, value, path, base=base)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        first: ConfigError | None = None
        for a in args:
            try:
                return _coerce(path, a, value, base)
            except ConfigError as exc:
                first = first or exc
        assert first is not None
        raise first
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} = {value!r}: expected a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} = {value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} = {value!r}: expected a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} = {value!r}: expected an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{path}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values instead of {len(value)}")
        return tuple(_coerce(f"{path}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    return value


def from_dict(cls: type, data: dict[str, Any], prefix: str = "", base: Any = None) -> Any:
    """Build dataclass ``cls`` from a TOML table; unknown keys and bad types raise ConfigError.

    Keys not in the table keep their values from ``base`` (default: ``cls()``, or for the
    controller section the application's controller defaults), so a file may give only what it
    changes.
    """
    if base is None:
        if cls.__name__ == "ControllerConfig":
            base = _controller_default()
        else:
            try:
                base = cls()
            except TypeError:
                base = None
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        where = prefix or "top level"
        raise ConfigError(f"unknown key(s) {', '.join(unknown)} in {where}; allowed: {', '.join(sorted(names))}")
    kwargs = {}
    for k, v in data.items():
        tp = hints[k]
        if tp is Any and k == "controller":
            from companion.controller.config import ControllerConfig
            tp = ControllerConfig
        sub_base = getattr(base, k, None) if base is not None else None
        kwargs[k] = _coerce(f"{prefix}.{k}" if prefix else k, tp, v, sub_base)
    try:
        if base is not None:
            return dataclasses.replace(base, **kwargs)
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from exc


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> AppConfig:
    """Read a TOML file (or the defaults) and apply ``section.key=value`` overrides."""
    data: dict[str, Any] = read_toml_file(path) if path is not None else {}
    for key, value in (overrides or {}).items():
        set_dotted(data, key, value)
    return from_dict(AppConfig, data)


def read_toml_file(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError (one line, naming the file) if it cannot be read."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {p} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p}: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {p}: not UTF-8 text") from None


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """``data["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way."""
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {key}: {part} is not a table")
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as a TOML value (bare words become strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        raise ValueError("None has no TOML form")
    return str(v)


def to_toml(cfg: AppConfig) -> str:
    """Serialise to TOML (round-trips through :func:`load_config`)."""
    out: list[str] = []

    def emit(table: dict[str, Any], name: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and v is not None}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        if scalars:
            out.append(f"[{name}]")
            out.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
            out.append("")
        for k, v in subs.items():
            emit(v, f"{name}.{k}")

    for k, v in to_dict(cfg).items():
        emit(v, k)
    return "\n".join(out)
