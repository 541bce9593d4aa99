"""The same sweep serially and on a local Ray: wall time, speed-up per CPU, and what Ray adds per run.

    python benchmarks/sweep_scaling.py [--runs 4] [--epochs 2] [--cpus 2]

A one-stage workflow (pretrain in PyBullet, ``--epochs`` x 30 episodes, 20 held-out episodes: 20-40 s a
run on this machine) swept over ``--runs`` seeds, each run on one CPU (one torch thread), first with the
local executor (one run after another, in this process, its imports done beforehand), then as Ray tasks
on a local Ray of ``--cpus`` CPUs, each in a fresh MLflow store (sqlite) so that nothing is cached.
Ray's per-run overhead: the CPU time the Ray sweep spent outside the runs' own ``run_workflow`` (worker
start, imports, scheduling, idle CPUs at the end), per run; Ray's start is reported apart. On a shared
machine other jobs take cores: the CPU time the runs' processes got, over their wall time, says how many
CPUs the runs really had, serially and on Ray, and the speed-up per CPU they got.
Target (issue #9): speed-up >= 0.8 x ideal (ideal = min(cpus, runs)). Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import ray

from lever_flow.sweep import run_sweep

WORKFLOW = """\
name: sweep-scaling
stages:
  pretrain:
    kind: train
    params:
      agent: {{epochs: {epochs}}}
      eval_episodes: 20
"""


def sweep_in(workdir: Path, runs: int, executor: str):
    """The sweep in a store of its own under ``workdir``; its wall time and the runs' own seconds."""
    workdir.mkdir()
    os.chdir(workdir)  # artefacts under ./mlruns there
    start = time.perf_counter()
    result = run_sweep(
        workdir.parent / "workflow.yaml",
        seeds=runs,
        executor=executor,
        cpus_per_run=1,
        tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}",
        echo=lambda line: None,
    )
    wall = time.perf_counter() - start
    failed = [o.error for o in result.outcomes if o.status != "FINISHED"]
    if failed:
        raise SystemExit(f"{executor}: {len(failed)} runs failed: {failed[0]}")
    return wall, [o.seconds for o in result.outcomes], sum(o.cpu_seconds for o in result.outcomes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=2, help="Epochs of 30 episodes per run.")
    parser.add_argument("--cpus", type=int, default=os.cpu_count(), help="CPUs of the local Ray.")
    args = parser.parse_args()
    load_before = os.getloadavg()
    home = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "workflow.yaml").write_text(WORKFLOW.format(epochs=args.epochs))
        import lever_flow.workflow.stages.train  # noqa: F401  (a long-lived process has its imports done)

        serial_wall, serial_runs, serial_cpu = sweep_in(root / "serial", args.runs, "local")
        start = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
        ray_start = time.perf_counter() - start
        try:
            ray_wall, ray_runs, ray_cpu = sweep_in(root / "ray", args.runs, "ray")
        finally:
            ray.shutdown()
            os.chdir(home)
    load_after = os.getloadavg()
    ideal = min(args.cpus, args.runs)
    speedup = serial_wall / (ray_start + ray_wall)
    overhead = (ray_wall * ideal - sum(ray_runs)) / args.runs  # CPU-seconds outside the runs, per run
    mean_run = sum(serial_runs) / len(serial_runs)
    print(f"{args.runs} runs of {args.epochs} epochs, 1 CPU each; load average {load_before[0]:.1f} before")
    print(f"{'executor':<10} {'wall s':>8} {'run s (mean)':>13}")
    print(f"{'serial':<10} {serial_wall:>8.1f} {mean_run:>13.1f}")
    print(
        f"{'ray':<10} {ray_start + ray_wall:>8.1f} {sum(ray_runs) / len(ray_runs):>13.1f}  "
        f"(of which Ray's start {ray_start:.1f} s)"
    )
    print(
        f"speed-up {speedup:.2f} on {ideal} CPUs = {speedup / ideal:.2f} per CPU (target >= 0.8); "
        f"without Ray's start {serial_wall / ray_wall:.2f}"
    )
    print(f"Ray's overhead per run: {overhead:.1f} CPU-s ({overhead / mean_run:.0%} of a run)")
    # on a shared machine other jobs take cores: what the runs got says how much of the ideal was there
    got_serial, got_ray = serial_cpu / sum(serial_runs), ray_cpu / sum(ray_runs) * ideal
    print(
        f"CPUs the runs got: serial {got_serial:.2f} of 1, Ray {got_ray:.2f} of {ideal} "
        f"(Ray's speed-up per CPU got: {serial_wall / (ray_start + ray_wall) / got_ray * got_serial:.2f})"
    )
    # on a cluster already up, many runs: each CPU spends a run's time plus Ray's overhead per run
    print(
        f"extrapolated to a running cluster: {mean_run / (mean_run + overhead):.2f} of ideal per CPU "
        "(runs of this size; the store must keep up: a tracking server, not sqlite)"
    )
    print(f"load average {load_after[0]:.1f} after")
    print(
        json.dumps(
            {
                "runs": args.runs,
                "epochs": args.epochs,
                "cpus": ideal,
                "serial_wall_s": round(serial_wall, 2),
                "ray_wall_s": round(ray_start + ray_wall, 2),
                "ray_start_s": round(ray_start, 2),
                "serial_run_s": round(mean_run, 2),
                "ray_run_s": round(sum(ray_runs) / len(ray_runs), 2),
                "speedup": round(speedup, 3),
                "speedup_per_cpu": round(speedup / ideal, 3),
                "ray_overhead_per_run_s": round(overhead, 2),
                "cpus_got_serial": round(got_serial, 2),
                "cpus_got_ray": round(got_ray, 2),
                "load_before": round(load_before[0], 2),
                "load_after": round(load_after[0], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
