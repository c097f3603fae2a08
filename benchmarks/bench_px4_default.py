"""Default-config takeovers on real PX4 SIH, A/B interleaved: landed / aborted, touchdown, cut timing.

Each flight is what ``tests/px4/test_default_config.py`` flies (a fresh PX4 SIH instance, take-off
to 1.5 m, ``companion fly --takeover --slope-roll-deg 0`` with no vehicle file), measured from
both records: PX4's ULog (SIH ground truth: contact, speed down, tilt, drift; its thrust setpoint;
its modes) and the companion's MCAP (abort reason, when its cut began, the largest roll/pitch
error against the reference during the landing, its loop lateness). With ``--alternate ARGS``
every second flight adds those ``companion fly`` arguments (e.g. a ``--set`` of the change under
test turned off), so both variants see the same machine load. Real time: ~30 s per flight.

Usage::

    PX4_SITL_INSTANCES=4,5,6 python benchmarks/bench_px4_default.py --flights 12 --out /tmp/bpx4 \\
        --alternate "--set controller.lateral.max_correction_tilt_rad=inf"

Prints one JSON object per flight, then a summary per variant.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _px4_helpers() -> tuple[Any, Any, dict[str, float]]:
    """tests/px4's launcher and the test's own measurements (imported on use: ``benchmarks/run.py``
    imports every ``bench_*`` module to find its groups; this one is a script, not a group)."""
    sys.path.insert(0, str(REPO / "tests" / "px4"))
    import px4sitl
    import test_default_config as tdc
    from conftest import BASE_PARAMS
    return px4sitl, tdc, BASE_PARAMS


def _mcap_figures(log: Path) -> dict[str, float]:
    from companion.recording.log_reader import read_log
    run = read_log(log, keep_topics=["/control/diag", "/loop/timing"])
    landing = [m for _, m in run.messages("/control/diag") if m.get("phase") == 1.0]
    out: dict[str, float] = {}
    if landing:
        err = max(max(abs(m["y_roll"] - m["y_ref_roll"]), abs(m["y_pitch"] - m["y_ref_pitch"])) for m in landing)
        out["max_att_err_deg"] = round(math.degrees(err), 1)
    late = [m["lateness_us"] for _, m in run.messages("/loop/timing")]
    if late:
        out["late_p99_ms"] = round(float(np.percentile(late, 99)) * 1e-3, 1)
    return out


def fly_once(px4_dir: Path, root: Path, base: Path, extra: list[str]) -> dict[str, Any]:
    px4sitl, tdc, BASE_PARAMS = _px4_helpers()
    px4 = px4sitl.Px4(px4_dir, root, px4sitl.free_instance(), base, params=dict(BASE_PARAMS))
    px4.start()
    try:
        gcs = px4.gcs()
        gcs.wait_ready(30.0)
        gcs.take_off_to_hover(1.5)
        log = base / "fly.mcap"
        comp = px4sitl.Companion(px4, "--takeover", "--slope-roll-deg", "0", *extra, log=log, config=None)
        rc, out, err = comp.finish(90.0)
    finally:
        px4.stop()
    (base / "companion.err").write_text(err)
    ulog = px4sitl.load_ulog(px4.ulogs()[-1])
    states = px4sitl.nav_states(ulog)
    t_off = next(t for t, n, _ in states if n == px4sitl.NAV_STATE_OFFBOARD)
    res: dict[str, Any] = {
        "rc": rc, "landed": "landed and disarmed" in out,
        "aborted": next((ln.split("failsafe:")[-1].strip()[:120] for ln in err.splitlines() if "failsafe:" in ln), None),
        "contact": next((ln.split("touchdown")[-1].strip() for ln in err.splitlines() if "mission: touchdown " in ln), None),
        "px4_left_offboard": any(n != px4sitl.NAV_STATE_OFFBOARD for t, n, _ in states if t >= t_off),
    }
    td = px4sitl.ground_truth_touchdown(ulog, int(t_off * 1e6))
    res.update(v_down_m_s=round(td.v_down_m_s, 3), tilt_mrad=round(td.tilt_mrad, 1), drift_m=round(td.drift_m, 3))
    t_contact = tdc.ground_contact_s(ulog, t_off)
    try:
        res["companion_cut_after_contact_s"] = round(tdc.companion_cut_start_s(log) - t_contact, 3)
    except AssertionError:
        res["companion_cut_after_contact_s"] = None          # never cut (aborted)
    t_cut = tdc.thrust_cut_s(ulog, t_off)
    res["px4_cut_after_contact_s"] = None if t_cut is None else round(t_cut - t_contact, 3)
    res.update(_mcap_figures(log))
    return res


def summary(rows: list[dict[str, Any]]) -> None:
    for v in sorted({r["variant"] for r in rows}):
        rs = [r for r in rows if r["variant"] == v and "error" not in r]
        ok = [r for r in rs if r["landed"]]
        in_air = [r for r in ok if (r["companion_cut_after_contact_s"] or 0.0) < 0.0]
        print(f"variant {v}: {len(ok)}/{len(rs)} landed, {len(rs) - len(ok)} aborted, "
              f"{len(in_air)} cut before contact; v_down {sorted(r['v_down_m_s'] for r in ok)} m/s; "
              f"max attitude error in the landing {sorted(r.get('max_att_err_deg', math.nan) for r in rs)} deg")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flights", type=int, default=6)
    ap.add_argument("--out", type=Path, required=True, help="directory for each flight's PX4 work dir and logs")
    ap.add_argument("--alternate", default="", help="companion fly arguments of every second flight (variant B)")
    args = ap.parse_args()
    px4sitl, _, _ = _px4_helpers()
    px4_dir, why = px4sitl.find_px4_dir()
    if px4_dir is None:
        print(why, file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    root = px4sitl.runnable_root(px4_dir, args.out / "root")
    alt = shlex.split(args.alternate)
    rows = []
    for i in range(args.flights):
        variant = "B" if alt and i % 2 else "A"
        base = args.out / f"f{i}"
        base.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        try:
            r = fly_once(px4_dir, root, base, alt if variant == "B" else [])
        except Exception as exc:  # noqa: BLE001 - one broken flight must not end the series
            r = {"error": repr(exc)[:300]}
        r.update(i=i, variant=variant, wall_s=round(time.monotonic() - t0, 1), load1=round(os.getloadavg()[0], 1))
        print(json.dumps(r), flush=True)
        rows.append(r)
    summary(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
