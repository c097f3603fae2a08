"""Campaign throughput on this machine: lockstep landings per minute on a Dask LocalCluster.

``campaign_landings_per_min``: 12 landings (campaign seed 11, default envelope; every run the full
companion + SITL lockstep path, judged and turned into a row) on 2 worker processes, timed from
submission to the last row (cluster start and the workers' first imports excluded), median of 2
repeats. ``campaign_scaling_1_to_2``: the same 12 landings on 1 worker vs 2 workers (throughput
ratio; 2.0 = linear), median of 2 repeats. ``campaign_landing_wall_s``: median wall time of one
landing inside a worker. The machine has 2 cores: expect a ratio a little below 2.
"""

from __future__ import annotations

import statistics
import time

GROUP = "campaign"

_N = 12
_SEED = 11
_REPEATS = 2


def _warm() -> None:
    import harness.campaign.run  # noqa: F401 -- first import in a worker (scipy, pymavlink) is not timed


def _throughput(n_workers: int, tasks) -> tuple[float, list[float]]:
    from harness.campaign.engine import ClusterSpec, open_client, run_tasks

    with open_client(ClusterSpec(n_workers=n_workers, processes=True, retries=1)) as client:
        client.run(_warm)
        t0 = time.perf_counter()
        rows = run_tasks(client, tasks, retries=1)
        dt = time.perf_counter() - t0
    broken = [r for r in rows if r["status"] in ("error", "worker_lost")]
    if broken:   # a landing that could not run is not a throughput figure
        raise RuntimeError(f"{len(broken)} of {len(rows)} benchmark runs did not run: {broken[0]['reason']}")
    return 60.0 * len(rows) / dt, [float(r["run_wall_s"]) for r in rows]


def run() -> dict[str, float]:
    from harness.campaign.envelope import default_envelope, sample_conditions
    from harness.campaign.run import LandingSpec, RunTask
    from companion.config import load_config

    env = default_envelope()
    cfg = load_config(None)
    tasks = [RunTask(LandingSpec(_SEED, i, sample_conditions(_SEED, i, env), env.max_sim_s), cfg)
             for i in range(_N)]
    one, two, walls = [], [], []
    for _ in range(_REPEATS):
        lpm1, w1 = _throughput(1, tasks)
        lpm2, w2 = _throughput(2, tasks)
        one.append(lpm1)
        two.append(lpm2)
        walls += w1 + w2
    return {
        "campaign_landings_per_min": statistics.median(two),
        "campaign_landings_per_min_1_worker": statistics.median(one),
        "campaign_scaling_1_to_2": statistics.median(b / a for a, b in zip(one, two)),
        "campaign_landing_wall_s": statistics.median(walls),
    }


if __name__ == "__main__":
    print(run())
