"""Fuzz targets for every parser that reads outside input, shared by the CI property tests
(``test_sec_fuzz.py``, hypothesis, small budgets) and the long run (``fuzz_long.py``: atheris
when installed, else a long hypothesis run).

Each ``target_*(data: bytes)`` must return normally for *any* input: an exception escaping it is
a bug (the expected, typed errors -- ``ParamFileError``, ``ConfigError``, ``ReplayError`` -- are
caught inside the target). Targets also check their own invariants (bounded buffers, finite
setpoints within limits, finite motor outputs).
"""

from __future__ import annotations

import math
import os
import struct
import tempfile
from functools import lru_cache

from pymavlink.dialects.v20 import common as M

from mavcommon.codec import MavlinkCodec
from mavcommon.signing import SigningKey, SigningState

FUZZ_KEY = SigningKey(bytes(range(100, 132)))
MAX_PENDING = 280 + 13           # a codec keeps at most one partial (signed) frame

#: telemetry the companion turns into samples / status (and the ACK / param paths)
LINK_MSG_IDS = (0, 245, 30, 31, 105, 32, 132, 253, 77, 22)
#: what the SITL handles
SITL_MSG_IDS = (0, 82, 76, 75, 21, 20, 23, 111, 4)


class Bytes:
    """Consume fuzz bytes as typed values (works like atheris' FuzzedDataProvider)."""

    def __init__(self, data: bytes) -> None:
        self.d, self.i = data, 0

    def left(self) -> int:
        return len(self.d) - self.i

    def take(self, n: int) -> bytes:
        out = self.d[self.i:self.i + n]
        self.i += len(out)
        return out

    def u8(self) -> int:
        b = self.take(1)
        return b[0] if b else 0

    def u16(self) -> int:
        return int.from_bytes(self.take(2).ljust(2, b"\0"), "little")


def _field_value(code: str, bs: Bytes):
    """One struct field drawn from the fuzz bytes; floats favour the nasty values."""
    if code in "fd":
        sel = bs.u8()
        special = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38, -1e38, 1e-45, 3.4e38)
        if sel < 64:
            return special[sel % len(special)]
        raw = bs.take(4).ljust(4, b"\0")
        return struct.unpack("<f", raw)[0]
    size = struct.calcsize("<" + code)
    return struct.unpack("<" + code, bs.take(size).ljust(size, b"\0"))[0]


#: commands the SITL implements (COMMAND_LONG / COMMAND_INT), so fuzzing reaches their code
_COMMANDS = (176, 400, 21, 22, 20, 185, 192, 179, 410, 511, 510, 512, 520, 245, 246)


def structured_payload(msg_id: int, bs: Bytes) -> bytes:
    """A wire payload for ``msg_id`` built field by field (valid layout, hostile values).

    Target ids are mostly ours (1/1 or 0) and commands mostly implemented ones, so the fuzz
    reaches the handlers instead of being ignored at the address check.
    """
    cls = M.mavlink_map[msg_id]
    fmt = cls.unpacker.format if isinstance(cls.unpacker.format, str) else cls.unpacker.format.decode()
    names = list(cls.ordered_fieldnames)
    out = bytearray()
    i, fi = 1, 0
    while i < len(fmt):
        n = ""
        while fmt[i].isdigit():
            n += fmt[i]
            i += 1
        code = fmt[i]
        i += 1
        cnt = int(n) if n else 1
        name = names[fi] if fi < len(names) else ""
        if code == "s":
            out += bs.take(cnt).ljust(cnt, b"\0")
            fi += 1
            continue
        for _ in range(cnt):
            v = _field_value(code, bs)
            if name in ("target_system", "target_component") and bs.u8() % 4:
                v = 1 if bs.u8() % 3 else 0
            elif name == "command" and bs.u8() % 4:
                v = _COMMANDS[bs.u8() % len(_COMMANDS)]
            out += struct.pack("<" + code, v)
        fi += 1
    return bytes(out)


def frames_from(data: bytes, msg_ids: tuple[int, ...], sysid: int, compid: int,
                signing: SigningState | None = None) -> list[bytes]:
    """Turn fuzz bytes into a mix of CRC-valid frames with hostile payloads and raw garbage."""
    bs = Bytes(data)
    tx = MavlinkCodec(sysid, compid, signing=signing)
    out: list[bytes] = []
    while bs.left() > 0 and len(out) < 64:
        kind = bs.u8()
        if kind < 160:
            mid = msg_ids[kind % len(msg_ids)]
            out.append(tx.encode_payload(mid, structured_payload(mid, bs)))
        elif kind < 200:
            out.append(bs.take(bs.u8() % 64))                     # garbage
        elif kind < 230 and out:
            f = bytearray(out[-1])                               # a mutated copy of the last frame
            if f:
                f[bs.u8() % len(f)] ^= bs.u8() | 1
            out.append(bytes(f))
        else:
            mid = msg_ids[bs.u8() % len(msg_ids)]
            out.append(tx.encode_payload(mid, bs.take(M.mavlink_map[mid].unpacker.size)))
    return out


def chunked(frames: list[bytes], data: bytes) -> list[bytes]:
    """Re-split the concatenated frames at points drawn from ``data`` (stream transports)."""
    blob = b"".join(frames)
    cuts = sorted({(b * 7 + i) % (len(blob) + 1) for i, b in enumerate(data[:16])})
    out, prev = [], 0
    for c in cuts + [len(blob)]:
        out.append(blob[prev:c])
        prev = c
    return out


# ---------------------------------------------------------------------- the companion
def target_codec(data: bytes) -> None:
    """MavlinkCodec.decode, datagram and stream mode, with and without signing."""
    for sg in (None, SigningState(FUZZ_KEY, now_ticks=lambda: 10**12)):
        for datagram in (True, False):
            c = MavlinkCodec(1, 191, signing=sg)
            c.decode(data, end_of_packet=datagram)
            assert c.pending_bytes <= MAX_PENDING, c.pending_bytes
            for chunk in chunked([data], data[::-1]):
                for m in c.decode(chunk, end_of_packet=datagram):
                    m.get_type()
                assert c.pending_bytes <= MAX_PENDING
    frames = frames_from(data, LINK_MSG_IDS, 1, 1)
    c = MavlinkCodec(1, 191)
    for chunk in chunked(frames, data):
        c.decode(chunk)
    assert c.pending_bytes <= MAX_PENDING


@lru_cache(maxsize=1)
def _warm_core():
    """A FlightCore fed by the SITL in hover until its estimate is ready: (core_hold, core_land)."""
    import copy

    from companion.config import load_config
    from companion.core import FlightCore
    from companion.link.pymavlink_link import PymavlinkLink
    from companion.link.transport import MemoryTransport
    from sitl.sim import SimConfig, Simulation

    sim = Simulation(SimConfig())
    core = FlightCore(load_config(None, {}))
    link = PymavlinkLink(MemoryTransport())
    link.transport._open = True
    link.transport.set_receiver(link._on_bytes)
    link.target_system, link.target_component = 1, 1
    clock_ns = [0]
    link.clock.now_ns = lambda: clock_ns[0]  # type: ignore[method-assign]
    link.add_sample_listener(core.on_sample)
    sim.set_receiver(link.transport.feed)
    for k in range(1500):
        sim.step()
        clock_ns[0] = int(sim.t_s * 1e9)
    assert core.estimator.ready(), "the estimator never became ready on the SITL's telemetry"
    core.command("hold", clock_ns[0])
    core.tick(clock_ns[0])
    hold = copy.deepcopy(core)
    core.command("land", clock_ns[0])
    core.tick(clock_ns[0] + 4_000_000)
    return hold, copy.deepcopy(core), clock_ns[0] + 4_000_000


def _check_setpoint(core, sp) -> None:
    if sp is None:
        return
    lim = core.cfg.controller.limits if hasattr(core.cfg.controller, "limits") else None
    vals = (sp.roll_rate_rad_s, sp.pitch_rate_rad_s, sp.yaw_rate_rad_s, sp.thrust_norm)
    assert all(math.isfinite(v) for v in vals), f"non-finite setpoint {sp}"
    assert 0.0 <= sp.thrust_norm <= 1.0, sp
    if lim is not None:
        for v, m in zip(vals[:3], lim.rate_max_frd_rad_s):
            assert abs(v) <= m + 1e-9, (sp, lim.rate_max_frd_rad_s)


def target_link(data: bytes) -> None:
    """Hostile but CRC-valid telemetry into PymavlinkLink -> FlightCore; every setpoint stays
    finite and within the actuation limits (or the core aborts and sends nothing)."""
    import copy

    from companion.link.pymavlink_link import PymavlinkLink
    from companion.link.transport import MemoryTransport

    hold, land, t_ns = _warm_core()
    for base in (hold, land):
        core = copy.deepcopy(base)
        link = PymavlinkLink(MemoryTransport())
        link.transport._open = True
        link.transport.set_receiver(link._on_bytes)
        link.target_system, link.target_component = 1, 1
        now = [t_ns]
        link.clock.now_ns = lambda: now[0]  # type: ignore[method-assign]
        link.add_sample_listener(core.on_sample)
        for k, f in enumerate(frames_from(data, LINK_MSG_IDS, 1, 1)):
            link.transport.feed(f)
            now[0] += 1_000_000
            if k % 4 == 0:
                _check_setpoint(core, core.tick(now[0]).setpoint)
        for _ in range(3):
            now[0] += 4_000_000
            _check_setpoint(core, core.tick(now[0]).setpoint)
        assert link.codec.pending_bytes <= MAX_PENDING
        assert len(link.statustexts) <= 64


# ---------------------------------------------------------------------- the SITL
def target_sitl(data: bytes) -> None:
    """Bytes (garbage and hostile CRC-valid frames, any chunking) into the SITL's MAVLink port:
    nothing escapes, no handler raises, motors and thrust stay finite."""
    from sitl.sim import SimConfig, Simulation

    sim = Simulation(SimConfig())
    frames = frames_from(data, SITL_MSG_IDS, 255, 190)
    for k, chunk in enumerate(chunked(frames, data) if data[:1] and data[0] & 1 else frames):
        sim.write(chunk)
        if k % 3 == 0:
            sim.step()
    for _ in range(20):
        sim.step()
    ep = sim.endpoint
    assert ep.stats["handler_errors"] == 0, "a SITL message handler raised"
    port = ep.ports["default"]
    assert port.stats["rx_parse_errors"] == 0, "pymavlink's parser raised"
    assert all(math.isfinite(m) for m in sim.motors), sim.motors
    assert math.isfinite(sim.commander.thrust_sp)


# ---------------------------------------------------------------------- files
def _tmpfile(data: bytes, suffix: str) -> str:
    fd, path = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return path


def target_params(data: bytes) -> None:
    """The .params reader (companion.px4params) and the SITL's ParamStore loading its entries."""
    from companion.px4params import ParamFileError, parse_params_text
    from sitl.params import ParamStore

    text = data.decode("utf-8", errors="surrogateescape") if data[:1] != b"\xff" else _params_like(data)
    try:
        entries = parse_params_text(text, source="fuzz")
    except ParamFileError:
        return
    applied, skipped = ParamStore().load_entries(entries)   # refusals are returned, never raised
    assert applied + len(skipped) == len(entries)


def _params_like(data: bytes) -> str:
    """Lines that look like a QGC .params file, with hostile tokens."""
    bs = Bytes(data[1:])
    names = ("MAV_FWDEXTSP", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MC_ROLLRATE_P", "IMU_GYRO_RATEMAX",
             "MPC_THR_HOVER", "X" * 17, "", "1ABC", "LNDMC_TRIG_TIME")
    vals = ("1", "0.5", "nan", "inf", "-inf", "1e400", "-2147483649", "4294967296", "0x10", "", "1.5")
    lines = []
    while bs.left() > 0 and len(lines) < 40:
        k = bs.u8()
        sep = "\t" if k & 1 else "  "
        lines.append(sep.join([str(bs.u8() % 3), str(bs.u8() % 3), names[bs.u8() % len(names)],
                               vals[bs.u8() % len(vals)], str(bs.u8() % 12)][: 3 + k % 3]))
        if k & 8:
            lines.append("# comment " + bs.take(8).hex())
    return "\n".join(lines)


def target_config(data: bytes) -> None:
    """The TOML config loader: any file -> AppConfig or ConfigError."""
    from companion.config import load_config
    from companion.errors import ConfigError

    path = _tmpfile(data if data[:1] != b"\xff" else _toml_like(data).encode(), ".toml")
    try:
        load_config(path)
    except ConfigError as exc:
        assert str(exc)
    finally:
        os.unlink(path)


def _toml_like(data: bytes) -> str:
    from companion.config import AppConfig, to_dict

    bs = Bytes(data[1:])
    tables = to_dict(AppConfig())
    sec_names = list(tables) + ["bogus"]
    values = ("1", "-1", "0", "1e309", "nan", "inf", "-inf", "true", '"x"', "[1, 2]", "[]",
              '"udpin://0.0.0.0:14540"', "{a = 1}", "1979-05-27", "3.5", "1000000", '"hold"', '"+"')
    out = []
    while bs.left() > 0 and len(out) < 30:
        sec = sec_names[bs.u8() % len(sec_names)]
        keys = list(tables.get(sec, {"zz": 0})) + ["unknown_key"]
        key = keys[bs.u8() % len(keys)]
        out.append(f"[{sec}]\n{key} = {values[bs.u8() % len(values)]}")
    return "\n".join(out)


@lru_cache(maxsize=1)
def _sample_log() -> bytes:
    """A small real MCAP log of a lockstep run (cut short) to mutate."""
    import asyncio

    from companion.config import load_config
    from harness.lockstep import DemoOptions, LockstepRun
    from companion.recording.mcap_recorder import McapRecorder

    path = _tmpfile(b"", ".mcap")
    rec = McapRecorder(path)
    try:
        run = LockstepRun(load_config(None, {}), DemoOptions(max_sim_s=4.0), recorder=rec)
        asyncio.run(run.run())
    finally:
        rec.close()
    with open(path, "rb") as fh:
        blob = fh.read()
    os.unlink(path)
    return blob


def target_mcap(data: bytes) -> None:
    """companion.recording.replay.read_log on truncated / corrupted / spliced real logs and junk."""
    from companion.recording.replay import ReplayError, read_log

    base = _sample_log()
    bs = Bytes(data)
    mode = bs.u8() % 4
    if mode == 0:
        blob = data
    elif mode == 1:
        blob = base[: (bs.u16() * 37) % (len(base) + 1)]
    elif mode == 2:
        b = bytearray(base)
        for _ in range(1 + bs.u8() % 8):
            b[(bs.u16() * 131) % len(b)] ^= bs.u8() | 1
        blob = bytes(b)
    else:
        cut = (bs.u16() * 53) % (len(base) + 1)
        blob = base[:cut] + bs.take(256) + base[cut:]
    path = _tmpfile(blob, ".mcap")
    try:
        run = read_log(path)
        run.ticks
        run.duration_s
    except ReplayError as exc:
        assert str(exc)
    finally:
        os.unlink(path)


TARGETS = {"codec": target_codec, "link": target_link, "sitl": target_sitl, "params": target_params,
           "config": target_config, "mcap": target_mcap}
