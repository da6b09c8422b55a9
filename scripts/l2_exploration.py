"""MCTS-DPW with the L2 reward at several exploration constants against MPC, 10 paired trials (docs/results.md).

    python scripts/l2_exploration.py

Fig. rewardcomp's L2 case (sigma 1.0, the paper's Scenario(), n = 2000, compiled steps): the preset's c = 300 is
sized for L1 returns; this prints each planner's mean total reward and MCTS - MPC paired differences.
"""
import os, sys, time
os.environ["TORCHBAMDP_COMPILE"] = "1"
import torch
torch.set_num_threads(1)
import torchbamdp as tb
from torchbamdp.experiments import make_planner
from torchbamdp.analysis import paired_difference
sc = tb.Scenario().replace(process_noise_std=1.0, reward="l2")
model = sc.make_model()
tot = {}
for name, kw in [("mpc", {}), ("mcts c=300", dict(exploration=300.0)), ("mcts c=30000", dict(exploration=30000.0)),
                 ("mcts c=3e6", dict(exploration=3e6))]:
    t0 = time.time()
    pl = make_planner("mpc", model) if name == "mpc" else make_planner("mcts", model, iterations=2000, **kw)
    tr = tb.simulate(sc, pl, trials=10, steps=100, record=False, generator=torch.Generator().manual_seed(0))
    tot[name] = tr.total_reward
    print(f"{name:>14}: {tr.mean_total_reward:12.1f} +- {tr.sem_total_reward:9.1f}  ({time.time()-t0:.0f} s)", flush=True)
for k in list(tot)[1:]:
    st = paired_difference(tot[k], tot["mpc"])
    print(f"{k} - mpc: {st.diff:+.1f} +- {st.se:.1f} (p {st.p_value:.2g})")
