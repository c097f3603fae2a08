"""The touchdown contact detector on synthetic signals: sensor noise alone never declares contact,
a gear meeting the ground is declared within the derived worst-case delay, and the configuration
is validated with errors that name the key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion import touchdown as td
from companion.config import load_config, to_toml
from companion.errors import ConfigError

CFG = td.TouchdownConfig()
DT = 0.004          # 250 Hz tick
MASS = 1.6
G = td.GRAVITY_M_S2


def _run(signal, n_ticks: int, cfg: td.TouchdownConfig = CFG) -> float | None:
    """Feed ``signal(k, t) -> TouchdownInput`` each tick; the time of the contact decision or None."""
    st = td.TouchdownState()
    for k in range(n_ticks):
        t = k * DT
        dec = td.step(cfg, st, signal(k, t))
        st = dec.state
        if st.contact:
            return t
    return None


def _noise_in_air(seed: int, hover_error: float):
    """Flying, the sink hold on: sinking at 0.1 m/s (the slowest held sink) with the thrust just
    enough for it (thrust ratio = 1 - hover_error: the hover thrust mis-known), or hovering at a
    thrust below hover as far as the mis-known hover allows. Noise as the SITL's sensors: EKF
    velocity filtered (0.015 m/s), range 5 mm, IMU 0.05 m/s^2 sampled at 50 Hz."""
    rng = np.random.default_rng(seed)
    vz0 = -0.1 if seed % 2 else 0.0
    d = 1.0
    hist: list[tuple[float, float]] = []

    def sig(k: int, t: float) -> td.TouchdownInput:
        nonlocal d
        d += vz0 * DT
        if k % 5 == 0:
            hist.append((t, d + 0.005 * rng.standard_normal()))
        rr = math.nan
        for t0, d0 in reversed(hist):
            if hist[-1][0] - t0 >= CFG.range_rate_window_s:
                rr = (hist[-1][1] - d0) / (hist[-1][0] - t0)
                break
        return td.TouchdownInput(t, vz0 + 0.015 * rng.standard_normal(), -rr,
                                 0.05 * rng.standard_normal(), 1.0 - hover_error, landed_state=2)
    return sig


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("hover_error", [0.0, 0.05])
def test_sensor_noise_alone_never_declares_contact(seed, hover_error):
    assert _run(_noise_in_air(seed, hover_error), 5000) is None


def test_free_fall_thrust_cut_in_the_air_is_not_contact():
    # thrust far below hover in the air: the IMU sees the vehicle accelerate down (not supported)
    def sig(k, t):
        return td.TouchdownInput(t, -G * t * 0.3 if t < 0.01 else 0.0, math.nan, -0.5 * G, 0.5)
    assert _run(sig, 200) is None


def _contact(stiffness_n_m: float, v0: float, seed: int = 0):
    """A 1.6 kg vehicle sinking at ``v0`` meets a spring-damper ground (critically damped, one foot:
    the slowest stop); the height loop pushes the thrust down linearly over push_time_s after it
    stopped. Sensors noisy as above."""
    rng = np.random.default_rng(seed)
    k = stiffness_n_m
    c = 2.0 * math.sqrt(k * MASS)
    hover = MASS * G
    state = {"x": 0.0, "v": -v0, "t_stop": None, "acc": 0.0, "acc_s": 0.0}

    def sig(i: int, t: float) -> td.TouchdownInput:
        x, v = state["x"], state["v"]
        if state["t_stop"] is None and abs(v) < 0.02:
            state["t_stop"] = t
        frac = 0.0 if state["t_stop"] is None else min(1.0, (t - state["t_stop"]) / CFG.push_time_s)
        ratio = 1.0 - 0.5 * frac                              # thrust pushed to half hover
        thrust = ratio * hover
        normal = max(0.0, -k * x - c * v) if x < 0 else 0.0
        a = (thrust + normal - hover) / MASS
        state["v"] = v + a * DT
        state["x"] = x + state["v"] * DT if x + state["v"] * DT < 0 or state["v"] < 0 else 0.0
        if i % 5 == 0:
            state["acc_s"] = a + 0.05 * rng.standard_normal()  # 50 Hz IMU, held
        return td.TouchdownInput(t, state["v"] + 0.015 * rng.standard_normal(), math.nan,
                                 state["acc_s"], ratio)
    return sig


@pytest.mark.parametrize("stiffness", [1.0e4, 1.0e3])
@pytest.mark.parametrize("v0", [0.1, 0.3])
def test_contact_detected_within_the_derived_delay(stiffness, v0):
    t = _run(_contact(stiffness, v0), 1000)
    assert t is not None
    bound = td.worst_case_delay_s(CFG, MASS)
    assert t <= bound, (t, bound)
    assert t >= CFG.confirm_s


def test_landed_state_and_leg_switch_are_immediate_and_latched():
    st = td.TouchdownState()
    base = dict(t_s=0.0, vz_up_m_s=-0.2, range_rate_m_s=math.nan, acc_up_m_s2=0.0, thrust_ratio=1.0)
    d = td.step(CFG, st, td.TouchdownInput(**base, landed_state=1))
    assert d.state.contact and d.state.reason == "landed_state"
    d2 = td.step(CFG, d.state, td.TouchdownInput(**{**base, "t_s": 0.004}, landed_state=2))
    assert d2.state.contact                     # latched
    d3 = td.step(CFG, st, td.TouchdownInput(**base, leg_contact=True))
    assert d3.state.reason == "leg_switch"
    off = td.TouchdownConfig(use_landed_state=False)
    assert not td.step(off, st, td.TouchdownInput(**base, landed_state=1)).state.contact
    assert d.diag()["td_reason"] == 2.0 and d3.diag()["td_contact"] == 1.0


def test_derived_thresholds_and_bounds():
    assert CFG.a_support_m_s2 == pytest.approx(0.05 * G)
    assert CFG.range_rate_max_m_s == pytest.approx(3 * math.sqrt(2) * 0.005 / 0.2)
    assert td.sink_speed(CFG, 0.25) == 0.25
    assert td.sink_speed(CFG, 1.0) == 0.3 and td.sink_speed(CFG, 0.0) == 0.1
    assert td.sink_speed(CFG, math.nan) == 0.1
    assert td.no_contact_bound_s(CFG, 0.1, MASS) == pytest.approx(2.0 + td.worst_case_delay_s(CFG, MASS))


def test_config_section_printed_and_validated():
    text = to_toml(load_config())
    assert "[touchdown]" in text and "thrust_margin = 0.15" in text and "max_sink_m_s = 0.3" in text
    with pytest.raises(ConfigError, match=r"touchdown\.max_sink_m_s = 0\.5: allowed range"):
        load_config(None, {"touchdown.max_sink_m_s": 0.5})
    with pytest.raises(ConfigError, match="hover_uncertainty"):
        load_config(None, {"touchdown.hover_uncertainty": 0.2})
    with pytest.raises(ConfigError, match="min_sink_m_s"):
        load_config(None, {"touchdown.still_speed_m_s": 0.08})


def _impulse_signal(seed: int, above_td_m: float, contact_at_s: float | None, v0: float = 0.1,
                    gust_m_s2: float = 0.5):
    """Position samples at 50 Hz (velocity noise 0.02 m/s, as the SITL's), the IMU at 50 Hz feeling
    gust-like accelerations (0.5 m/s^2 random, held 0.1 s); the velocity-impulse residual computed
    as the estimator does. With ``contact_at_s`` the sink ``v0`` stops within 20 ms then."""
    rng = np.random.default_rng(seed)
    st = {"v": -v0, "gust": 0.0, "I": 0.0, "acc": 0.0}
    hist: list[tuple[float, float, float]] = []

    def imp(lag: int) -> float:
        if len(hist) < 4 + lag:
            return math.nan
        t1, v1, i1 = hist[-1 - lag]
        t0, v0_, i0 = hist[-4 - lag]
        return (v1 - v0_) - (i1 - i0)

    def sig(k: int, t: float) -> td.TouchdownInput:
        if k % 25 == 0:
            st["gust"] = gust_m_s2 * rng.standard_normal() - 2.0 * (st["v"] + v0)   # gusts; sink held ~v0
        a = st["gust"]
        if contact_at_s is not None and contact_at_s <= t < contact_at_s + 0.02:
            a += v0 / 0.02                       # the gear stops the sink in 20 ms
        if contact_at_s is not None and t >= contact_at_s + 0.02:
            st["v"], a = 0.0, 0.0
        else:
            st["v"] += a * DT
        if k % 5 == 0:
            st["acc"] = (st["gust"] if contact_at_s is None or t < contact_at_s else 0.0) \
                + 0.05 * rng.standard_normal()   # 50 Hz IMU, point-sampled: misses the 20 ms stop
            st["I"] += st["acc"] * 5 * DT
            hist.append((t, st["v"] + 0.02 * rng.standard_normal(), st["I"]))
        return td.TouchdownInput(t, st["v"], math.nan, st["acc"], 1.0, above_td_m=above_td_m,
                                 impulse_m_s=imp(0), impulse_prev_m_s=imp(1))
    return sig


@pytest.mark.parametrize("seed", range(4))
def test_fast_path_quiet_in_gusts_at_and_above_touchdown_height(seed):
    # sinking through the touchdown height in gusts: the IMU feels what moves the vehicle
    assert _run(_impulse_signal(seed, 0.0, None), 5000) is None
    # hovering well above the ground in gusts: the height gate keeps the fast path off
    assert _run(_impulse_signal(seed, 1.0, None, v0=0.0), 5000) is None


def test_fast_path_declares_a_stiff_contact_within_60_ms():
    # a 0.15 m/s stop is ~2.5 sigma above the threshold on each of the two samples: most contacts
    # are declared at once, the rest by the slow path; never before the contact
    times = [_run(_impulse_signal(seed, 0.0, 1.0, v0=0.15, gust_m_s2=0.0), 1000) for seed in range(20)]
    fast = [t for t in times if t is not None]
    assert len(fast) >= 17, times
    bound = 1.0 + 0.02 + 2 * CFG.position_period_s + CFG.impulse_window_s
    assert all(1.0 <= t <= bound for t in fast), times


@pytest.mark.parametrize("seed", range(2))
def test_fast_path_needs_the_touchdown_height(seed):
    # the same stop far from the touchdown height (geometry wrong): the fast path stays off
    assert _run(_impulse_signal(seed, 0.1, 1.0, v0=0.15, gust_m_s2=0.0), 1000) is None


def test_hard_impact_near_touchdown_height_is_contact_at_once():
    # one IMU sample of the gear stopping the sink: acceleration the thrust cannot explain
    base = dict(t_s=0.0, vz_up_m_s=-0.07, range_rate_m_s=math.nan, acc_up_m_s2=3.3, thrust_ratio=1.27,
                thrust_felt_ratio=1.02, above_td_m=0.005)
    d = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**base))
    assert d.state.contact and d.state.reason == "hard_impact" and d.impact
    # a thrust felt high enough to explain it, or the height far from touchdown: not this path
    hi = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**{**base, "thrust_felt_ratio": 1.3}))
    assert not hi.state.contact and not hi.impact
    far = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**{**base, "above_td_m": 0.05}))
    assert not far.state.contact and far.impact        # the slow path still remembers the impact
    # below the hard threshold (a soft surface) the slow path decides
    soft = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**{**base, "acc_up_m_s2": 1.5,
                                                                     "thrust_felt_ratio": 1.0}))
    assert not soft.state.contact and soft.impact


@pytest.mark.parametrize("seed", range(10))
def test_hard_impact_quiet_in_air_noise_at_touchdown_height(seed):
    rng = np.random.default_rng(100 + seed)
    st = td.TouchdownState()
    for k in range(500):
        # gusty hover at the touchdown height: thrust swinging +-10 %, hover known to 5 %
        thr = 1.0 + 0.1 * math.sin(0.02 * k) + 0.02 * rng.standard_normal()
        acc = (thr * (1.0 + 0.05 * (seed % 3 - 1)) - 1.0) * G + 0.3 * rng.standard_normal()
        st = td.step(CFG, st, td.TouchdownInput(0.004 * k, 0.02 * rng.standard_normal(), math.nan, acc,
                                                thr, above_td_m=0.0, thrust_felt_ratio=thr)).state
    assert not st.contact, st.reason


def _deep_push(seed: int, on_ground: bool):
    """The sink hold pushing the thrust 35 % below hover (felt and commanded), with an IMU far noisier
    than the SITL's (1 m/s^2 per 50 Hz sample, as PX4 SIH's on the ground) and an EKF vertical
    speed wandering at -0.1 m/s. On the ground the rangefinder is at rest and the mean acceleration
    is 0; in the air the vehicle accelerates down at (0.35 - hover error 0.05) g and the range shrinks."""
    rng = np.random.default_rng(seed)
    window = int(round(CFG.support_window_s / DT))
    accs: list[float] = []
    acc_sample = 0.0

    def sig(k: int, t: float) -> td.TouchdownInput:
        nonlocal acc_sample
        mean_acc = 0.0 if on_ground else -(0.35 - 0.05) * G
        if k % 5 == 0:
            acc_sample = mean_acc + 1.0 * rng.standard_normal()
        accs.append(acc_sample)
        acc_mean = float(np.mean(accs[-window:])) if len(accs) >= window else math.nan
        rr = 0.0 if on_ground else -(0.1 + (0.35 - 0.05) * G * t)
        return td.TouchdownInput(t, -0.1 + 0.02 * rng.standard_normal(), rr, acc_sample, 0.65,
                                 landed_state=2, thrust_felt_ratio=0.65, acc_up_mean_m_s2=acc_mean)
    return sig


@pytest.mark.parametrize("seed", range(10))
def test_held_by_the_ground_under_a_deep_push_despite_a_noisy_imu_and_a_wandering_ekf(seed):
    t = _run(_deep_push(seed, on_ground=True), 250)
    assert t is not None and t <= CFG.support_window_s + CFG.confirm_s + 0.02, t


@pytest.mark.parametrize("seed", range(10))
def test_a_deep_push_in_the_air_is_never_held(seed):
    assert _run(_deep_push(seed, on_ground=False), 250) is None


def _hover_noise(seed: int, acc_sigma: float, imp_sigma: float, imp_rho: float, acc_motion: float = 0.0,
                 imu_hz: float = 50.0, pos_hz: float = 100.0, hover_s: float = 2.5) -> td.NoiseStats:
    """A settle hover's cues as the core feeds them: white IMU noise (plus a slow 0.5 Hz motion of
    amplitude ``acc_motion``, the hover loop's own) and an AR(1) velocity impulse of correlation
    ``imp_rho`` between consecutive position samples."""
    rng = np.random.default_rng(seed)
    s = td.NoiseStats()
    for i in range(int(hover_s * imu_hz)):
        t = i / imu_hz
        s = td.add_acc(s, t, acc_motion * math.sin(math.pi * t) + acc_sigma * rng.standard_normal())
    prev = imp_sigma * rng.standard_normal()
    for i in range(int(hover_s * pos_hz)):
        r = imp_rho * prev + math.sqrt(1 - imp_rho ** 2) * imp_sigma * rng.standard_normal()
        s = td.add_impulse(s, i / pos_hz, r, prev)
        prev = r
    return s


def test_pair_tail_is_the_bivariate_normal_tail():
    q = 0.5 * math.erfc(2.5 / math.sqrt(2))
    assert td.pair_tail(2.5, 0.0) == pytest.approx(q * q)
    assert td.pair_tail(2.5, 0.5) > td.pair_tail(2.5, 0.1) > q * q       # correlation: less confirmation
    assert 0.75 * q < td.pair_tail(2.5, 0.99) < q                        # ~one sample, twice
    rng = np.random.default_rng(0)
    x = rng.standard_normal(400_000)
    y = 0.8 * x + 0.6 * rng.standard_normal(400_000)
    assert td.pair_tail(1.5, 0.8) == pytest.approx(np.mean((x >= 1.5) & (y >= 1.5)), rel=0.03)
    for p, rho in ((1e-4, 0.0), (5e-5, 0.9)):
        assert td.pair_tail(td.pair_k(p, rho), rho) == pytest.approx(p, rel=2e-3)


@pytest.mark.parametrize("seed", range(3))
def test_quiet_hover_keeps_the_configured_fast_thresholds(seed):
    # our lockstep SITL's noise (measured: 0.07-0.13 m/s^2, impulse 0.027-0.032 m/s, rho <= 0.15)
    f = td.fast_thresholds(CFG, _hover_noise(seed, 0.1, 0.028, 0.0, acc_motion=0.5))
    assert f.hard_impact_m_s2 == CFG.hard_impact_m_s2 and f.impulse_dv_m_s == CFG.impulse_dv_m_s
    assert f.acc_sigma_m_s2 == pytest.approx(0.1, rel=0.2)     # the slow motion is not noise
    assert f.imp_sigma_m_s == pytest.approx(0.028, rel=0.15) and f.imp_rho < 0.2
    # k: one sample in p = 1e-3 / (50 Hz x 0.4 s) for (f); two independent ones for (e)
    assert f.k_acc == pytest.approx(3.89, abs=0.01)
    assert f.k_imp == pytest.approx(td.pair_k(1e-3 / (100 * 0.4), f.imp_rho), rel=1e-6) and f.k_imp < 2.9


@pytest.mark.parametrize("seed", range(3))
def test_sih_like_hover_raises_both_fast_thresholds(seed):
    # PX4 SIH (measured in the settle hover: IMU ~1 m/s^2, impulse ~0.03 m/s with rho ~0.9)
    f = td.fast_thresholds(CFG, _hover_noise(seed, 1.0, 0.03, 0.9))
    assert f.k_acc == pytest.approx(3.89, abs=0.01)
    assert f.hard_impact_m_s2 == pytest.approx(f.k_acc * f.acc_sigma_m_s2 + max(0.0, f.acc_mean_m_s2), rel=1e-9)
    assert 3.3 < f.hard_impact_m_s2 < 4.6
    assert f.imp_rho == pytest.approx(0.9, abs=0.05)
    # correlated samples: the pair check is nearly a one-sample check, k ~ 3.5-4 -> 0.10-0.12 m/s,
    # above the configured 0.08 and below the fastest held sink (a stop at 0.3 m/s still shows)
    assert f.impulse_dv_m_s == pytest.approx(f.k_imp * f.imp_sigma_m_s, rel=1e-9)
    assert CFG.impulse_dv_m_s < f.impulse_dv_m_s < CFG.max_sink_m_s
    d = f.diag()
    assert d["td_impulse_dv_m_s"] == f.impulse_dv_m_s and d["td_noise_impulse_rho"] == f.imp_rho


def test_impulse_path_is_off_when_no_stop_could_show_above_the_noise():
    # impulse noise so large that k sigma exceeds the fastest held sink: (e) is off (inf in the diag)
    f = td.fast_thresholds(CFG, _hover_noise(0, 1.0, 0.12, 0.9))
    assert f.k_imp * f.imp_sigma_m_s > CFG.max_sink_m_s and f.impulse_dv_m_s == math.inf
    assert f.diag()["td_impulse_dv_m_s"] == math.inf


def test_fast_thresholds_need_enough_hover_samples():
    short = _hover_noise(0, 1.0, 0.03, 0.9, hover_s=0.5)        # 24 IMU, 50 position samples < 50 + 1
    f = td.fast_thresholds(CFG, td.NoiseStats())
    assert (f.hard_impact_m_s2, f.impulse_dv_m_s) == (CFG.hard_impact_m_s2, CFG.impulse_dv_m_s)
    assert math.isnan(f.acc_sigma_m_s2) and math.isnan(f.imp_rho)
    g = td.fast_thresholds(CFG, short)
    assert g.hard_impact_m_s2 == CFG.hard_impact_m_s2 and math.isnan(g.k_acc)
    # non-finite samples are skipped, not counted
    s = td.add_impulse(td.add_acc(td.NoiseStats(), 0.0, math.nan), 0.0, math.nan, 0.01)
    assert s == td.NoiseStats()


def test_raised_fast_thresholds_gate_the_fast_paths_only():
    base = dict(t_s=0.0, vz_up_m_s=-0.07, range_rate_m_s=math.nan, acc_up_m_s2=3.3, thrust_ratio=1.27,
                thrust_felt_ratio=1.02, above_td_m=0.005)
    noisy = td.FastThresholds(hard_impact_m_s2=3.9, impulse_dv_m_s=math.inf)
    d = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**base), noisy)
    assert not d.state.contact and d.impact            # still an impact for the slow path
    hit = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**{**base, "acc_up_m_s2": 4.2}), noisy)
    assert hit.state.reason == "hard_impact"
    imp = dict(base, acc_up_m_s2=0.0, thrust_ratio=1.0, thrust_felt_ratio=1.0, impulse_m_s=0.3, impulse_prev_m_s=0.3)
    assert td.step(CFG, td.TouchdownState(), td.TouchdownInput(**imp)).state.reason == "impulse"
    assert not td.step(CFG, td.TouchdownState(), td.TouchdownInput(**imp), noisy).state.contact
    # the slow evidence is untouched: PX4's landed state still decides at once
    ls = td.step(CFG, td.TouchdownState(), td.TouchdownInput(**{**imp, "landed_state": 1}), noisy)
    assert ls.state.reason == "landed_state"


def test_noise_config_keys_validated():
    with pytest.raises(ConfigError, match=r"touchdown\.false_alarm_per_landing"):
        load_config(None, {"touchdown.false_alarm_per_landing": 0.0})
    with pytest.raises(ConfigError, match=r"touchdown\.noise_min_samples"):
        load_config(None, {"touchdown.noise_min_samples": 1})
