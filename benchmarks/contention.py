"""Training beside another busy process: each thread setting alone and beside one busy core.

    python benchmarks/contention.py [--epochs 3] [--settings fair2,threads2,threads1,...] [--rounds 1]

A run is ``benchmarks/train_pybullet.py --seeds 1 --epochs N --eval-episodes 10`` in a process of its own,
with one thread setting, once on an idle machine and once beside ``python -c "while True: pass"`` (what a
second training, a sweep's other run or the deploy's emulator does to a 2-core machine). Its wall time is
that script's (held-out episodes and its floor's own timings not counted). A setting is fair when a run
beside one busy process is at most ~2.2x slower than alone (its fair share of two cores) while alone it
loses at most 5 % against the fastest setting alone. Prints a table and a final JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).parent
BUSY = [sys.executable, "-c", "while True: pass"]


@dataclass(frozen=True)
class Setting:
    description: str
    args: tuple[str, ...] = ()  # train_pybullet.py's own options
    env: tuple[tuple[str, str], ...] = ()  # added to the run's environment


SETTINGS = {
    "fair2": Setting(
        "lever-flow's default: up to 2 torch threads, one fewer per core other processes keep busy",
        ("--torch-threads", "2"),
    ),
    "threads2": Setting("2 torch threads, fixed", ("--torch-threads", "2", "--fixed-threads")),
    "threads1": Setting("1 torch thread, fixed", ("--torch-threads", "1", "--fixed-threads")),
    "passive2": Setting(
        "2 torch threads, fixed, OMP_WAIT_POLICY=PASSIVE (a waiting thread sleeps at once)",
        ("--torch-threads", "2", "--fixed-threads"),
        (("OMP_WAIT_POLICY", "PASSIVE"),),
    ),
    "spin1k2": Setting(
        "2 torch threads, fixed, GOMP_SPINCOUNT=1000 (a waiting thread spins briefly, then sleeps)",
        ("--torch-threads", "2", "--fixed-threads"),
        (("GOMP_SPINCOUNT", "1000"),),
    ),
}


def run(setting: Setting, epochs: int, busy: bool, save: Path) -> dict:
    """One training run in its own process; its train_pybullet.py report (the last line it prints)."""
    command = [
        sys.executable,
        str(HERE / "train_pybullet.py"),
        *("--seeds", "1", "--epochs", str(epochs), "--eval-episodes", "10", "--save", str(save)),
        *setting.args,
    ]
    env = {**os.environ, **dict(setting.env)}
    hog = subprocess.Popen(BUSY) if busy else None
    try:
        done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    if done.returncode != 0:
        sys.exit(f"error: {' '.join(command)} exited {done.returncode}: {done.stderr.strip()[-400:]}")
    report = json.loads(done.stdout.strip().splitlines()[-1])
    return report["runs"][0] | {"torch_threads": report["torch_threads"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--rounds", type=int, default=1, help="each setting's pair of runs, repeated")
    args = parser.parse_args()
    names = args.settings.split(",")
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        parser.error(f"--settings: unknown {', '.join(unknown)} (known: {', '.join(SETTINGS)})")

    rows = []
    with tempfile.TemporaryDirectory(prefix="contention-") as save:
        for round_ in range(args.rounds):
            for name in names:
                alone = run(SETTINGS[name], args.epochs, busy=False, save=Path(save))
                beside = run(SETTINGS[name], args.epochs, busy=True, save=Path(save))
                rows.append(
                    {
                        "setting": name,
                        "round": round_,
                        "torch_threads": alone["torch_threads"],
                        "alone_s": alone["wall_s"],
                        "beside_busy_s": beside["wall_s"],
                        "threads_used_alone": alone["torch_threads_used"],
                        "threads_used_beside": beside["torch_threads_used"],
                        "slowdown": round(beside["wall_s"] / alone["wall_s"], 2),
                        "bare_update_ms": alone["bare_update_ms"],
                    }
                )
                print(f"{name} round {round_}: {rows[-1]}", file=sys.stderr, flush=True)

    fastest = min(r["alone_s"] for r in rows)
    print(
        f"{'setting':<10} {'round':>5} {'threads':>7} {'used alone':>10} {'used beside':>11} {'alone s':>8} "
        f"{'beside busy s':>13} {'slowdown':>8} {'alone vs best':>13}"
    )
    for r in rows:
        r["alone_over_fastest"] = round(r["alone_s"] / fastest, 3)
        print(
            f"{r['setting']:<10} {r['round']:>5} {r['torch_threads']:>7} {r['threads_used_alone']:>10.2f} "
            f"{r['threads_used_beside']:>11.2f} {r['alone_s']:>8.1f} {r['beside_busy_s']:>13.1f} "
            f"{r['slowdown']:>7.2f}x {r['alone_over_fastest']:>12.2f}x"
        )
    for r in rows:
        print(
            f"{r['setting']} floor: bare update {r['bare_update_ms']:.2f} ms "
            f"(alone, {r['torch_threads']} torch threads)"
        )
    for name in dict.fromkeys(r["setting"] for r in rows):
        print(f"{name}: {SETTINGS[name].description}")
    print("targets: beside one busy process <= 2.2x alone; alone <= 1.05x the fastest setting alone")
    print(json.dumps({"benchmark": "contention", "epochs": args.epochs, "rows": rows}))


if __name__ == "__main__":
    main()
