"""companion campaign: a Monte Carlo landing campaign on the lockstep SITL, scaled out on Dask.

Each run is one lockstep landing (``companion demo``'s path: real MAVLink bytes, the PX4-like SITL)
with conditions drawn from the envelope (a TOML file; the shipped defaults: slope inclination
0-25 deg towards any azimuth, foot friction mu 0.5-0.9, mass / inertia +-20 %, thrust coefficient
+-15 %, CoM offset up to 10 mm, wind 0-3 m/s with gusts, sensor noise x0.5-2, latency 0-40 ms to PX4
and 0-20 ms back, start height 0.7-1.5 m, attitude / rate kick at t0, yaw misalignment +-15 deg;
--envelope stress: inclination to 35 deg, mu 0.4-1.0, latency to 60 ms, for finding the edge),
seeded from (--seed, run index): the same seed gives the same
conditions and the same landings. Success is judged on the SITL's ground truth
(harness.campaign.success).

Writes to --out: runs.csv (one row per run: seed, conditions, verdict, metrics, replay command),
summary.json / summary.md (success rate with Wilson and Clopper-Pearson intervals and the one-sided
Wilson lower bound, first-attempt success (no go-around) separately, p50/p95/p99 of
every metric, where in the envelope it fails, the worst runs with the command replaying each),
PNG plots (edge_maps.png: success over inclination x latency and inclination x friction, with the
friction angle atan(mu) drawn), and the envelope(s) used. --sweep KEY=V1,V2,... runs the same seeds once per value
(a condition of the envelope, "rc", or any config key such as controller.rc_f_roll) and compares
them pairwise. --replay SEED:INDEX re-runs one landing here, bit for bit.

Examples:
  companion campaign --runs 200 --seed 1 --out out/campaign
  companion campaign --runs 100 --seed 1 --out out/lat --sweep latency_ms=0,15,30
  companion campaign --runs 500 --seed 2 --out out/big --scheduler tcp://scheduler-host:8786
  companion campaign --replay 1:17 --envelope out/campaign/envelope.toml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import platform
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.config import AppConfig, parse_override
from companion.errors import CompanionError, ConfigError
from harness.campaign.engine import ClusterSpec, EngineError, n_workers_of, open_client, run_tasks
from harness.campaign.envelope import (
    CONDITIONS,
    Envelope,
    code_changed_since,
    code_fingerprint,
    load_envelope,
    sample_conditions,
)
from harness.campaign.progress import Progress, format_duration
from harness.campaign.report import (
    summarize,
    summary_markdown,
    write_csv,
    write_parquet,
    write_plots,
)
from harness.campaign.run import LandingSpec, RunTask, campaign_config, parse_campaign_run, replay_campaign_run
from harness.metrics import demo_table, json_safe

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="companion campaign", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20, help="landings per variant (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    ap.add_argument("--first-index", type=int, default=0,
                    help="run indices are FIRST..FIRST+RUNS-1 (extend or split a campaign; default 0)")
    ap.add_argument("--out", metavar="DIR", help="output directory (created)")
    ap.add_argument("--envelope", metavar="FILE|NAME",
                    help="envelope TOML, or a shipped one by name: default, stress (default: default)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="use a running Dask cluster, e.g. tcp://host:8786, instead of a LocalCluster")
    ap.add_argument("--in-process", action="store_true",
                    help="LocalCluster workers as threads of this process (tests, debugging)")
    ap.add_argument("--timeout-s", type=float, default=120.0,
                    help="wall-clock limit of one landing, s (default 120); the simulated-time limit "
                         "is the envelope's run.max_sim_s")
    ap.add_argument("--retries", type=int, default=2, help="retries of a task whose worker died or that "
                                                             "raised (default 2)")
    ap.add_argument("--sweep", metavar="KEY=V1,V2,...",
                    help="run the same seeds once per value: an envelope condition, rc, or a config key")
    ap.add_argument("--no-rc", action="store_true", help="robust compensator off")
    ap.add_argument("--config", metavar="FILE", help="application config TOML")
    ap.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                    help="override one config value (repeatable)")
    ap.add_argument("--worst", type=int, default=10, help="worst runs listed in the summary (default 10)")
    ap.add_argument("--confidence", type=float, default=0.95, help="confidence level (default 0.95)")
    ap.add_argument("--parquet", action="store_true", help="also write runs.parquet (needs pyarrow)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    ap.add_argument("--replay", metavar="SEED:INDEX", help="re-run one campaign landing here and print it")
    ap.add_argument("--log", metavar="FILE.mcap", help="with --replay: record an MCAP log of the landing")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


# --------------------------------------------------------------------------- variants
@dataclass(frozen=True)
class Variant:
    """One arm of a sweep (the only arm without ``--sweep``)."""

    label: str                      # "" or "key=value"
    value: Any
    envelope: Envelope
    cfg: AppConfig
    rc: bool
    sets: tuple[str, ...]           # --set arguments a replay needs (the user's and the sweep's)
    envelope_file: Path


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "on", "yes"):
        return True
    if t in ("0", "false", "off", "no"):
        return False
    raise ConfigError(f"--sweep rc={text!r}: expected on/off or true/false")


def _safe_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", label)


def build_variants(args: argparse.Namespace, out: Path) -> tuple[list[Variant], str | None]:
    """The sweep's variants (validated: every config is loaded here, before any run)."""
    envelope = load_envelope(args.envelope)
    user_sets = tuple(args.set)
    base_cfg = campaign_config(envelope, args.config, user_sets)
    rc = not args.no_rc
    base_file = out / "envelope.toml"
    if not args.sweep:
        return [Variant("", None, envelope, base_cfg, rc, user_sets, base_file)], None
    if "=" not in args.sweep:
        raise ConfigError(f"--sweep {args.sweep!r}: expected KEY=V1,V2,...")
    key, raw = args.sweep.split("=", 1)
    key = key.strip()
    values = [v.strip() for v in raw.split(",") if v.strip()]
    if not values:
        raise ConfigError(f"--sweep {args.sweep!r}: no values")
    if len(set(values)) != len(values):
        raise ConfigError(f"--sweep {args.sweep!r}: repeated values")
    variants = []
    for v in values:
        label = f"{key}={v}"
        if key in CONDITIONS:
            try:
                x = float(v)
            except ValueError:
                raise ConfigError(f"--sweep {label}: expected a number") from None
            env = envelope.with_fixed(key, x)
            variants.append(Variant(label, x, env, base_cfg, rc, user_sets,
                                    out / f"envelope_{_safe_name(label)}.toml"))
        elif key == "rc":
            variants.append(Variant(label, _bool(v), envelope, base_cfg, _bool(v), user_sets, base_file))
        else:
            k, val = parse_override(label)
            cfg = campaign_config(envelope, args.config, user_sets, {k: val})
            variants.append(Variant(label, val, envelope, cfg, rc, user_sets + (label,), base_file))
    return variants, key


# --------------------------------------------------------------------------- replay command
def replay_command(seed: int, index: int, variant: Variant, config: str | None, *,
                   demo_form: bool = True) -> str:
    """The exact command that re-runs one landing of the campaign, bit for bit (``companion demo
    --campaign-run``, or with ``demo_form=False`` this module's ``--replay``)."""
    if demo_form:
        cmd = ["companion", "demo", "--campaign-run", f"{seed}:{index}"]
    else:
        cmd = ["python", "-m", "harness.campaign", "--replay", f"{seed}:{index}"]
    cmd += ["--envelope", str(variant.envelope_file.resolve())]
    if config:
        cmd += ["--config", str(Path(config).resolve())]
    for s in variant.sets:
        cmd += ["--set", s]
    if not variant.rc:
        cmd.append("--no-rc")
    return shlex.join(cmd)


# --------------------------------------------------------------------------- main
def _replay(args: argparse.Namespace) -> int:
    from companion.recording.base import NullRecorder
    seed, index = parse_campaign_run(args.replay)
    changed = code_changed_since(load_envelope(args.envelope))
    if changed:
        print(f"companion campaign --replay: warning: {changed}", file=sys.stderr)
    cfg = campaign_config(load_envelope(args.envelope), args.config, args.set)
    rec: Any = NullRecorder()
    if args.log:
        from companion.recording.mcap_recorder import McapRecorder
        rec = McapRecorder(args.log)
    try:
        res, row = replay_campaign_run(seed, index, args.envelope, cfg, rc=not args.no_rc, recorder=rec)
    finally:
        rec.close()
    c = sample_conditions(seed, index, load_envelope(args.envelope))
    print(f"campaign run {seed}:{index}: slope {c.slope_inclination_deg:.2f}° falling towards "
          f"{c.slope_azimuth_deg:.0f}° ({c.slope_roll_deg:.2f}° roll / {c.slope_pitch_deg:.2f}° pitch), "
          f"friction mu {c.friction_mu:.2f}, "
          f"from {c.start_height_m:.2f} m, mass x{c.mass_factor:.3f}, thrust coeff x{c.thrust_coeff_factor:.3f}, "
          f"CoM offset {1e3 * c.com_offset_m:.1f} mm, wind {c.wind_speed_m_s:.2f} m/s, latency {c.latency_ms:.1f} ms")
    print(demo_table([(f"run {index}", res.metrics)]))
    verdict = "SUCCESS" if row["success"] else f"FAILURE ({row['failures']})"
    print(f"verdict: {verdict}" + (f"; {row['reason']}" if row.get("reason") else ""))
    if args.log:
        print(f"log: {args.log}")
    if args.json:
        print(json.dumps(json_safe(row)))
    return EXIT_OK if row["success"] else EXIT_FAILED


def _campaign(args: argparse.Namespace) -> int:
    if not args.out:
        raise ConfigError("--out DIR is required (or --replay SEED:INDEX)")
    if args.runs < 1:
        raise ConfigError(f"--runs {args.runs}: expected >= 1")
    if args.seed < 0 or args.first_index < 0:
        raise ConfigError("--seed and --first-index: expected integers >= 0")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        raise ConfigError(f"--timeout-s {args.timeout_s}: expected > 0")
    if not (0.5 <= args.confidence < 1.0):
        raise ConfigError(f"--confidence {args.confidence}: expected in [0.5, 1)")
    out = Path(args.out)
    variants, sweep_key = build_variants(args, out)
    cluster = ClusterSpec(args.scheduler, args.workers, processes=not args.in_process, retries=args.retries)
    out.mkdir(parents=True, exist_ok=True)
    fingerprint = code_fingerprint()
    for v in variants:
        v.envelope_file.write_text(dataclasses.replace(v.envelope, code_fingerprint=fingerprint).to_toml())
    indices = range(args.first_index, args.first_index + args.runs)
    vehicles = {v.label: v.envelope.vehicle_file() for v in variants}
    tasks = [RunTask(LandingSpec(args.seed, i, sample_conditions(args.seed, i, v.envelope), v.envelope.max_sim_s,
                                 v.rc, vehicles[v.label]), v.cfg, v.label, args.timeout_s)
             for v in variants for i in indices]
    by_label = {v.label: v for v in variants}
    t_start = time.perf_counter()
    progress = Progress(len(tasks), enabled=not args.no_progress)
    with open_client(cluster) as client:
        workers = n_workers_of(client)
        t_submit = time.perf_counter()
        progress.t0 = progress.clock()
        rows = run_tasks(client, tasks, retries=args.retries, on_row=lambda r: progress.update(bool(r["success"])))
        t_done = time.perf_counter()
    progress.close()
    interrupted = len(rows) < len(tasks)
    order = {v.label: j for j, v in enumerate(variants)}
    rows.sort(key=lambda r: (order.get(r["variant"], 0), r["index"]))
    for r in rows:
        r["replay"] = replay_command(args.seed, r["index"], by_label[r["variant"]], args.config)
    run_s = t_done - t_submit
    extra = {
        "seed": args.seed, "first_index": args.first_index, "runs_requested": len(tasks),
        "interrupted": interrupted, "workers": workers, "cluster": cluster.describe(),
        "wall_s": t_done - t_start, "run_phase_s": run_s,
        "landings_per_min": 60.0 * len(rows) / run_s if run_s > 0 else math.nan,
        "timeout_s": args.timeout_s, "max_sim_s": variants[0].envelope.max_sim_s,
        "out": str(out.resolve()), "python": platform.python_version(), "code_fingerprint": fingerprint,
        **code_version(),
    }
    summary = summarize(rows, variants[0].envelope, confidence=args.confidence, worst=args.worst,
                        variants=[(v.label, v.value) for v in variants] if sweep_key else (),
                        sweep_key=sweep_key, extra=extra)
    write_csv(rows, out / "runs.csv")
    files = ["runs.csv"]
    if args.parquet:
        if write_parquet(rows, out / "runs.parquet"):
            files.append("runs.parquet")
        else:
            log.warning("--parquet: pyarrow is not installed; only runs.csv written")
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")
    md = summary_markdown(summary)
    (out / "summary.md").write_text(md)
    files += ["summary.json", "summary.md"]
    if not args.no_plots and rows:
        files += write_plots(rows, out, summary)
    summary["files"] = files
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1) + "\n")
    print(_short_text(summary))
    print(f"wrote {', '.join(files)} to {out}")
    if args.json:
        print(json.dumps(json_safe(summary)))
    return EXIT_FAILED if interrupted else EXIT_OK


def code_version() -> dict[str, Any]:
    """The git commit of the code the campaign ran (read-only git calls; empty outside a checkout)."""
    import subprocess
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_head": head, "git_dirty": dirty}


def _short_text(s: dict[str, Any]) -> str:
    md = summary_markdown(s)
    # the console gets everything but the long metric table
    head, _, rest = md.partition("## Metrics")
    _, _, worst = rest.partition("## Worst runs")
    return (head + "## Worst runs" + worst).rstrip() + (
        f"\n\n{s['runs']} landings in {format_duration(s['wall_s'])} "
        f"({s['landings_per_min']:.1f} landings/min on {s['workers']} workers)")


def main_campaign(argv: list[str] | None = None) -> int:
    """Entry point of ``companion campaign`` (``argv`` without the subcommand); returns the exit code:
    0 campaign done, 1 interrupted (or, with --replay, the landing failed), 2 usage/config error."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:   # `companion campaign -- --runs ...` (argparse REMAINDER workaround)
        argv = argv[1:]
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:   # --help, or a usage error argparse already printed
        return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_USAGE
    if not logging.getLogger().handlers:
        logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _replay(args) if args.replay else _campaign(args)
    except (CompanionError, EngineError) as exc:
        print(f"companion campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_FAILED
