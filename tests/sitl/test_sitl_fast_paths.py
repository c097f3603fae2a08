"""The SITL's fast paths give exactly what the plain code gives (same floats, same bytes).

* ``FrameEncoder.frame_args(cls, args)`` == ``cls(*args).pack(mav)`` (the streams' framing
  without message objects), and it falls back where it cannot mirror ``pack``;
* ``Port._emit`` (a heap of due streams) sends the same streams in the same order as the walk
  over every stream it replaced, also across rate changes;
* ``SensorModel.values(..., r)`` with the caller's rotation matrix == without it;
* ``RateController.update`` and ``Allocator.allocate`` (unrolled) == the loop versions below;
* the land detector's cached parameters follow ``ParamStore.version``; the plant caches only
  plain, non-NaN motor commands.
"""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from sitl.dynamics import rotmat_from_quat
from sitl.mavwire import FrameEncoder
from sitl.params import ParamStore
from sitl.plant import Plant, PlantConfig
from sitl.rate_control import _I_FACTOR_RATE, Allocator, RateController
from sitl.sensors import SensorModel, SensorNoise
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import paper_vehicle

NAN = math.nan


def _bits(x) -> object:
    """Exact identity of nested floats (NaN == NaN, 0.0 != -0.0)."""
    if isinstance(x, float):
        return struct.pack("<d", x)
    if isinstance(x, (list, tuple)):
        return type(x)(_bits(v) for v in x)
    return x


@pytest.fixture(scope="module")
def sim():
    s = Simulation(SimConfig(plant=PlantConfig(start="hover"), seed=5))
    for _ in range(40):
        s.step()
    return s


# ---------------------------------------------------------------------------------- framing
def _random_like(v, rnd: random.Random):
    if isinstance(v, bool):
        return v
    if isinstance(v, float):
        return rnd.choice([rnd.uniform(-1e3, 1e3), 0.0, -0.0, NAN, math.inf, 1e-30, -12.5])
    if isinstance(v, int):
        return v  # ranges of the integer fields are the builder's business
    if isinstance(v, (list, tuple)):
        return type(v)(_random_like(x, rnd) for x in v)
    return v


def test_frame_args_matches_pack_for_every_stream(sim):
    ep = sim.endpoint
    enc = FrameEncoder(1, 1, M)
    rnd = random.Random(1)
    for mid, (cls, build) in ep._arg_builders.items():
        args = build()
        assert type(ep.build(mid)) is cls
        for seq in (0, 1, 200, 255):
            for a in (args, _random_like(args, rnd), _random_like(args, rnd)):
                mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
                mav.seq = seq
                assert enc.frame_args(cls, a, seq) == cls(*a).pack(mav), cls.__name__
    assert all(spec is not None for spec in enc._arg_specs.values())  # no stream fell back


def test_frame_args_fills_in_defaulted_trailing_fields():
    enc = FrameEncoder(1, 1, M)
    cls = M.MAVLink_attitude_quaternion_message  # repr_offset_q defaults to zeros
    short = (1234, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3)
    for seq, args in ((1, short), (2, short + ((0.1, 0.2, 0.3, 0.4),)), (3, short)):
        mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        mav.seq = seq
        assert enc.frame_args(cls, args, seq) == cls(*args).pack(mav)
    with pytest.raises(TypeError):  # as cls(*args) raises
        enc.frame_args(cls, short[:5], 4)


def test_frame_args_falls_back_where_it_cannot_mirror_pack():
    class Odd(M.MAVLink_attitude_message):  # packs something else than its fields
        def pack(self, mav, force_mavlink1=False):
            return self._pack(mav, self.crc_extra, self.unpacker.pack(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    enc = FrameEncoder(1, 1, M)
    cases = [(Odd, (5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)),
             (M.MAVLink_statustext_message, (3, b"hello", 0, 0))]  # char field: not mirrored
    for cls, args in cases:
        for seq in (3, 4):
            mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
            mav.seq = seq
            assert enc.frame_args(cls, args, seq) == cls(*args).pack(mav)
        assert enc._arg_specs[cls] is None


# ---------------------------------------------------------------------------------- streams
class _WalkModel:
    """The stream scheduler without the heap: every stream in message-id order each step, with
    PX4's ``MavlinkStream::update()`` rule (450 us early, a new topic sample or wait for the next
    one, ``_last_sent`` advanced by one interval unless it fell 1.5 intervals behind)."""

    def __init__(self, port) -> None:
        from sitl.mavlink_telemetry import SOURCE_PERIOD_US
        self.source = SOURCE_PERIOD_US
        self.streams = {mid: [st.interval_us, st.due_us, -1, -1] for mid, st in port._streams.items()}
        self.next_due = port._next_due_us

    def configure(self, mid: int, interval_us: int | None, now_us: int) -> None:
        if interval_us is None:
            self.streams.pop(mid, None)
        else:
            self.streams[mid] = [interval_us, now_us, -1, -1]
        self.next_due = now_us

    def emit(self, now_us: int) -> list[int]:
        if now_us < self.next_due:
            return []
        out = []
        nxt = now_us + 10_000_000
        for mid in sorted(self.streams):
            st = self.streams[mid]
            if now_us >= st[1]:
                period = self.source.get(mid, 0)
                if period and now_us // period == st[3]:
                    st[1] = (now_us // period + 1) * period
                else:
                    if period:
                        st[3] = now_us // period
                    out.append(mid)
                    iv, last = st[0], st[2]
                    if last < 0:
                        st[2] = min(st[1], now_us)
                    else:
                        st[2] = last + iv if now_us - last < 1.5 * iv else now_us
                    st[1] = max(st[2] + iv - (450 if iv > 450 else 0), now_us + 1)
            nxt = min(nxt, st[1])
        self.next_due = nxt
        return out


def test_stream_schedule_matches_the_walk_over_all_streams(sim):
    port = sim.add_port("sched_test", "normal")
    sent: list[int] = []
    port.set_receiver(lambda b: sent.append(b[7] | b[8] << 8 | b[9] << 16))
    model = _WalkModel(port)
    rnd = random.Random(7)
    ids = sorted(sim.endpoint._builders)
    now = sim.t_us
    for step in range(6000):
        now += rnd.choice([1000, 1000, 1000, 500, 2000, 7000])
        if step % 97 == 0:
            mid = rnd.choice(ids)
            hz = rnd.choice([0.0, 1.0, 33.3, 250.0, 1000.0, 5000.0])
            port._configure(mid, hz, now)
            st = port._streams.get(mid)
            model.configure(mid, st.interval_us if st is not None else None, now)
        sent.clear()
        port._emit(now)
        assert sent == model.emit(now), step
        assert port._next_due_us == model.next_due
    assert {m: [s.interval_us, s.due_us] for m, s in port._streams.items()} == {
        m: st[:2] for m, st in model.streams.items()}


# ---------------------------------------------------------------------------------- sensors
def test_sensor_values_with_the_callers_rotation_are_identical():
    rnd = np.random.default_rng(3)
    a = SensorModel(SensorNoise(), np.random.default_rng(11))
    b = SensorModel(SensorNoise(), np.random.default_rng(11))
    exact = SensorModel(None, np.random.default_rng(0))
    for _ in range(500):
        q = rnd.normal(size=4)
        q /= np.linalg.norm(q)
        truth = (0.1, *rnd.normal(size=6).tolist(), *q.tolist(), *rnd.normal(size=3).tolist(),
                 *(rnd.normal(size=3) * 10).tolist())
        r = rotmat_from_quat(*truth[7:11])
        rng_m = float(rnd.choice([1.0, 0.01, 9.0, math.inf]))
        assert _bits(a.values(truth, rng_m, r)) == _bits(b.values(truth, rng_m))
        assert _bits(exact.values(truth, rng_m, r)) == _bits(exact.values(truth, rng_m))


# ---------------------------------------------------------------------------------- rate loop
def _update_reference(rc: RateController, sp_roll, sp_pitch, sp_yaw, armed, landed):
    """RateController.update as a loop over the axes (the version before unrolling)."""
    rate, acc = rc.rate, rc.ang_acc
    sp = [sp_roll, sp_pitch, sp_yaw]
    out = [0.0, 0.0, 0.0]
    integ = rc.integral
    if not armed:
        integ[0] = integ[1] = integ[2] = 0.0
    p, ki, kd, ff, lim, dt = rc._p, rc._i, rc._d, rc._ff, rc._lim, rc.dt_s
    learn = armed and not landed
    inf = math.inf
    for i in range(3):
        s = sp[i]
        if s != s:
            s = rate[i]
            sp[i] = s
        e = s - rate[i]
        out[i] = p[i] * e + integ[i] - kd[i] * acc[i] + ff[i] * s
        if learn:
            if rc.sat_pos[i] and e > 0.0:
                e = 0.0
            elif rc.sat_neg[i] and e < 0.0:
                e = 0.0
            f = e / _I_FACTOR_RATE
            f = 1.0 - f * f
            if f < 0.0:
                f = 0.0
            v = integ[i] + f * ki[i] * e * dt
            if v == v and v != inf and v != -inf:
                li = lim[i]
                integ[i] = li if v > li else (-li if v < -li else v)
    rc._yaw_out += rc._yaw_alpha * (out[2] - rc._yaw_out)
    if not armed:
        rc._yaw_out = 0.0
    out[2] = rc._yaw_out
    rc.rate_sp = sp
    rc.torque = out
    return out


def _rc_state(rc: RateController):
    return _bits((rc.integral, rc._yaw_out, rc.rate_sp, rc.torque))


def test_rate_update_matches_the_loop_version():
    ps = ParamStore()
    a, b = RateController(ps, 0.002), RateController(ps, 0.002)
    rnd = random.Random(5)
    for k in range(3000):
        g = [rnd.gauss(0, 2) for _ in range(3)]
        a.filter_gyro(*g)
        b.filter_gyro(*g)
        sp = [rnd.choice([NAN, rnd.gauss(0, 3), 40.0, -40.0]) for _ in range(3)]
        armed, landed = rnd.random() > 0.05, rnd.random() < 0.2
        sat = ([rnd.random() < 0.2 for _ in range(3)], [rnd.random() < 0.2 for _ in range(3)])
        a.set_saturation(*sat)
        b.set_saturation(*sat)
        assert _bits(a.update(*sp, armed, landed)) == _bits(_update_reference(b, *sp, armed, landed)), k
        assert _rc_state(a) == _rc_state(b), k


def _allocate_reference(al: Allocator, u_roll, u_pitch, u_yaw, thrust):
    """The saturation part of Allocator.allocate as it was (loop over the axes)."""
    m = al.allocate(u_roll, u_pitch, u_yaw, thrust)  # motors from the (unchanged) mixing code
    s0, s1, s2, s3 = m if al.thr_mdl_fac <= 0.0 else (NAN,) * 4
    e = al._eff
    want = (u_roll, u_pitch, u_yaw)
    un_l, sat_pos, sat_neg = [0.0] * 3, [False] * 3, [False] * 3
    for a in range(3):
        row = e[a]
        got = row[0] * s0 + row[1] * s1 + row[2] * s2 + row[3] * s3
        un = want[a] - got
        un_l[a] = un
        sat_pos[a] = un > 1e-5
        sat_neg[a] = un < -1e-5
    return m, un_l, sat_pos, sat_neg


def test_allocator_saturation_flags_match_the_loop_version():
    al = Allocator(paper_vehicle())
    rnd = random.Random(9)
    for k in range(3000):
        u = [rnd.choice([rnd.gauss(0, 0.3), rnd.gauss(0, 2), 0.0]) for _ in range(3)]
        thrust = rnd.choice([rnd.random(), 0.0, 1.0, 1.3, -0.2, NAN])
        m, un, sp, sn = _allocate_reference(al, *u, thrust)
        assert _bits(al.unallocated) == _bits(un), k
        assert al.sat_pos == sp and al.sat_neg == sn, k
        assert all(0.0 <= v <= 1.0 for v in m)


# ---------------------------------------------------------------------------------- caches
def test_land_detector_rereads_its_parameters_after_a_change():
    s = Simulation(SimConfig(plant=PlantConfig(start="hover"), seed=1))
    for _ in range(40):
        s.step()
    ld = s.commander.land_detector
    assert ld._xy_vel_max == float(s.params["LNDMC_XY_VEL_MAX"]) and ld._pver == s.params.version
    s.params.set("LNDMC_XY_VEL_MAX", 0.75)
    s.params.set("LNDMC_ROT_MAX", 30.0)
    for _ in range(40):
        s.step()
    assert ld._xy_vel_max == 0.75 and ld._rot_max == math.radians(30.0)


def test_plant_caches_only_plain_non_nan_motor_commands():
    p = Plant(PlantConfig(start="hover"), np.random.default_rng(0))
    p.step(0.001, [0.5, 0.5, 0.5, 0.5])
    assert p._cmd_cached == (0.5, 0.5, 0.5, 0.5)
    p.step(0.001, [np.float64(0.5), 0.5, 0.5, 0.5])  # equal values: the cached speeds
    assert p._cmd_cached == (0.5, 0.5, 0.5, 0.5)
    p.step(0.001, [np.float64(0.6), 0.5, 0.5, 0.5])  # a numpy float: converted, not cached
    assert p._cmd_cached is None and p._w_cmd[0] == p._wmax * math.sqrt(0.6)
    p.step(0.001, [0.5, NAN, 0.5, 0.5])
    assert p._cmd_cached is None and p._w_cmd[1] == p._wmin
    p.step(0.001, np.array([0.4, 0.4, 0.4, 0.4]))  # tolist(): plain floats
    assert p._cmd_cached == (0.4, 0.4, 0.4, 0.4)
