"""Issue 20 on real PX4 SIH with the companion's *default* configuration: never cut in the air.

A new user flies ``companion fly --takeover`` with no vehicle file: the default config's gear is
0.12 m below the CoM while SIH's vehicle is a point, its rate loop and drag are not SIH's, and SIH's
EKF velocity is 0.3-0.5 m/s off the truth for seconds. The landing must still end on the ground
with the thrust cut only after contact, not in PX4's Hold after an abort. Asserted from both
records: the companion's MCAP (its setpoints: when the cut began) and PX4's ULog (SIH's ground
truth: when the vehicle reached the ground and how fast; PX4's thrust setpoint; its modes and the
disarm). ~40 s of real time (boot, take-off, settle, 4 s landing, disarm).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import autopilots
import px4sitl
from conftest import BASE_PARAMS
from px4sitl import NAV_STATE_OFFBOARD, Companion, Px4

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

#: issue 20: touchdown <= 0.4 m/s down (PX4 ground truth); 1.07 m/s when the thrust was cut on the
#: plan's clock at 12 cm
MAX_TOUCHDOWN_DOWN_M_S = 0.4
#: a cut: PX4's thrust setpoint below this for :data:`CUT_HOLD_S` (the companion ramps to
#: ``mission.cut_thrust`` 0.05 after contact and holds it to the disarm). In flight on SIH (hover
#: 0.49) the default-config landing asks 0.24-0.35 at the lowest (6 flights at load 3-4); on a
#: machine loaded to 10-15 the height loop saturated at 0.05 for 40-60 ms in the air once
#: (late telemetry): a saturation, not a cut
CUT_THRUST_NORM = 0.1
CUT_HOLD_S = 0.2
#: SIH's vehicle is a point on flat ground: contact is the CoM within this of its resting height
#: (ground truth, exact; 50 Hz log: the vehicle sinking at <= 0.4 m/s moves <= 8 mm per sample)
CONTACT_TOL_M = 0.005


def ground_contact_s(ulog: Any, t_from_s: float) -> float:
    """First SIH ground-truth sample after ``t_from_s`` with the CoM within :data:`CONTACT_TOL_M`
    of where it rests at the end of the log (PX4 boot time, s)."""
    gt = px4sitl.topic(ulog, "vehicle_local_position_groundtruth")
    t, z = gt["timestamp"] * 1e-6, gt["z"]
    rest = float(np.median(z[-20:]))
    idx = np.nonzero((t >= t_from_s) & (z >= rest - CONTACT_TOL_M))[0]
    assert len(idx), "the ground truth never reached the ground"
    return float(t[idx[0]])


def thrust_cut_s(ulog: Any, t_from_s: float, level: float = CUT_THRUST_NORM,
                 hold_s: float = CUT_HOLD_S) -> float | None:
    """Start of the first stretch after ``t_from_s`` where PX4's ``vehicle_thrust_setpoint`` stays
    below ``level`` for at least ``hold_s`` (or to the end of the log), boot s; None if none."""
    th = px4sitl.topic(ulog, "vehicle_thrust_setpoint")
    t, up = th["timestamp"] * 1e-6, -th["xyz[2]"]
    start = None
    for ti, low in zip(t[t >= t_from_s], up[t >= t_from_s] < level):
        if not low:
            start = None
        elif start is None:
            start = float(ti)
        if start is not None and ti - start >= hold_s:
            return start
    return start


def companion_cut_start_s(log: Path) -> float:
    """When the companion's first ``cut`` setpoint went out, on PX4's clock (boot s).

    Its log time is mapped by the median of (PX4 sample time - log time) over the ``/estimate``
    records: a sample is some ms old when it is logged, so the mapped time is that much early
    (the check that it is after contact errs on the strict side)."""
    from companion.recording.log_reader import read_log
    run = read_log(log, keep_topics=["/estimate"])
    cut = [t for t, sps in sorted(run.setpoints.items()) if any(sp[4] == "cut" for sp in sps)]
    assert cut, "the companion never cut the thrust (no 'cut' setpoint in its log)"
    est = run.messages("/estimate")
    offset = float(np.median([m["t_boot_s"] - t * 1e-9 for t, m in est]))
    return cut[0] * 1e-9 + offset


def test_default_config_never_cuts_in_the_air(px4: Px4, tmp_path: Path) -> None:
    gcs = px4.gcs()
    gcs.take_off_to_hover(1.5)
    log = tmp_path / "fly.mcap"
    comp = Companion(px4, "--takeover", "--slope-roll-deg", "0", log=log, config=None)
    rc, out, err = comp.finish(90.0)
    px4.stop()
    logs = px4.ulogs()
    assert logs, "PX4 wrote no ULog:\n" + px4.output()[-2000:]
    ulog = px4sitl.load_ulog(logs[-1])
    states = px4sitl.nav_states(ulog)
    t_off = next(t for t, n, _ in states if n == NAV_STATE_OFFBOARD)
    # landed, not aborted: the companion says so, and PX4 never left OFFBOARD (an abort hands the
    # vehicle to PX4's Hold) and disarmed on the ground by its own rules
    assert rc == 0 and "landed and disarmed" in out, f"exit {rc}:\n{err[-3000:]}"
    assert "handed_to_px4" not in err, err[-3000:]
    assert {n for t, n, _ in states if t >= t_off} == {NAV_STATE_OFFBOARD}, states
    fault = px4sitl.disarm_fault(ulog)
    assert fault is None, fault
    t_contact = ground_contact_s(ulog, t_off)
    t_cut = companion_cut_start_s(log)
    t_px4_cut = thrust_cut_s(ulog, t_off)
    td = px4sitl.ground_truth_touchdown(ulog, int(t_off * 1e6))
    print("\n" + td.line("px4 default config takeover")
          + f"; cut began {t_cut - t_contact:+.3f} s after contact (companion), PX4's thrust < "
          f"{CUT_THRUST_NORM} from {'never' if t_px4_cut is None else f'{t_px4_cut - t_contact:+.3f} s'}")
    assert t_cut >= t_contact, f"the companion cut {t_contact - t_cut:.3f} s before ground contact"
    assert t_px4_cut is not None and t_px4_cut >= t_contact, \
        f"PX4's thrust cut (< {CUT_THRUST_NORM} for {CUT_HOLD_S} s) at {t_px4_cut} vs contact {t_contact:.3f}"
    assert td.v_down_m_s <= MAX_TOUCHDOWN_DOWN_M_S, td


class SihQuadxSitl(autopilots.SitlAutopilot):
    """Our SITL (``autopilots.SitlAutopilot``) flying ``sitl/vehicles/sih_quadx.toml``: SIH's
    airframe on four feet 0.08 m below the CoM, where the default config expects 0.12 m."""

    def start(self) -> None:
        import subprocess
        args = [px4sitl.PY, "-m", "sitl", "--start", "ground", "--instance", str(self.instance),
                "--vehicle", "sih_quadx", "--result", str(self.result_path), "--duration", "900"]
        for k, v in self.params.items():
            args += ["--param", f"{k}={v}"]
        with open(self.out_path, "wb") as out:
            self.proc = subprocess.Popen(args, env=px4sitl.companion_env(), stdout=out,
                                         stderr=subprocess.STDOUT, cwd=str(px4sitl.REPO))


def test_default_config_on_our_sitl_sih_vehicle_cuts_after_the_feet_touch(tmp_path: Path) -> None:
    """What SIH (a point) cannot check: the same default-config takeover on SIH's airframe with a
    real gear whose feet touch 4 cm before the configured gear would. Our SITL's plant times the
    first foot's contact exactly and measures the speed along the ground normal there."""
    ap = autopilots.started(SihQuadxSitl(px4sitl.free_instance(), tmp_path, params=dict(BASE_PARAMS)),
                            "our SITL (sih_quadx)")
    try:
        gcs = ap.gcs()
        gcs.take_off_to_hover(1.5)
        log = tmp_path / "fly.mcap"
        comp = Companion(ap, "--takeover", "--slope-roll-deg", "0", log=log, config=None)
        rc, out, err = comp.finish(90.0)
    finally:
        ap.stop()
    assert rc == 0 and "landed and disarmed" in out, f"exit {rc}:\n{err[-3000:]}\n{ap.output()[-2000:]}"
    assert "handed_to_px4" not in err, err[-3000:]
    assert autopilots.landed_disarmed(ap)
    modes = autopilots.after(autopilots.history(ap), "OFFBOARD")
    assert modes == ["OFFBOARD"], modes
    r = ap.result()
    t_contact = r["touchdown_time_s"]
    t_cut = companion_cut_start_s(log)
    print(f"\nsitl sih_quadx default config takeover: touchdown {r['normal_speed_mps']:.3f} m/s along the "
          f"normal, attitude {r['attitude_error_rad'] * 1e3:.1f} mrad; cut began {t_cut - t_contact:+.3f} s "
          f"after the first foot touched (our SITL's plant)")
    assert t_cut >= t_contact, f"the companion cut {t_contact - t_cut:.3f} s before the first foot touched"
    assert r["normal_speed_mps"] <= MAX_TOUCHDOWN_DOWN_M_S, r
    assert not r["tipped"], r
