"""The campaign's envelope (TOML) and the seeded draw of one run's conditions.

An envelope file has two tables (see ``envelope.toml`` beside this module, the defaults):

* ``[run]``: ``max_sim_s`` -- simulated-time limit of one landing; ``vehicle`` (optional) -- the
  SITL's airframe, a vehicle file (:mod:`sitl.vehicle_file`; a relative path is relative to the
  envelope file) or a shipped example's name (``sih_quadx``); without it the paper's airframe. The
  factors multiply that vehicle's values, and the companion is told that vehicle
  (:mod:`harness.vehicles`);
* ``[conditions]``: ``name = [low, high]`` (uniform on the closed range) or ``name = value``
  (fixed), for every name in :data:`CONDITIONS`; a name left out keeps its default range.

The slope is drawn one of two ways (never both in one file):

* ``slope_inclination_deg`` + ``slope_azimuth_deg`` (the defaults): the angle of the patch's normal
  to the vertical and the fall-line (downhill) direction, 0 = north, 90 = east;
  ``slope_roll_deg`` / ``slope_pitch_deg`` are then derived (:func:`roll_pitch_from_inclination`);
* ``slope_roll_deg`` + ``slope_pitch_deg`` (the names of the first envelope, still read): the
  patch as a vehicle attitude, inclination and azimuth derived. A file that uses these names gets
  the first envelope's values for what it leaves out of the slope pair (0-30 deg) and
  ``friction_mu = 0.6`` (the SITL's fixed value then) unless it sets it, so an old file draws what
  it drew.

Shipped envelopes, by name instead of a path (:func:`load_envelope`): ``default`` (this
directory's ``envelope.toml``) and ``stress`` (``envelope_stress.toml``: the first envelope's
ranges with inclinations to 35 deg, friction on both sides of the slope, latency to 60 ms; for
finding the edge).

Determinism. Run ``index`` of a campaign with seed ``seed`` draws condition ``name`` from its own
generator, ``numpy.random.default_rng(SeedSequence([seed, index, crc32(name)]))``, and the
simulation's own seed (disturbances, sensor noise) from ``SeedSequence([seed, index])``. So the
conditions depend only on ``(seed, index, envelope)``; fixing or re-ranging one condition (a
``--sweep``) leaves every other draw unchanged (common random numbers).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import ConfigError
from sitl.vehicle_file import is_path_spec, load_vehicle

DEFAULT_ENVELOPE_NAME = "envelope.toml"
# shipped envelopes a user can name instead of giving a path (``--envelope stress``)
SHIPPED_ENVELOPES = {"default": DEFAULT_ENVELOPE_NAME, "stress": "envelope_stress.toml"}

SLOPE_ANGLES = ("slope_inclination_deg", "slope_azimuth_deg")   # the slope drawn as angle + fall line
SLOPE_ROLL_PITCH = ("slope_roll_deg", "slope_pitch_deg")        # ... or as a vehicle attitude (old names)
# what a file with the old slope names gets for the old-style keys it leaves out (the first envelope)
LEGACY_DEFAULTS: dict[str, tuple[float, float]] = {
    "slope_roll_deg": (0.0, 30.0),      # deg, first envelope
    "slope_pitch_deg": (0.0, 30.0),     # deg, first envelope
    "friction_mu": (0.6, 0.6),          # -, the SITL's fixed foot friction before it was a condition
}

# name -> (hard lower limit, hard upper limit): what the SITL and the companion accept at all.
CONDITIONS: dict[str, tuple[float, float]] = {
    "slope_inclination_deg": (0.0, 45.0),   # deg (sitl.world SLOPE_LIMIT_DEG)
    "slope_azimuth_deg": (-360.0, 720.0),   # deg
    "slope_roll_deg": (-45.0, 45.0),        # deg (companion SlopeConfig / sitl.world limit)
    "slope_pitch_deg": (-45.0, 45.0),       # deg
    "friction_mu": (0.05, 2.0),             # - (foot-surface Coulomb coefficient)
    "mass_factor": (0.2, 5.0),              # -
    "inertia_x_factor": (0.2, 5.0),         # -
    "inertia_y_factor": (0.2, 5.0),         # -
    "inertia_z_factor": (0.2, 5.0),         # -
    "thrust_coeff_factor": (0.2, 5.0),      # -
    "com_offset_m": (0.0, 0.1),             # m
    "com_offset_dir_deg": (-360.0, 720.0),  # deg
    "wind_speed_m_s": (0.0, 20.0),          # m/s
    "wind_dir_deg": (-360.0, 720.0),        # deg
    "gust_std_m_s": (0.0, 10.0),            # m/s
    "noise_scale": (0.0, 20.0),             # -
    "latency_ms": (0.0, 500.0),             # ms
    "telemetry_latency_ms": (0.0, 500.0),   # ms
    "start_height_m": (0.3, 5.0),           # m (companion mission takeover limits)
    "start_roll_deg": (-30.0, 30.0),        # deg
    "start_pitch_deg": (-30.0, 30.0),       # deg
    "start_rate_p_rad_s": (-5.0, 5.0),      # rad/s
    "start_rate_q_rad_s": (-5.0, 5.0),      # rad/s
    "start_rate_r_rad_s": (-5.0, 5.0),      # rad/s
    "yaw_misalignment_deg": (-180.0, 180.0),  # deg
}


@dataclass(frozen=True, slots=True)
class Conditions:
    """One run's sampled conditions (units in the names; see ``envelope.toml`` for their meaning).

    Both slope descriptions are filled in: the drawn pair and the one derived from it.
    """

    slope_inclination_deg: float
    slope_azimuth_deg: float
    slope_roll_deg: float
    slope_pitch_deg: float
    friction_mu: float
    mass_factor: float
    inertia_x_factor: float
    inertia_y_factor: float
    inertia_z_factor: float
    thrust_coeff_factor: float
    com_offset_m: float
    com_offset_dir_deg: float
    wind_speed_m_s: float
    wind_dir_deg: float
    gust_std_m_s: float
    noise_scale: float
    latency_ms: float
    telemetry_latency_ms: float
    start_height_m: float
    start_roll_deg: float
    start_pitch_deg: float
    start_rate_p_rad_s: float
    start_rate_q_rad_s: float
    start_rate_r_rad_s: float
    yaw_misalignment_deg: float
    sim_seed: int                            # the simulation's generator seed (disturbances, noise)

    def as_dict(self) -> dict[str, float | int]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def friction_angle_deg(self) -> float:
        """atan(friction_mu), deg: steeper slopes slide whatever the controller does."""
        return math.degrees(math.atan(self.friction_mu))


assert tuple(CONDITIONS) == tuple(f.name for f in dataclasses.fields(Conditions))[:-1]


def roll_pitch_from_inclination(inclination_deg: float, azimuth_deg: float) -> tuple[float, float]:
    """(slope_roll_deg, slope_pitch_deg) of the plane with that inclination and fall-line azimuth.

    The upward normal leans towards the fall line: ``n_up = (sin a cos b, sin a sin b, -cos a)``
    (NED, ``a`` inclination, ``b`` azimuth); :mod:`sitl.world` writes it ``(-cos phi sin theta,
    sin phi, -cos phi cos theta)``, so ``phi = asin(sin a sin b)``, ``theta = atan2(-sin a cos b,
    cos a)``. Azimuth 90 (falls to east) is a pure roll slope, 180 (falls to south) a pure pitch one.
    """
    a, b = math.radians(inclination_deg), math.radians(azimuth_deg)
    phi = math.asin(max(-1.0, min(1.0, math.sin(a) * math.sin(b))))
    theta = math.atan2(-math.sin(a) * math.cos(b), math.cos(a))
    return math.degrees(phi), math.degrees(theta)


def inclination_from_roll_pitch(roll_deg: float, pitch_deg: float) -> tuple[float, float]:
    """(slope_inclination_deg, slope_azimuth_deg in [0, 360)) of a roll/pitch slope (inverse of
    :func:`roll_pitch_from_inclination`; azimuth 0 for a level patch)."""
    phi, theta = math.radians(roll_deg), math.radians(pitch_deg)
    incl = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta)))))
    n_n, n_e = -math.cos(phi) * math.sin(theta), math.sin(phi)
    az = math.degrees(math.atan2(n_e, n_n)) % 360.0 if math.hypot(n_n, n_e) > 1e-12 else 0.0
    return incl, az


def drawn_names(slope: str) -> tuple[str, ...]:
    """The conditions an envelope draws, in order, with the slope as ``"angles"`` or ``"roll_pitch"``."""
    skip = SLOPE_ROLL_PITCH if slope == "angles" else SLOPE_ANGLES
    return tuple(n for n in CONDITIONS if n not in skip)


@dataclass(frozen=True)
class Envelope:
    """Ranges of the sampled conditions and the per-run limits.

    Parameters
    ----------
    ranges : tuple of (name, low, high)
        One entry per drawn condition (:func:`drawn_names`: every name in :data:`CONDITIONS`, in
        that order, with one of the two slope pairs); ``low == high`` is a fixed value.
    max_sim_s : float
        Simulated-time limit of one landing, s.
    source : str
        Where it came from (a path, or ``"<default>"``), for the summary.
    code_fingerprint : str, optional
        ``[provenance] code_fingerprint`` of a campaign's written envelope: a replay warns when the
        code differs (then it cannot be bit for bit). Does not affect the draws.
    vehicle : str, optional
        ``[run] vehicle``: a vehicle file's path or a shipped example's name (None: the paper's
        airframe). Does not affect the draws.
    """

    ranges: tuple[tuple[str, float, float], ...]
    max_sim_s: float = 40.0
    source: str = "<default>"
    code_fingerprint: str | None = None   # provenance: the code a campaign ran (see code_fingerprint())
    vehicle: str | None = None            # [run] vehicle: path or example name (None: the paper airframe)

    def __post_init__(self) -> None:
        names = tuple(r[0] for r in self.ranges)
        if names not in (drawn_names("angles"), drawn_names("roll_pitch")):
            raise ConfigError(f"envelope: expected the conditions {list(drawn_names('angles'))} in order "
                              f"(or with {', '.join(SLOPE_ROLL_PITCH)} for {', '.join(SLOPE_ANGLES)}), "
                              f"got {list(names)}")
        for name, lo, hi in self.ranges:
            lim_lo, lim_hi = CONDITIONS[name]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ConfigError(f"conditions.{name} = [{lo!r}, {hi!r}]: expected finite numbers")
            if lo > hi:
                raise ConfigError(f"conditions.{name} = [{lo!r}, {hi!r}]: low must be <= high")
            if lo < lim_lo or hi > lim_hi:
                raise ConfigError(f"conditions.{name} = [{lo!r}, {hi!r}]: allowed range [{lim_lo}, {lim_hi}]")
        if not (math.isfinite(self.max_sim_s) and 5.0 <= self.max_sim_s <= 3600.0):
            raise ConfigError(f"run.max_sim_s = {self.max_sim_s!r}: allowed range [5.0, 3600.0]")
        if self.vehicle is not None and (not isinstance(self.vehicle, str) or not self.vehicle):
            raise ConfigError(f"run.vehicle = {self.vehicle!r}: expected a file path or an example's name")

    def vehicle_file(self):
        """The ``[run] vehicle`` as a :class:`sitl.vehicle_file.VehicleFile`, or None.

        Raises
        ------
        ConfigError
            The file is missing or invalid (the message names the key).
        """
        if self.vehicle is None:
            return None
        return _load_vehicle(self.vehicle)

    @property
    def slope(self) -> str:
        """How the slope is drawn: ``"angles"`` (inclination + azimuth) or ``"roll_pitch"``."""
        return "angles" if any(r[0] == SLOPE_ANGLES[0] for r in self.ranges) else "roll_pitch"

    def range_of(self, name: str) -> tuple[float, float]:
        for n, lo, hi in self.ranges:
            if n == name:
                return lo, hi
        raise KeyError(name)

    def with_fixed(self, name: str, value: float) -> "Envelope":
        """The same envelope with condition ``name`` fixed to ``value`` (a sweep variant)."""
        if name not in CONDITIONS:
            raise ConfigError(f"unknown condition {name!r}; known: {', '.join(CONDITIONS)}")
        ranges = {n: (lo, hi) for n, lo, hi in self.ranges}
        if name not in ranges:   # the other slope pair: switch to it, as a file naming it would
            ranges = _switch_slope(ranges, "roll_pitch" if name in SLOPE_ROLL_PITCH else "angles")
            if name in SLOPE_ANGLES:
                _fill_angles(ranges)
        ranges[name] = (float(value), float(value))
        slope = "roll_pitch" if SLOPE_ROLL_PITCH[0] in ranges else "angles"
        rng = tuple((n, *ranges[n]) for n in drawn_names(slope))
        return dataclasses.replace(self, ranges=rng, source=f"{self.source} with {name}={value:g}")

    def to_toml(self) -> str:
        """TOML text that :func:`load_envelope` reads back to an equal envelope (source aside)."""
        out = [f"# companion campaign envelope (from {self.source})", "", "[run]",
               f"max_sim_s = {self.max_sim_s!r}"]
        if self.vehicle is not None:
            out.append(f"vehicle = {_toml_string(self.vehicle)}")
        out += ["", "[conditions]"]
        for name, lo, hi in self.ranges:
            out.append(f"{name} = {lo!r}" if lo == hi else f"{name} = [{lo!r}, {hi!r}]")
        if self.code_fingerprint:
            out += ["", "[provenance]", f'code_fingerprint = "{self.code_fingerprint}"']
        return "\n".join(out) + "\n"


def _shipped_text(file_name: str = DEFAULT_ENVELOPE_NAME) -> str:
    return resources.files("harness.campaign").joinpath(file_name).read_text()


def parse_envelope(text: str, source: str = "<string>", base: Envelope | None = None) -> Envelope:
    """Envelope from TOML text; names it does not give keep their values from ``base`` (default:
    the shipped defaults).

    Raises
    ------
    ConfigError
        Bad TOML, an unknown table or key, a value that is not a number or a [low, high] pair, or
        a range outside the condition's hard limits (the message names the key).
    """
    env = _parse(_loads(text, source), source, default_envelope() if base is None else base)
    env.vehicle_file()   # validate it now, before any run
    return env


def _loads(text: str, source: str) -> dict[str, Any]:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"envelope {source}: {exc}") from None
    unknown = sorted(set(data) - {"run", "conditions", "provenance"})
    if unknown:
        raise ConfigError(f"envelope {source}: unknown table(s) {', '.join(unknown)}; "
                          f"allowed: conditions, run, provenance")
    return data


def _switch_slope(ranges: dict[str, tuple[float, float]], slope: str) -> dict[str, tuple[float, float]]:
    """``ranges`` with the slope drawn as ``slope``: the other pair dropped; switching to the old
    roll/pitch names brings the first envelope's values (:data:`LEGACY_DEFAULTS`)."""
    out = {n: r for n, r in ranges.items() if n not in (SLOPE_ROLL_PITCH if slope == "angles" else SLOPE_ANGLES)}
    if slope == "roll_pitch" and SLOPE_ROLL_PITCH[0] not in ranges:
        out.update(LEGACY_DEFAULTS)
    return out


def _fill_angles(ranges: dict[str, tuple[float, float]]) -> None:
    """Slope angles a roll/pitch base does not have: the shipped defaults'."""
    for n in SLOPE_ANGLES:
        if n not in ranges:
            ranges[n] = default_envelope().range_of(n)


def _parse(data: dict[str, Any], source: str, base: Envelope | None) -> Envelope:
    ranges: dict[str, tuple[float, float]] = {n: (lo, hi) for n, lo, hi in base.ranges} if base else {}
    cond = data.get("conditions", {})
    if not isinstance(cond, dict):
        raise ConfigError(f"envelope {source}: conditions: expected a table")
    old = [n for n in SLOPE_ROLL_PITCH if n in cond]
    new = [n for n in SLOPE_ANGLES if n in cond]
    if old and new:
        raise ConfigError(f"envelope {source}: conditions {', '.join(old + new)}: give the slope either as "
                          f"{' + '.join(SLOPE_ANGLES)} or as {' + '.join(SLOPE_ROLL_PITCH)}, not both")
    if old or new:
        ranges = _switch_slope(ranges, "roll_pitch" if old else "angles")
    for name, value in cond.items():
        if name not in CONDITIONS:
            raise ConfigError(f"envelope {source}: unknown condition {name!r}; known: {', '.join(CONDITIONS)}")
        ranges[name] = _parse_range(f"conditions.{name}", value)
    slope = "roll_pitch" if SLOPE_ROLL_PITCH[0] in ranges or SLOPE_ROLL_PITCH[1] in ranges else "angles"
    if slope == "angles" and base is not None:
        _fill_angles(ranges)
    missing = [n for n in drawn_names(slope) if n not in ranges]
    if missing:
        raise ConfigError(f"envelope {source}: missing condition(s) {', '.join(missing)}")
    run = data.get("run", {})
    if not isinstance(run, dict):
        raise ConfigError(f"envelope {source}: run: expected a table")
    unknown = sorted(set(run) - {"max_sim_s", "vehicle"})
    if unknown:
        raise ConfigError(f"envelope {source}: unknown key(s) {', '.join(unknown)} in run; "
                          "allowed: max_sim_s, vehicle")
    vehicle = run.get("vehicle", base.vehicle if base else None)
    if vehicle is not None and not isinstance(vehicle, str):
        raise ConfigError(f"envelope {source}: run.vehicle = {vehicle!r}: expected a string (a path or a name)")
    max_sim_s = run.get("max_sim_s", base.max_sim_s if base else 40.0)
    if isinstance(max_sim_s, bool) or not isinstance(max_sim_s, (int, float)):
        raise ConfigError(f"run.max_sim_s = {max_sim_s!r}: expected a number")
    prov = data.get("provenance", {})
    fp = prov.get("code_fingerprint") if isinstance(prov, dict) else None
    if fp is not None and not isinstance(fp, str):
        raise ConfigError(f"envelope {source}: provenance.code_fingerprint: expected a string")
    return Envelope(tuple((n, *ranges[n]) for n in drawn_names(slope)), float(max_sim_s), source, fp, vehicle)


def _parse_range(key: str, value: Any) -> tuple[float, float]:
    def num(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{key} = {value!r}: expected a number or [low, high]")
        return float(v)
    if isinstance(value, list):
        if len(value) != 2:
            raise ConfigError(f"{key}: expected [low, high], 2 values instead of {len(value)}")
        return num(value[0]), num(value[1])
    v = num(value)
    return v, v


@functools.lru_cache(maxsize=1)
def default_envelope() -> Envelope:
    """The shipped defaults (``harness/campaign/envelope.toml``)."""
    return _parse(_loads(_shipped_text(), "<shipped default>"), "<default>", None)


def shipped_envelope(name: str) -> Envelope:
    """A shipped envelope by name (:data:`SHIPPED_ENVELOPES`: ``default``, ``stress``).

    Raises
    ------
    ConfigError
        Unknown name.
    """
    if name not in SHIPPED_ENVELOPES:
        raise ConfigError(f"envelope {name!r}: no such shipped envelope; known: {', '.join(SHIPPED_ENVELOPES)}")
    if name == "default":
        return default_envelope()
    return _parse(_loads(_shipped_text(SHIPPED_ENVELOPES[name]), f"<shipped {name}>"), name, default_envelope())


def load_envelope(path: str | Path | None) -> Envelope:
    """Envelope file at ``path`` over the defaults, a shipped envelope's name (``"stress"``; a
    name is a string without a path separator or a ``.toml`` suffix), or the defaults for None.

    Raises
    ------
    ConfigError
        File missing or not UTF-8, or any error :func:`parse_envelope` raises.
    """
    if path is None:
        return default_envelope()
    if isinstance(path, str) and path in SHIPPED_ENVELOPES:
        return shipped_envelope(path)
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        hint = "" if is_path_spec(str(path)) else f" (shipped envelopes by name: {', '.join(SHIPPED_ENVELOPES)})"
        raise ConfigError(f"envelope file {p} not found{hint}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"envelope file {p}: not UTF-8 text") from None
    env = _parse(_loads(text, str(p)), str(p), default_envelope())
    v = env.vehicle
    if v is not None and is_path_spec(v) and not Path(v).is_absolute():
        env = dataclasses.replace(env, vehicle=str((p.parent / v).resolve()))
    env.vehicle_file()   # validate it now, before any run
    return env


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _load_vehicle(spec: str):
    try:
        return load_vehicle(spec)
    except ValueError as exc:
        raise ConfigError(f"run.vehicle: {exc}") from None


def _stream(seed: int, index: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index, zlib.crc32(name.encode())]))


def sim_seed_for(seed: int, index: int) -> int:
    """Seed of run ``index``'s simulation generator (a uint32 from ``SeedSequence([seed, index])``)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, np.uint32)[0])


def check_seed_index(seed: int, index: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"campaign seed = {seed!r}: expected an integer >= 0")
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ConfigError(f"run index = {index!r}: expected an integer >= 0")


def sample_conditions(seed: int, index: int, envelope: Envelope) -> Conditions:
    """Conditions of run ``index`` of the campaign with seed ``seed`` (pure; see the module docstring).

    Raises
    ------
    ConfigError
        ``seed`` or ``index`` is not an integer >= 0.
    """
    check_seed_index(seed, index)
    vals: dict[str, Any] = {}
    for name, lo, hi in envelope.ranges:
        vals[name] = lo if lo == hi else float(_stream(seed, index, name).uniform(lo, hi))
    if envelope.slope == "angles":
        vals["slope_roll_deg"], vals["slope_pitch_deg"] = roll_pitch_from_inclination(
            vals["slope_inclination_deg"], vals["slope_azimuth_deg"])
    else:
        vals["slope_inclination_deg"], vals["slope_azimuth_deg"] = inclination_from_roll_pitch(
            vals["slope_roll_deg"], vals["slope_pitch_deg"])
    return Conditions(**{n: vals[n] for n in CONDITIONS}, sim_seed=sim_seed_for(seed, index))


def code_fingerprint() -> str:
    """SHA-256 (first 16 hex digits) over the source of the packages that fly a campaign run
    (``companion``, ``mavcommon``, ``sitl``, ``harness``): equal fingerprints = the same landing code."""
    import companion
    import harness
    import mavcommon
    import sitl
    from companion.recording.provenance import code_digest
    return code_digest(*(Path(p.__file__).parent for p in (companion, mavcommon, sitl, harness)))[:16]


def code_changed_since(envelope: Envelope) -> str | None:
    """A warning text if ``envelope`` records a campaign's code fingerprint that differs from this
    code's (a replay then is not bit for bit), else None."""
    if not envelope.code_fingerprint:
        return None
    now = code_fingerprint()
    if now == envelope.code_fingerprint:
        return None
    return (f"the landing code changed since this campaign ran (code fingerprint {envelope.code_fingerprint} "
            f"then, {now} now): the replay runs the same conditions but need not give the same figures")
