"""The project's one benchmark entry point.

Every ``benchmarks/bench_*.py`` module defines ``GROUP`` (a name) and ``run() -> dict[str, float]``
(figure name -> value; figures are medians over repeats unless the name says otherwise). This
script runs the groups, prints a readable table, and prints one JSON object of every figure on its
last line. ``--only NAME`` runs one group (repeatable).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import pathlib
import sys
import time

# as `companion` does (cli.main): one BLAS thread, else OpenBLAS helper threads spin on small
# matrices and fight the loop for the two cores
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))


def discover() -> dict[str, object]:
    groups = {}
    for path in sorted(HERE.glob("bench_*.py")):
        try:
            mod = importlib.import_module(path.stem)
        except Exception as exc:  # a broken module is reported, the others still run
            print(f"{path.name}: cannot import: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        if not hasattr(mod, "GROUP") or not hasattr(mod, "run"):
            continue   # a helper script, not a group
        groups[mod.GROUP] = mod
    return groups


def main(argv: list[str] | None = None) -> int:
    groups = discover()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", choices=sorted(groups), help="run only this group")
    args = ap.parse_args(argv)
    selected = args.only or sorted(groups)
    figures: dict[str, float] = {}
    rows: list[tuple[str, str, str]] = []
    for name in selected:
        t0 = time.perf_counter()
        try:
            out = groups[name].run()
        except Exception as exc:  # a broken group is reported, the others still run
            print(f"group {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            figures[f"{name}_error"] = float("nan")
            continue
        for k, v in out.items():
            figures[k] = v
            rows.append((name, k, f"{v:.4g}" if isinstance(v, float) else str(v)))
        rows.append((name, "(group wall s)", f"{time.perf_counter() - t0:.1f}"))
    w0 = max([len(r[0]) for r in rows] + [5])
    w1 = max([len(r[1]) for r in rows] + [6])
    print(f"{'group':<{w0}}  {'figure':<{w1}}  value")
    for g, k, v in rows:
        print(f"{g:<{w0}}  {k:<{w1}}  {v}")
    print(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                      for k, v in figures.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
