"""A line-by-line port of MCTS.jl's DPW (src/dpw.jl: simulate, action and state widening, UCB, backup) for one
tree, fed the same random draws as torchbamdp's batched planner at W = 1 (RowRNG tags of mcts_dpw.py), so the
two must build the same tree. Recursion, Python lists and floats; only G (BeliefMDP._generate) and the roll-out
policy are shared with the library. Deviation from MCTS.jl, as in the library: a diverged child is terminal with
the pessimistic value r_worst * sum_k gamma^k over its remaining horizon instead of 0."""

import math

import torch

from torchbamdp.belief import valid_moments
from torchbamdp.random import RowRNG, _GOLD, _mix

TAG_ROOT_ACTIONS, TAG_CHILD, TAG_EXPAND, TAG_ACTIONS, TAG_ROLLOUT = 11, 12, 13, 14, 15


class ReferenceDPW:
    def __init__(self, planner, seed_generator, row_id=0):
        self.p, self.cfg, self.model = planner, planner.config, planner.model
        self.rng = RowRNG.from_generator(seed_generator, 1, row_ids=torch.tensor([row_id]))
        self.rng_w = RowRNG(_mix(self.rng.keys + _GOLD))  # the stream of in-flight slot 0
        self.nodes = []  # dicts: mean, cov, N, actions (candidates), children (list of edges), terminal, tval

    def worst(self, mean, steps):
        m, g = self.model, self.cfg.discount
        U = m.u_dim
        best = math.inf
        for k in range(2 ** U):
            u = torch.tensor([[(1.0 if (k >> j) & 1 else -1.0) * float(m.u_max[j]) for j in range(U)]],
                             dtype=mean.dtype)
            best = min(best, float(m.reward(mean, u)))
        return best * sum(g ** i for i in range(steps))

    def new_node(self, mean, cov, cands, terminal=False, tval=0.0):
        self.nodes.append(dict(mean=mean, cov=cov, N=0, cands=cands, edges=[], terminal=terminal, tval=tval))
        return len(self.nodes) - 1

    def rollout(self, mean, cov, steps, it):
        g, ret, disc = self.cfg.discount, 0.0, 1.0
        for t in range(steps):
            u = self.p.rollout_policy.action(mean)
            nm, nc, r = self.p.mdp._generate(mean, cov, u, self.rng_w, (TAG_ROLLOUT, it, t))
            ret += disc * float(r)
            if not bool(valid_moments(nm, nc)):
                if t + 1 < steps:
                    ret += disc * g * self.worst(mean, steps - t - 1)
                break
            mean, cov, disc = nm, nc, disc * g
        return ret

    def simulate(self, s, d, it, level):
        cfg, node = self.cfg, self.nodes[s]
        if d == 0:
            return 0.0
        if node["terminal"]:
            return node["tval"]
        if len(node["edges"]) < cfg.action_slots and \
                len(node["edges"]) <= cfg.k_action * math.pow(node["N"], cfg.alpha_action):
            node["edges"].append(dict(a=node["cands"][len(node["edges"])], n=0, q=0.0, trans=[]))
        ltn = math.log(node["N"]) if node["N"] > 0 else -math.inf
        best, sanode = -math.inf, None
        for e in node["edges"]:
            if (ltn <= 0 and e["n"] == 0) or cfg.exploration == 0:
                ucb = e["q"]
            else:
                ucb = e["q"] + cfg.exploration * math.sqrt(ltn / e["n"]) if e["n"] > 0 else math.inf
            if sanode is None or ucb > best:
                best, sanode = ucb, e
        nch = len(sanode["trans"])
        if nch == 0 or (nch < cfg.child_slots and nch <= cfg.k_state * math.pow(sanode["n"], cfg.alpha_state)):
            u = sanode["a"].view(1, -1)
            nm, nc, r = self.p.mdp._generate(node["mean"], node["cov"], u, self.rng_w, (TAG_EXPAND, it))
            r = float(r)
            left = cfg.depth - level - 1
            steps = left if cfg.rollout_depth is None else cfg.rollout_depth
            cands = self.rng_w.uniform((TAG_ACTIONS, it), cfg.action_slots, self.model.u_dim, dtype=nm.dtype)[0]
            cands = (2.0 * cands - 1.0) * self.model.u_max
            if bool(valid_moments(nm, nc)):
                sp = self.new_node(nm, nc, cands)
                v = self.rollout(nm, nc, steps, it)
            else:
                v = self.worst(node["mean"], steps)
                sp = self.new_node(node["mean"], node["cov"], cands, terminal=True, tval=v)
            sanode["trans"].append((sp, r))
            q = r + cfg.discount * v
        else:
            pick = float(self.rng.uniform((TAG_CHILD, it), cfg.depth)[0, level])
            sp, r = sanode["trans"][min(int(pick * nch), nch - 1)]
            q = r + cfg.discount * self.simulate(sp, d - 1, it, level + 1)
        node["N"] += 1
        sanode["n"] += 1
        sanode["q"] += (q - sanode["q"]) / sanode["n"]
        return q

    def plan(self, belief):
        with torch.no_grad():  # the roll-out gains may be tunable parameters; nothing here is differentiated
            return self._plan(belief)

    def _plan(self, belief):
        cfg, m = self.cfg, self.model
        cands = (2.0 * self.rng.uniform((TAG_ROOT_ACTIONS,), cfg.action_slots, m.u_dim, dtype=belief.dtype)[0]
                 - 1.0) * m.u_max
        root = self.new_node(belief.mean, belief.cov, cands)
        for it in range(cfg.n_iterations):
            self.simulate(root, cfg.depth, it, 0)
        edges = self.nodes[root]["edges"]
        best = max(range(len(edges)), key=lambda i: (edges[i]["q"] if edges[i]["n"] > 0 else -math.inf, -i))
        return edges[best]["a"], edges[best]["q"], [e["n"] for e in edges], [e["q"] for e in edges], len(self.nodes)
