"""``companion campaign``: the success definition, the interval math, seeded determinism, the
timeouts, and tiny end-to-end campaigns on Dask (threads of this process, or one worker process)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shlex

import pytest

from harness.campaign.envelope import (
    CONDITIONS,
    code_changed_since,
    code_fingerprint,
    default_envelope,
    load_envelope,
    parse_envelope,
    sample_conditions,
)
from harness.campaign.run import (
    RunFaults,
    RunTask,
    demo_options_for,
    execute_run,
    parse_campaign_run,
    replay_campaign_run,
)
from harness.campaign.stats import (
    clopper_pearson_interval,
    mcnemar_exact_p,
    paired_comparison,
    percentiles,
    wilson_interval,
)
from harness.campaign.success import CATEGORICAL_SEVERITY, NO_TOUCHDOWN_SEVERITY, Failure, evaluate_success
from companion.config import load_config
from companion.errors import ConfigError

# figures that depend on the wall clock or the worker, not on the simulation
NONDETERMINISTIC = {"wall_s", "rtf", "run_wall_s", "worker", "replay", "zombie"}


def _good_truth(**over):
    t = {"touchdown_time_s": 7.20, "on_patch": True, "all_legs_contact_time_s": 7.26,
         "legs_in_contact": (True, True, True, True), "attitude_error_rad": 0.01,
         "normal_speed_mps": 0.2, "tangential_speed_mps": 0.1, "slid_m": 0.004, "tipped": False,
         "landing_point_error_m": 0.05}
    t.update(over)
    return t


def _same(a: dict, b: dict) -> list[str]:
    """Keys whose values differ (NaN equals NaN), wall-clock figures ignored."""
    out = []
    for k in sorted((set(a) | set(b)) - NONDETERMINISTIC):
        x, y = a.get(k), b.get(k)
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            out.append(k)
    return out


def _csv_eq(cell: str, value) -> bool:
    """A CSV cell (floats written with repr) equals a JSON value (NaN written as null)."""
    if value is None:
        return cell in ("", "nan")
    if isinstance(value, bool) or isinstance(value, str):
        return cell == str(value)
    return float(cell) == float(value)


# ----------------------------------------------------------------------------- success
def test_success_definition_accepts_a_clean_landing():
    v = evaluate_success(_good_truth(), tf_s=7.23)
    assert v.success and v.failures == () and v.codes == ""
    assert 0.0 < v.severity <= 1.0          # largest metric/bound ratio, within every bound


@pytest.mark.parametrize("over, code", [
    ({"attitude_error_rad": 0.06}, Failure.ATTITUDE),
    ({"normal_speed_mps": 0.8}, Failure.NORMAL_SPEED),
    ({"tangential_speed_mps": 0.9}, Failure.SLID),
    ({"slid_m": 0.2}, Failure.SLID),
    ({"tipped": True}, Failure.TIPPED),
    ({"on_patch": False}, Failure.OFF_PATCH),
    ({"all_legs_contact_time_s": 7.9}, Failure.LEGS_NOT_DOWN),
    ({"all_legs_contact_time_s": math.nan, "slid_m": math.nan}, Failure.LEGS_NOT_DOWN),
    ({"legs_in_contact": (True, False, True, True)}, Failure.LEGS_LIFTED),
    ({"touchdown_time_s": 6.2, "all_legs_contact_time_s": 6.25}, Failure.TIMING),
    ({"landing_point_error_m": 0.9}, Failure.OFF_TARGET),
    ({"touchdown_time_s": math.nan}, Failure.NO_TOUCHDOWN),
])
def test_success_definition_names_each_unmet_criterion(over, code):
    v = evaluate_success(_good_truth(**over), tf_s=7.23)
    assert not v.success
    assert code in v.failures, v.failures
    assert v.severity > 1.0


def test_success_definition_run_failures_and_missing_truth():
    v = evaluate_success({}, None, run_failure=Failure.WALL_TIMEOUT)
    assert not v.success and v.failures[0] is Failure.WALL_TIMEOUT and v.severity == math.inf
    v = evaluate_success(_good_truth(), 7.23, run_failure=Failure.SIM_TIMEOUT)   # good truth, still a failure
    assert v.failures == (Failure.SIM_TIMEOUT,)
    v = evaluate_success({}, None)
    assert v.failures == (Failure.NO_TOUCHDOWN,) and v.severity == NO_TOUCHDOWN_SEVERITY
    tipped = evaluate_success(_good_truth(tipped=True, attitude_error_rad=0.2), 7.23)
    assert tipped.severity == pytest.approx(CATEGORICAL_SEVERITY + 0.2 / 0.05)   # ranked by its ratio too
    v = evaluate_success(_good_truth(), None)     # no plan: touchdown timing cannot be met
    assert Failure.TIMING in v.failures


# ----------------------------------------------------------------------------- statistics
def test_intervals_match_published_values():
    # Newcombe (1998), Stat. Med. 17:857, example 81/263: Wilson 0.2553-0.3662, exact 0.2527-0.3676
    lo, hi = wilson_interval(81, 263)
    assert (round(lo, 4), round(hi, 4)) == (0.2553, 0.3662)
    lo, hi = clopper_pearson_interval(81, 263)
    assert (round(lo, 4), round(hi, 4)) == (0.2527, 0.3676)
    # 8/10 (statsmodels proportion_confint): wilson (0.4902, 0.9433), beta (0.4439, 0.9748)
    assert wilson_interval(8, 10) == pytest.approx((0.490162, 0.943318), abs=1e-6)
    assert clopper_pearson_interval(8, 10) == pytest.approx((0.443905, 0.974789), abs=1e-6)


def test_intervals_closed_forms_at_the_ends():
    z2 = 1.959963984540054 ** 2
    assert wilson_interval(0, 10) == pytest.approx((0.0, z2 / (10 + z2)), rel=1e-12)
    assert clopper_pearson_interval(0, 10) == pytest.approx((0.0, 1 - 0.025 ** 0.1), rel=1e-10)
    assert clopper_pearson_interval(10, 10) == pytest.approx((0.025 ** 0.1, 1.0), rel=1e-10)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_mcnemar_and_paired_comparison():
    assert mcnemar_exact_p(0, 5) == pytest.approx(2 * 0.5 ** 5)
    assert mcnemar_exact_p(3, 3) == 1.0 and mcnemar_exact_p(0, 0) == 1.0
    base = {i: {"success": i < 6, "m": float(i)} for i in range(10)}
    other = {i: {"success": i < 8, "m": float(i) + 1} for i in range(10)}
    c = paired_comparison(base, other, ["m"])
    assert (c["pairs"], c["base_only"], c["other_only"]) == (10, 0, 2)
    assert c["success_rate_diff"] == pytest.approx(0.2)
    assert c["metric_diff"]["m"]["median"] == 1.0


def test_percentiles_ignore_missing_values():
    p = percentiles([1.0, 2.0, 3.0, 4.0, math.nan, None, "x"])
    assert p["n"] == 4 and p["p50"] == 2.5 and p["max"] == 4.0
    assert math.isnan(percentiles([])["p95"])


# ----------------------------------------------------------------------------- envelope
def test_default_envelope_is_the_issue_envelope():
    env = default_envelope()
    r = env.range_of
    assert env.slope == "angles"
    assert r("slope_inclination_deg") == (0.0, 25.0) and r("slope_azimuth_deg") == (0.0, 360.0)
    assert r("friction_mu") == (0.5, 0.9)
    assert r("mass_factor") == (0.8, 1.2) and r("inertia_x_factor") == (0.8, 1.2)
    assert r("thrust_coeff_factor") == (0.85, 1.15)
    assert r("com_offset_m") == (0.0, 0.01)
    assert r("wind_speed_m_s") == (0.0, 3.0) and r("latency_ms") == (0.0, 40.0)
    assert r("telemetry_latency_ms") == (0.0, 20.0)
    assert r("start_height_m") == (0.7, 1.5)
    assert r("gust_std_m_s")[1] > 0 and r("noise_scale")[1] > 0 and r("yaw_misalignment_deg")[1] > 0
    again = parse_envelope(env.to_toml())
    assert again.ranges == env.ranges and again.max_sim_s == env.max_sim_s


def test_envelope_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="wind_speed"):
        parse_envelope("[conditions]\nwind_speed = [0, 3]\n")
    with pytest.raises(ConfigError, match=r"conditions.mass_factor.*low must be <= high"):
        parse_envelope("[conditions]\nmass_factor = [1.2, 0.8]\n")
    with pytest.raises(ConfigError, match=r"slope_roll_deg.*allowed range"):
        parse_envelope("[conditions]\nslope_roll_deg = [0, 50]\n")
    with pytest.raises(ConfigError, match="expected a number"):
        parse_envelope("[conditions]\nlatency_ms = 'fast'\n")
    with pytest.raises(ConfigError, match="not found"):
        load_envelope(tmp_path / "missing.toml")
    env = parse_envelope("[conditions]\nlatency_ms = 12.5\n")      # fixed value, others default
    assert env.range_of("latency_ms") == (12.5, 12.5)
    assert env.range_of("mass_factor") == default_envelope().range_of("mass_factor")


def test_replay_warns_when_the_code_changed():
    env = default_envelope()
    assert code_changed_since(env) is None                       # no provenance recorded
    same = dataclasses.replace(env, code_fingerprint=code_fingerprint())
    assert code_changed_since(parse_envelope(same.to_toml())) is None
    other = parse_envelope(dataclasses.replace(env, code_fingerprint="0" * 16).to_toml())
    assert "changed" in code_changed_since(other) and other.ranges == env.ranges


def test_sampling_is_deterministic_within_the_envelope_and_per_condition():
    env = default_envelope()
    a, b = sample_conditions(7, 3, env), sample_conditions(7, 3, env)
    assert a == b
    assert sample_conditions(7, 4, env) != a and sample_conditions(8, 3, env) != a
    for name, lo, hi in env.ranges:
        assert lo <= getattr(a, name) <= hi
    # fixing one condition (a sweep arm) leaves every other draw as it was: common random numbers
    fixed = sample_conditions(7, 3, env.with_fixed("latency_ms", 30.0))
    assert fixed.latency_ms == 30.0
    assert dataclasses.replace(fixed, latency_ms=a.latency_ms) == a
    assert parse_campaign_run("7:3") == (7, 3)
    with pytest.raises(ConfigError):
        parse_campaign_run("7-3")


# ----------------------------------------------------------------------------- one landing
@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def _task(cfg, seed=1, index=0, **kw):
    _over, spec = demo_options_for(seed, index)
    return RunTask(spec, cfg, **kw)


def test_landing_is_deterministic_and_replays_bit_for_bit(cfg):
    task = _task(cfg)
    first, second = execute_run(task), execute_run(task)
    assert first["status"] == "completed" and first["sim_seed"] == task.spec.conditions.sim_seed
    assert first["tf_s"] is not None and math.isfinite(first["touchdown_time_s"])
    assert _same(first, second) == []
    _res, replayed = replay_campaign_run(1, 0, None, cfg)      # what `companion demo --campaign-run 1:0` runs
    assert _same(first, replayed) == []


def test_conditions_reach_the_simulation():
    _over, spec = demo_options_for(2, 5)
    c = spec.conditions
    sim = spec.build_sim()
    true, nominal = sim.cfg.plant.true_vehicle, sim.cfg.plant.nominal
    assert true.mass_kg == pytest.approx(nominal.mass_kg * c.mass_factor)
    assert true.thrust_coeff == pytest.approx(nominal.thrust_coeff * c.thrust_coeff_factor)
    assert true.inertia_kg_m2[2] == pytest.approx(nominal.inertia_kg_m2[2] * c.inertia_z_factor)
    assert math.hypot(*true.com_offset_frd_m[:2]) == pytest.approx(c.com_offset_m)
    assert math.hypot(*sim.cfg.plant.wind_ned_m_s[:2]) == pytest.approx(c.wind_speed_m_s)
    assert sim.cfg.latency_ms == c.latency_ms and sim.cfg.seed == c.sim_seed
    assert sim.cfg.plant.start_yaw_rad == pytest.approx(math.radians(c.yaw_misalignment_deg))
    assert _over == {"slope.roll_deg": c.slope_roll_deg, "slope.pitch_deg": c.slope_pitch_deg}


def test_hanging_run_is_timed_out_and_recorded(cfg, monkeypatch):
    # the landing blocks for 1.0 s at its first step; the wall-clock budget is 0.3 s
    row = execute_run(_task(cfg, wall_timeout_s=0.3, faults=RunFaults(hang_s=1.0)))
    assert row["status"] == "wall_timeout" and row["success"] is False
    assert row["failures"].split(";")[0] == "wall_timeout" and "0.3 s" in row["reason"]
    assert row["severity"] == math.inf and row["zombie"] is False     # it stopped once it could
    assert 0.9 < row["run_wall_s"] < 2.5
    # a run that does not stop within the grace period is left behind and flagged (the campaign
    # then restarts its worker); the row still comes back on time
    monkeypatch.setattr("harness.campaign.run.WALL_TIMEOUT_GRACE_S", 0.1)
    row = execute_run(_task(cfg, wall_timeout_s=0.2, faults=RunFaults(hang_s=1.0)))
    assert row["status"] == "wall_timeout" and row["zombie"] is True and row["run_wall_s"] < 0.9


def test_sim_time_limit_and_errors_are_recorded(cfg):
    _over, spec = demo_options_for(1, 0)
    row = execute_run(RunTask(dataclasses.replace(spec, max_sim_s=5.0), cfg))   # t0 ~ 3 s, tf ~ 7 s
    assert row["status"] == "sim_timeout" and "simulated-time limit 5 s" in row["reason"]
    assert row["success"] is False
    row = execute_run(_task(cfg, faults=RunFaults(raise_error=True)))
    assert row["status"] == "error" and "injected error" in row["reason"]


# ----------------------------------------------------------------------------- campaigns (Dask)
@pytest.mark.slow   # several landings on a Dask cluster
def test_tiny_campaign_writes_csv_summary_plots_and_json(tmp_path, capsys):
    pytest.importorskip("distributed")
    from harness.campaign import main_campaign

    out = tmp_path / "c"
    rc = main_campaign(["--runs", "3", "--seed", "5", "--out", str(out), "--in-process", "--workers", "1",
                        "--json", "--no-progress"])
    assert rc == 0
    stdout = capsys.readouterr().out
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["runs"] == 3 and 0.0 <= summary["success_ci_low"] <= summary["success_rate"]
    assert summary["success_ci_high"] >= summary["success_rate"] and summary["workers"] == 1
    assert summary["code_fingerprint"] == code_fingerprint()
    assert load_envelope(out / "envelope.toml").code_fingerprint == code_fingerprint()
    assert {"p50", "p95", "p99"} <= set(summary["metrics"]["touchdown_attitude_error_rad"])
    assert len(summary["worst"]) == 3 and summary["edge"]
    for name in ("runs.csv", "summary.json", "summary.md", "envelope.toml", "histograms.png",
                 "error_vs_slope.png", "error_vs_mass.png", "error_vs_wind.png", "error_vs_latency.png"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["index"] for r in rows] == ["0", "1", "2"]
    cols = set(rows[0])
    assert set(CONDITIONS) <= cols
    assert {"campaign_seed", "sim_seed", "success", "failures", "status", "reason", "severity", "replay",
            "touchdown_attitude_error_rad", "normal_speed_mps", "slid_m", "tf_s", "sim_s"} <= cols
    want = sample_conditions(5, 1, default_envelope())
    assert float(rows[1]["mass_factor"]) == want.mass_factor      # repr-exact floats
    # the replay command of a run reproduces its row bit for bit
    cmd = shlex.split(rows[2]["replay"])
    assert cmd[:4] == ["companion", "demo", "--campaign-run", "5:2"]
    from companion.cli import main
    assert main(cmd[1:] + ["--json"]) in (0, 1)
    replayed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    shared = [k for k in replayed if k in rows[2] and k not in NONDETERMINISTIC]
    assert "touchdown_attitude_error_rad" in shared and "sim_s" in shared
    assert [k for k in shared if not _csv_eq(rows[2][k], replayed[k])] == []


@pytest.mark.slow   # several landings on a Dask cluster
def test_sweep_runs_the_same_seeds_per_value(tmp_path, capsys):
    pytest.importorskip("distributed")
    from harness.campaign import main_campaign

    out = tmp_path / "s"
    rc = main_campaign(["--runs", "2", "--seed", "9", "--out", str(out), "--in-process", "--workers", "1",
                        "--sweep", "latency_ms=0,30", "--json", "--no-progress", "--no-plots"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["runs"] == 4 and summary["sweep_key"] == "latency_ms"
    assert [v["label"] for v in summary["variants"]] == ["latency_ms=0", "latency_ms=30"]
    assert summary["comparison"][0]["pairs"] == 2
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    a = {r["index"]: r for r in rows if r["variant"] == "latency_ms=0"}
    b = {r["index"]: r for r in rows if r["variant"] == "latency_ms=30"}
    for i in a:
        assert a[i]["latency_ms"] == "0.0" and b[i]["latency_ms"] == "30.0"
        assert all(a[i][k] == b[i][k] for k in CONDITIONS if k != "latency_ms")   # common random numbers
        assert "envelope_latency_ms=30.toml" in b[i]["replay"]
    assert (out / "envelope_latency_ms=30.toml").exists()


def test_campaign_usage_errors_exit_2(tmp_path, capsys):
    from harness.campaign import main_campaign
    assert main_campaign(["--runs", "2"]) == 2                                  # no --out
    assert main_campaign(["--runs", "2", "--out", str(tmp_path), "--sweep", "nope"]) == 2
    bad = tmp_path / "env.toml"
    bad.write_text("[conditions]\nmass_factor = [2, 1]\n")
    assert main_campaign(["--out", str(tmp_path), "--envelope", str(bad)]) == 2
    assert "mass_factor" in capsys.readouterr().err


@pytest.mark.slow   # several landings on a Dask cluster
def test_worker_process_death_loses_only_its_run_and_is_retried(tmp_path, cfg):
    pytest.importorskip("distributed")
    from harness.campaign.engine import ClusterSpec, open_client, run_tasks

    flag = tmp_path / "crashed"
    tasks = [_task(cfg, index=0, faults=RunFaults(crash_once_file=str(flag))), _task(cfg, index=1)]
    with open_client(ClusterSpec(n_workers=1, processes=True, retries=2)) as client:
        rows = run_tasks(client, tasks, retries=2)
    assert flag.exists()                                  # the first attempt killed its worker
    assert sorted(r["index"] for r in rows) == [0, 1]
    assert all(r["status"] == "completed" for r in rows)


def test_report_on_synthetic_rows_without_any_touchdown(tmp_path):
    from harness.campaign.report import summarize, summary_markdown, write_csv, write_plots

    env = default_envelope()
    rows = []
    for i in range(6):
        row = {"campaign_seed": 0, "index": i, "variant": "", "status": "completed", "success": False,
               "failures": "no_touchdown", "severity": 1000.0, "reason": "", "replay": f"cmd {i}",
               "touchdown_attitude_error_rad": math.nan, "sim_s": 5.0 + i}
        row.update(sample_conditions(0, i, env).as_dict())
        rows.append(row)
    s = summarize(rows, env, extra={"seed": 0})
    assert s["runs"] == 6 and s["success_rate"] == 0.0 and s["failure_counts"] == {"no_touchdown": 6}
    assert s["criterion_pass_rates"]["no_touchdown"] == 0.0 and s["metrics"]["sim_s"]["n"] == 6
    assert "no_touchdown" in summary_markdown(s)
    files = write_plots(rows, tmp_path, s)               # no finite error anywhere: still no warning
    assert "histograms.png" in files and all((tmp_path / f).stat().st_size > 0 for f in files)
    cols = write_csv(rows, tmp_path / "runs.csv")
    assert cols[-1] == "replay" and cols[:3] == ["campaign_seed", "index", "variant"]


def test_csv_cells_of_numpy_floats_are_plain_reprs():
    """numpy 2 scalars (a float subclass) repr as ``np.float64(...)``: the CSV must still read back."""
    import numpy as np

    from harness.campaign.report import _cell

    assert _cell(np.float64(51.7272366555578)) == "51.7272366555578"
    assert float(_cell(np.float64(0.1) + 0.2)) == 0.1 + 0.2
    assert _cell(np.float64("nan")) == "nan"


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow   # a Dask cluster from its own CLI: `dask scheduler` + `dask worker` processes
def test_campaign_on_a_dask_cluster_started_from_its_cli(tmp_path, capsys):
    """``--scheduler`` on a cluster a user starts with Dask's own commands, as on a lab cluster: the
    same rows as the same campaign on the built-in LocalCluster of worker processes (seeded, bit for
    bit; both run under a Nanny, which pins BLAS to one thread: threads of this process need not give
    the same last bits)."""
    pytest.importorskip("distributed")
    import os
    import shutil
    import subprocess
    import sys
    import time

    from harness.campaign import main_campaign

    dask_cli = shutil.which("dask", path=os.path.dirname(sys.executable)) or shutil.which("dask")
    assert dask_cli, "the `dask` command comes with dask[distributed] (a project dependency)"
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    procs = [subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(1.0)
        procs.append(subprocess.Popen([dask_cli, "worker", addr, "--nworkers", "2", "--nthreads", "1",
                                       "--no-dashboard", "--name", "cli-worker"], cwd=tmp_path, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        import distributed
        with distributed.Client(addr, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        out = tmp_path / "remote"
        rc = main_campaign(["--runs", "2", "--seed", "5", "--out", str(out), "--scheduler", addr,
                            "--json", "--no-progress", "--no-plots"])
        assert rc == 0
        remote = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert remote["runs"] == 2 and remote["workers"] == 2
    local = tmp_path / "local"
    assert main_campaign(["--runs", "2", "--seed", "5", "--out", str(local), "--workers", "1",
                          "--json", "--no-progress", "--no-plots"]) == 0
    capsys.readouterr()
    with open(out / "runs.csv") as fh:
        rows_r = {r["index"]: r for r in csv.DictReader(fh)}
    with open(local / "runs.csv") as fh:
        rows_l = {r["index"]: r for r in csv.DictReader(fh)}
    assert sorted(rows_r) == sorted(rows_l) == ["0", "1"]
    for i in rows_r:
        assert rows_r[i]["worker"].startswith("tcp://127.0.0.1:") and rows_r[i]["status"] == "completed"
        shared = [k for k in rows_r[i] if k not in NONDETERMINISTIC]
        assert "touchdown_attitude_error_rad" in shared and "success" in shared
        assert [k for k in shared if rows_r[i][k] != rows_l[i][k]] == []
