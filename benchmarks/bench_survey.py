"""Issue 18 table: the slope survey's normal error and the landing with ``--slope auto`` vs the slope given.

Grid: inclinations x seeds, each seed at its own random fall-line azimuth (``numpy`` generator seeded
with ``--azimuth-seed``), 2 m/s wind + 0.5 m/s gusts by default, the SITL's noise; the companion's
prior level (the slope unknown to it). Every run is a full lockstep mission (see
:mod:`harness.survey_bench`); ``--sensors 1`` flies the vehicle's one downward rangefinder,
``--sensors 4`` (default) three more tilted 20° outwards.

Usage::

    python benchmarks/bench_survey.py --seeds 10 --inclination 0 10 20 25 [--no-given] [--json out.json]

Prints per inclination: the normal error p50 / p95 / max (mrad), the fit's 1-sigma, the survey's
duration, runs landed ok (auto / given) and the touchdown attitude error auto vs given (mean, and the
mean and max per-seed difference); ``--json`` writes every run.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from harness.metrics import json_safe
from harness.survey_bench import SurveyCase, fly


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inclination", type=float, nargs="+", default=[0.0, 10.0, 20.0, 25.0], help="deg")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--azimuth-seed", type=int, default=18)
    ap.add_argument("--wind", type=float, default=2.0, help="m/s, steady from the north")
    ap.add_argument("--gust", type=float, default=0.5, help="m/s, gust std")
    ap.add_argument("--sensors", type=int, choices=[1, 4], default=4)
    ap.add_argument("--no-given", action="store_true", help="skip the landings with the slope given")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="companion config override (auto)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from companion.config import parse_override
    from harness.survey_bench import TILTED_EXTRAS
    extra = dict(parse_override(s) for s in args.set)
    az_rng = np.random.default_rng(args.azimuth_seed)
    runs = []
    print("incl  normal error p50/p95/max (mrad)  1-sigma mean  survey s  ok auto/given  "
          "attitude auto/given mean (mrad)  diff mean/max")
    for incl in args.inclination:
        rows = []
        for seed in range(args.seed0, args.seed0 + args.seeds):
            az = float(az_rng.uniform(0.0, 360.0))
            case = SurveyCase(incl, az, seed, TILTED_EXTRAS if args.sensors == 4 else (),
                              wind_m_s=args.wind, gust_m_s=args.gust)
            a = fly(case, "auto", extra)
            g = None if args.no_given else fly(case, "given")
            rows.append({"inclination_deg": incl, "azimuth_deg": az, "seed": seed, "auto": a, "given": g})
            print(f"  seed {seed} az {az:5.1f}: err {1e3 * (a.get('slope_estimate_error_rad') or np.nan):.2f} mrad, "
                  f"auto {a['landed_ok']} {1e3 * (a.get('touchdown_attitude_error_rad') or np.nan):.2f} mrad"
                  + (f", given {g['landed_ok']} {1e3 * (g.get('touchdown_attitude_error_rad') or np.nan):.2f} mrad"
                     if g else "") + (f" [{a['mission_reason']}]" if a["mission_reason"] else ""),
                  file=sys.stderr, flush=True)
        runs.extend(rows)
        err = np.array([r["auto"].get("slope_estimate_error_rad") or np.nan for r in rows]) * 1e3
        std = np.array([r["auto"].get("slope_estimate_std_rad") or np.nan for r in rows]) * 1e3
        dur = np.array([r["auto"].get("survey_s") or np.nan for r in rows])
        ok_a = sum(bool(r["auto"]["landed_ok"]) for r in rows)
        att_a = np.array([r["auto"].get("touchdown_attitude_error_rad") or np.nan for r in rows]) * 1e3
        line = (f"{incl:4.0f}  {np.nanpercentile(err, 50):6.2f} / {np.nanpercentile(err, 95):6.2f} / "
                f"{np.nanmax(err):6.2f}          {np.nanmean(std):5.2f}       {np.nanmean(dur):5.1f}  ")
        if args.no_given:
            line += f"{ok_a:2d}/{len(rows)}  -   {np.nanmean(att_a):6.2f} / -"
        else:
            ok_g = sum(bool(r["given"]["landed_ok"]) for r in rows)
            att_g = np.array([r["given"].get("touchdown_attitude_error_rad") or np.nan for r in rows]) * 1e3
            d = att_a - att_g
            line += (f"{ok_a:2d}/{ok_g:2d} of {len(rows)}   {np.nanmean(att_a):6.2f} / {np.nanmean(att_g):6.2f}"
                     f"                {np.nanmean(d):+6.2f} / {np.nanmax(np.abs(d)):5.2f}")
        print(line, flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(json_safe(runs), fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
