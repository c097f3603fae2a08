"""Long fuzzing run of the parsers (not collected by pytest; run by hand or in a nightly job).

    python tests/security/fuzz_long.py --seconds 120            # every target, 120 s each
    python tests/security/fuzz_long.py --engine hypothesis codec sitl

Engine ``atheris`` (coverage-guided libFuzzer, ``pip install atheris``) runs each target in its own
process with the companion / sitl / pymavlink modules instrumented; a crash leaves the input in
``--artifacts`` (``crash-*``) and is reported. Engine ``hypothesis`` (always available) runs
``max_examples`` examples per target. The summary lists, per target: inputs tried, crashes, time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _atheris_child(target: str, libfuzzer_args: list[str]) -> None:
    import logging

    import atheris

    logging.disable(logging.CRITICAL)
    import fuzz_targets as ft
    fn = ft.TARGETS[target]
    fn(b"")            # import everything the target touches (and build cached fixtures) ...
    atheris.instrument_all()   # ... then instrument it all (the editable install's import
    #                            finder bypasses atheris.instrument_imports)
    atheris.Setup([sys.argv[0], *libfuzzer_args], fn)
    atheris.Fuzz()


def run_atheris(target: str, seconds: int, artifacts: Path) -> dict:
    artifacts.mkdir(parents=True, exist_ok=True)
    corpus = artifacts / f"corpus_{target}"
    corpus.mkdir(exist_ok=True)
    cmd = [sys.executable, __file__, "--_child", target, "--",
           f"-max_total_time={seconds}", f"-artifact_prefix={artifacts}/{target}-",
           "-rss_limit_mb=2048", "-timeout=10", "-print_final_stats=1", str(corpus)]
    t0 = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True)
    out = p.stdout + p.stderr
    runs = re.findall(r"stat::number_of_executed_units:\s*(\d+)", out)
    n = int(runs[-1]) if runs else max([int(x) for x in re.findall(r"#(\d+)", out)] or [0])
    cov = re.findall(r"cov: (\d+)", out)
    crashes = sorted(str(c) for c in artifacts.glob(f"{target}-crash-*"))
    timeouts = sorted(str(c) for c in artifacts.glob(f"{target}-timeout-*"))
    res = {"target": target, "engine": "atheris", "inputs": n, "seconds": round(time.time() - t0, 1),
           "coverage_edges": int(cov[-1]) if cov else None, "exit": p.returncode,
           "crashes": crashes, "timeouts": timeouts}
    if p.returncode not in (0,) and not crashes:
        res["tail"] = out[-2000:]
    if crashes or timeouts:
        res["tail"] = out[-4000:]
    return res


def run_hypothesis(target: str, seconds: int, max_examples: int) -> dict:
    import logging

    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    import fuzz_targets as ft

    logging.disable(logging.CRITICAL)
    fn = ft.TARGETS[target]
    count = [0]
    failures: list[str] = []
    t0 = time.time()

    @settings(max_examples=max_examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.binary(max_size=2000))
    def prop(data: bytes) -> None:
        if time.time() - t0 > seconds:
            return
        count[0] += 1
        fn(data)

    try:
        prop()
    except Exception as exc:  # noqa: BLE001 - report any escape
        failures.append(f"{type(exc).__name__}: {exc}"[:2000])
    return {"target": target, "engine": "hypothesis", "inputs": count[0],
            "seconds": round(time.time() - t0, 1), "crashes": failures}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_child"]:
        target = argv[1]
        rest = argv[3:] if argv[2:3] == ["--"] else argv[2:]
        _atheris_child(target, rest)
        return 0
    import fuzz_targets as ft

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("targets", nargs="*", default=list(ft.TARGETS), help=", ".join(ft.TARGETS))
    ap.add_argument("--engine", choices=["auto", "atheris", "hypothesis"], default="auto")
    ap.add_argument("--seconds", type=int, default=60, help="per target")
    ap.add_argument("--max-examples", type=int, default=1_000_000, help="hypothesis engine")
    ap.add_argument("--artifacts", default=str(Path(os.environ.get("TMPDIR", "/tmp")) / "slope_fuzz"))
    ap.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    args = ap.parse_args(argv)
    engine = args.engine
    if engine == "auto":
        try:
            import atheris  # noqa: F401
            engine = "atheris"
        except ImportError:
            engine = "hypothesis"
    results = []
    for t in args.targets:
        r = (run_atheris(t, args.seconds, Path(args.artifacts)) if engine == "atheris"
             else run_hypothesis(t, args.seconds, args.max_examples))
        results.append(r)
        print(f"{t:8s} {r['engine']:10s} inputs={r['inputs']:>9} time={r['seconds']:>6}s "
              f"crashes={len(r['crashes'])}" + (f" cov={r.get('coverage_edges')}" if r.get("coverage_edges") else ""),
              flush=True)
        if r.get("tail") and (r["crashes"] or r.get("timeouts")):
            print(r["tail"], flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 1 if any(r["crashes"] or r.get("timeouts") for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
