"""Cost of MCAP recording: overhead on a closed-loop MCTS run, load_runs over 1000 files, read_run of 100 steps.

    python scripts/bench_recording.py [--repeats 3]

The overhead is measured side by side: the same MCTS closed loop (1D, n = 200, W = 10, 10 trials, 20 steps) with
recording off and on, alternating, median wall times. load_runs reads 1000 copies of a 100-step trial file
(what it reads, metadata through the summary index, does not depend on the content).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW, PositionController
from torchbamdp.recording import load_runs, read_run


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp())
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    model = sc.make_model()
    planner = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=200, simulations_in_flight=10))
    off, on = [], []
    for r in range(args.repeats):
        for rec, bucket in ((False, off), (tmp / f"run{r}", on)):
            t = time.perf_counter()
            tb.simulate(sc, planner, trials=10, steps=20, generator=torch.Generator().manual_seed(r), record=rec)
            bucket.append(time.perf_counter() - t)
    m_off, m_on = statistics.median(off), statistics.median(on)
    print(f"MCTS closed loop (n=200, W=10, 10 trials x 20 steps): off {m_off:.2f} s, on {m_on:.2f} s, "
          f"overhead {100 * (m_on / m_off - 1):+.1f}% (wall times; noisy on a shared machine)")
    # The writer's own cost, timed directly: replay the same run's step records into a recorder.
    rec_times = []
    from torchbamdp.recording import RunRecorder

    tr = tb.simulate(sc, planner, trials=10, steps=20, generator=torch.Generator().manual_seed(0), record=False)
    names = {"state": list(model.augmented_names), "action": list(model.action_names),
             "observation": list(model.observation_names)}
    for r in range(args.repeats):
        t = time.perf_counter()
        recd = RunRecorder(tmp / f"replay{r}", config=tr.config, trials=10, names=names, dt=model.dt,
                           initial={"state": tr.states[:, 0], "mean": tr.means[:, 0], "cov": tr.covs[:, 0]})
        for k in range(20):
            recd.write_step(k, {"state": tr.states[:, k + 1], "belief": tb.Belief(tr.means[:, k + 1], tr.covs[:, k + 1]),
                                "action": tr.actions[:, k], "observation": tr.observations[:, k],
                                "reward": tr.rewards[:, k], "belief_reward": tr.belief_rewards[:, k],
                                "plan_time_s": float(tr.plan_time_s[k]), "info": tr.planner_info[k],
                                "value": None, "planner_name": "mcts"})
        recd.close("complete")
        rec_times.append(time.perf_counter() - t)
    w = statistics.median(rec_times)
    print(f"writer cost for the same run: {w * 1e3:.0f} ms = {100 * w / m_off:.2f}% of the unrecorded wall time")

    tr = tb.simulate(sc, PositionController(model), trials=1, steps=100, record=tmp / "hundred")
    src = tr.log_paths[0]
    ts = []
    for _ in range(20):
        t = time.perf_counter()
        read_run(src)
        ts.append(time.perf_counter() - t)
    print(f"read_run of a 100-step run ({src.stat().st_size / 1024:.0f} KiB): median {statistics.median(ts) * 1e3:.1f} ms")
    many = tmp / "many"
    many.mkdir()
    for i in range(1000):
        shutil.copy(src, many / f"trial_{i:04d}.mcap")
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        table = load_runs(many)
        ts.append(time.perf_counter() - t)
    print(f"load_runs over {len(table)} files: median {statistics.median(ts):.2f} s")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
