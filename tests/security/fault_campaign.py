"""Fault campaign (not collected by pytest): many seeded runs per fault, a table of outcomes.

    python tests/security/fault_campaign.py lockstep --runs 10          # minutes
    python tests/security/fault_campaign.py realtime --runs 3           # ~20 s wall per run
    python tests/security/fault_campaign.py all --runs 5 --json out.json

Every run is MAVLink-signed (one key for both ends) with PX4's recommended failsafe settings
(COM_OF_LOSS_T 0.5 s, COM_OBL_RC_ACT 4 = Land). Outcome per run (``sec_util.classify`` on the
SITL truth after PX4's own logic ran on for 10-15 s): landed, landing (PX4 Land in progress),
holding, ground-armed (on the ground, armed, in Hold), FALL (tipped, touchdown > 1 m/s, or
disarmed in the air).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

RANK = ["landed", "landing", "holding", "holding-low", "ground-armed", "other", "no result", "FALL"]


def _rank(o: str) -> int:
    return RANK.index(o) if o in RANK else RANK.index("other")


def lockstep_scenarios():
    from harness.faultproxy import FaultSpec
    both = lambda sp: (sp, sp)  # noqa: E731
    return {
        "none (signed baseline)": dict(specs=both(FaultSpec())),
        "drop 5%": dict(specs=both(FaultSpec(drop=0.05))),
        "drop 20%": dict(specs=both(FaultSpec(drop=0.20))),
        "duplicate 10%": dict(specs=both(FaultSpec(duplicate=0.10))),
        "reorder 5%": dict(specs=both(FaultSpec(reorder=0.05))),
        "corrupt 2%": dict(specs=both(FaultSpec(corrupt=0.02))),
        "corrupt 10%": dict(specs=both(FaultSpec(corrupt=0.10))),
        "delay 20 ms + jitter 10 ms": dict(specs=both(FaultSpec(delay_s=0.02, jitter_s=0.01))),
        "delay 50 ms": dict(specs=both(FaultSpec(delay_s=0.05))),
        "all of drop5/dup5/reorder2/corrupt2": dict(specs=both(FaultSpec(drop=0.05, duplicate=0.05, reorder=0.02, corrupt=0.02))),
        "cut 0.2-5 s at a random phase": dict(cut=True),
        "companion frozen 0.2-5 s (lockstep model)": dict(stall=True),
        "companion dead at a random phase": dict(dead=True),
    }


def run_lockstep_one(name: str, sc: dict, seed: int) -> dict:
    import asyncio

    from companion.config import load_config
    from harness.faultproxy import FaultSpec, LockstepFaults
    from harness.lockstep import DemoOptions, LockstepRun
    from mavcommon.signing import apply_lockstep_signing
    from sec_util import FAILSAFE_PARAMS, KEY, PhaseTrigger, finish, stall_companion

    rng = np.random.default_rng(10_000 + seed)
    after, dur = float(rng.uniform(-2.0, 6.0)), float(rng.uniform(0.2, 5.0))
    up, down = sc.get("specs", (FaultSpec(), FaultSpec()))
    holder: dict = {}
    trig = None
    if sc.get("cut"):
        trig = PhaseTrigger(after, lambda run: holder["f"].cut(run.sim_ns * 1e-9, dur))
    elif sc.get("stall"):
        trig = PhaseTrigger(after, stall_companion(dur))
    elif sc.get("dead"):
        trig = PhaseTrigger(after, lambda run: holder["f"].cut(run.sim_ns * 1e-9, 1e9))
    f = LockstepFaults(up, down, rng=np.random.default_rng(seed), then=trig)
    holder["f"] = f
    run = LockstepRun(load_config(None, {}), DemoOptions(seed=seed, max_sim_s=45.0),
                      param_overrides=FAILSAFE_PARAMS, uplink_filter=f.uplink,
                      downlink_filter=f.downlink, on_step=f.on_step)
    apply_lockstep_signing(run, KEY)
    t = time.time()
    res = asyncio.run(run.run())
    outcome, truth = finish(run, res, extra_s=15.0)
    return {"fault": name, "seed": seed, "outcome": outcome, "mission_ok": res.mission.ok,
            "reason": res.mission.reason, "phase_s": after if trig else None,
            "duration_s": dur if trig and not sc.get("dead") else None,
            "fired": trig.fired_at is not None if trig else None,
            "normal_speed_mps": truth.get("normal_speed_mps"), "mode": truth.get("mode"),
            "failsafe_events": len(truth.get("failsafe_events") or []),
            "sig_rejected_sitl": truth["link"]["default"].get("rx_sig_rejected", 0),
            "sig_rejected_companion": run.link.codec.stats.rejected_signature,
            "wall_s": round(time.time() - t, 2)}


def realtime_scenarios():
    from harness.faultproxy import FaultSpec
    return {
        "none (signed, real time)": {},
        "proxy drop 10%": dict(up=FaultSpec(drop=0.1), down=FaultSpec(drop=0.1)),
        "proxy duplicate 10%": dict(up=FaultSpec(duplicate=0.1), down=FaultSpec(duplicate=0.1)),
        "proxy reorder 5%": dict(up=FaultSpec(reorder=0.05), down=FaultSpec(reorder=0.05)),
        "proxy corrupt 5%": dict(up=FaultSpec(corrupt=0.05), down=FaultSpec(corrupt=0.05)),
        "proxy delay 20 ms + jitter 10 ms": dict(up=FaultSpec(delay_s=0.02, jitter_s=0.01),
                                                 down=FaultSpec(delay_s=0.02, jitter_s=0.01)),
        "proxy cut 0.2-5 s at a random phase": dict(cut=True),
        "SIGSTOP/SIGCONT companion 0.2-5 s": dict(stop=True),
        "SIGKILL companion at a random phase": dict(kill=True),
    }


def run_realtime_one(name: str, sc: dict, seed: int, workdir: Path) -> dict:
    from rt_harness import run_realtime
    from sec_util import write_key

    rng = np.random.default_rng(20_000 + seed)
    after, dur = float(rng.uniform(0.0, 7.5)), float(rng.uniform(0.2, 5.0))   # s after OFFBOARD
    d = workdir / f"{name.split()[0]}_{seed}"
    d.mkdir(parents=True, exist_ok=True)
    key = write_key(d / "key.hex")
    kw: dict = {}
    if "up" in sc:
        kw.update(up=sc["up"], down=sc["down"])
    if sc.get("cut"):
        kw["phase_cut"] = (after, dur)
    if sc.get("stop"):
        kw["stop_at"] = (after, dur)
    if sc.get("kill"):
        kw["kill_at"] = after
    r = run_realtime(d, seed=seed, key_file=key, **kw)
    tr = r.truth
    return {"fault": name, "seed": seed, "outcome": r.outcome, "companion_rc": r.companion_rc,
            "reason": "" if r.companion_rc == 0 else (
                "killed" if r.companion_rc == -9 else
                next((ln for ln in reversed(r.companion_err.strip().splitlines()) if "companion fly:" in ln),
                     (r.companion_err.strip().splitlines() or [""])[-1])[:160]),
            "phase_s": after if kw.get("phase_cut") or kw.get("stop_at") or kw.get("kill_at") is not None else None,
            "duration_s": dur if (kw.get("phase_cut") or kw.get("stop_at")) else None,
            "fired": r.fault_at_s is not None if (sc.get("stop") or sc.get("kill")) else None,
            "normal_speed_mps": tr.get("normal_speed_mps"), "mode": tr.get("mode"),
            "failsafe_events": len(tr.get("failsafe_events") or []),
            "sig_rejected_sitl": (tr.get("link") or {}).get("default", {}).get("rx_sig_rejected", 0),
            "log_readable": r.log_ok, "log_ticks": r.log_ticks, "log_truncated": r.log_truncated,
            "wall_s": round(r.wall_s, 1)}


def table(rows: list[dict]) -> str:
    by = collections.OrderedDict()
    for r in rows:
        by.setdefault(r["fault"], []).append(r)
    out = ["| fault | runs | outcomes | worst case |", "|---|---|---|---|"]
    for fault, rs in by.items():
        cnt = collections.Counter(r["outcome"] for r in rs)
        worst = max(rs, key=lambda r: (_rank(r["outcome"]), _nz(r.get("normal_speed_mps"))))
        ns = worst.get("normal_speed_mps")
        w = f"{worst['outcome']} (seed {worst['seed']}"
        if worst.get("phase_s") is not None:
            w += f", at {worst['phase_s']:+.1f} s"
        if worst.get("duration_s"):
            w += f" for {worst['duration_s']:.1f} s"
        if ns is not None and ns == ns:
            w += f", touchdown {ns:.2f} m/s"
        if worst.get("log_readable") is not None:
            w += f", log {'readable' if worst['log_readable'] else 'UNREADABLE'}"
        w += f"; {worst.get('reason') or 'mission ok'}"[:120] + ")"
        oc = ", ".join(f"{k} {v}" for k, v in sorted(cnt.items(), key=lambda kv: _rank(kv[0])))
        out.append(f"| {fault} | {len(rs)} | {oc} | {w} |")
    return "\n".join(out)


def _nz(v) -> float:
    return v if isinstance(v, (int, float)) and v == v and not math.isinf(v) else -1.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["lockstep", "realtime", "all"])
    ap.add_argument("--runs", type=int, default=5, help="seeds per fault")
    ap.add_argument("--only", action="append", default=[], help="substring of fault names to run")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    logging.disable(logging.CRITICAL)
    rows: list[dict] = []
    work = Path(tempfile.mkdtemp(prefix="faults_"))
    if args.mode in ("lockstep", "all"):
        for name, sc in lockstep_scenarios().items():
            if args.only and not any(o in name for o in args.only):
                continue
            for seed in range(args.runs):
                rows.append(run_lockstep_one(f"lockstep: {name}", sc, seed))
                print(json.dumps(rows[-1]), flush=True)
    if args.mode in ("realtime", "all"):
        for name, sc in realtime_scenarios().items():
            if args.only and not any(o in name for o in args.only):
                continue
            for seed in range(args.runs):
                rows.append(run_realtime_one(f"real time: {name}", sc, seed, work))
                print(json.dumps(rows[-1]), flush=True)
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 1 if any(r["outcome"] == "FALL" for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
