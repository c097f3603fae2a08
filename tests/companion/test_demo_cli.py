"""The README's first command, as a user runs it: ``companion demo --compare --log demo.mcap``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from companion.recording.replay import read_log

REPO = Path(__file__).resolve().parents[2]

#: the keys issue 4 names for ``companion demo --json``
ISSUE_KEYS = ("landed_ok", "touchdown_attitude_error_rad", "touchdown_roll_error_rad", "height_error_at_tf_m",
              "roll_rmse_rad", "height_rmse_m", "normal_speed_mps", "landing_point_error_m", "sim_s", "wall_s")


def test_demo_compare_prints_the_table_writes_both_logs_and_json(tmp_path):
    log = tmp_path / "demo.mcap"
    r = subprocess.run([sys.executable, "-m", "companion", "demo", "--compare", "--log", str(log), "--json"],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("slope-lander demo: 10° roll / 0° pitch slope, from 1 m")
    header = lines[1].split()
    assert header[-4:] == ["RC", "on", "RC", "off"]
    table = {ln[:49].strip(): ln[49:].split() for ln in lines[3:] if len(ln) > 49 and not ln.startswith("log:")}
    assert table["landed ok"] == ["True", "True"]
    assert abs(float(table["touchdown attitude error vs slope (mrad)"][0])) < 5.0
    norc = tmp_path / "demo_norc.mcap"
    assert f"log: {log} (RC on)" in lines and f"log: {norc} (RC off)" in lines
    for p in (log, norc):
        run = read_log(p)
        assert run.ticks > 1000 and not run.truncated
    d = json.loads(lines[-1])
    for k in ISSUE_KEYS:
        assert k in d, k
        assert f"{k}" in d.get("no_rc", {}), k
    assert d["landed_ok"] is True and d["no_rc"]["landed_ok"] is True
    assert d["sim_s"] > 5.0 and d["wall_s"] > 0.0
