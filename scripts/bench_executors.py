"""Local executor against Ray with 1 and 2 workers on the same tasks; checks the rows are equal.

    python scripts/bench_executors.py [--only 1d-process-noise] [--trials 4] [--chunk 2] [--steps 20]

Runs the experiment's --quick variant (small MCTS n) three times into fresh folders: local, Ray num_cpus=1,
Ray num_cpus=2; prints the wall time of each (Ray's start-up excluded: it is started before the clock) and
whether the per-trial rows (timing columns aside) are identical.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import torch

from torchbamdp.executors import LocalExecutor, RayExecutor
from torchbamdp.reproduce import experiment, quick, reproduce


def _rows(path: Path) -> list[dict]:
    with path.open() as fh:
        return [{k: v for k, v in r.items() if k not in ("ms_per_step", "task_s")} for r in csv.DictReader(fh)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default="1d-process-noise")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--chunk", type=int, default=2)
    a = ap.parse_args()
    import ray

    torch.set_num_threads(1)
    exp = quick(experiment(a.only))
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, cpus in (("local", None), ("ray-1", 1), ("ray-2", 2)):
            ex = LocalExecutor()
            if cpus:
                ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
                ex = RayExecutor()
                ray.get(ray.remote(lambda: 0).remote())  # workers up before the clock starts
            t0 = time.perf_counter()
            reproduce(Path(d) / name, only=[exp], trials=a.trials, steps=a.steps, chunk=a.chunk, figures=False)
            out[name] = time.perf_counter() - t0
            if cpus:
                ray.shutdown()
            print(f"{name:>6}: {out[name]:7.1f} s", flush=True)
        same = all(_rows(Path(d) / n / f"{exp.name}_trials.csv") == _rows(Path(d) / "local" / f"{exp.name}_trials.csv")
                   for n in ("ray-1", "ray-2"))
    tasks = len(exp.cases) * len(exp.planners) * -(-a.trials // a.chunk)
    print(f"{exp.name} quick: {tasks} tasks of {a.chunk} trials x {a.steps} steps; speed-up ray-1 -> ray-2: "
          f"{out['ray-1'] / out['ray-2']:.2f}x; rows identical to local: {same}")


if __name__ == "__main__":
    main()
