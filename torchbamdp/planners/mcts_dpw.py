"""MCTS with UCT and double progressive widening over EKF beliefs, B trees advanced in lockstep."""

from __future__ import annotations

import math
import time

import torch
from torch import Tensor

from ..belief import Belief
from ..belief_mdp import BeliefMDP
from ..filters.ekf import EKF
from ..models.base import Model
from ..random import RowRNG, _GOLD, _mix
from .base import PlanResult
from .dpw_config import DPWConfig
from .rollout import PositionController
from .tree import Tree

__all__ = ["MCTSDPW"]


def _finite_rows(mean: Tensor, cov: Tensor) -> Tensor:
    """(R,) True where a belief is finite (a diverged EKF belief is treated as terminal)."""
    return torch.isfinite(mean).all(1) & torch.isfinite(cov).flatten(1).all(1)

_TAG_ROOT_ACTIONS, _TAG_CHILD, _TAG_EXPAND, _TAG_ACTIONS, _TAG_ROLLOUT = 11, 12, 13, 14, 15


class MCTSDPW:
    """Monte Carlo tree search with double progressive widening on the belief MDP (Sec. IV-A).

    One tree per belief row; all trees advance in lockstep as tensors, on the belief's device. A row's
    result depends only on its belief, the seed drawn from ``generator`` and its row id, never on the other
    rows or on B. A fresh tree is built at every call (MCTS.jl's ``keep_tree`` cannot match continuous
    beliefs).

    Semantics (MCTS.jl ``DPWSolver``, exactly when ``simulations_in_flight == 1``). For each simulation,
    descend from the root with d = depth:

    1. At belief node b: if #actions(b) <= k_action * N(b)^alpha_action (N(b) before this visit, so the
       first visit adds one), unlock the next action, drawn uniformly in [-u_max, u_max]^U.
    2. Choose argmax over unlocked actions of UCB = Q(b,a) + c sqrt(log N(b) / N(b,a)); when log N(b) <= 0
       and N(b,a) = 0 (or c = 0), UCB = Q(b,a); otherwise N(b,a) = 0 gives +inf. Ties go to the first.
       Q starts at 0.
    3. At (b, a): if it has no child or #children <= k_state * N(b,a)^alpha_state, generate a child with
       G (:class:`~torchbamdp.BeliefMDP`) and take q = r + gamma * V, V the discounted return of the roll-out
       policy through G for the remaining depth d - 1 (``rollout_depth`` overrides); else revisit a child
       drawn uniformly among the generated transitions, q = r + gamma * simulate(child, d - 1).
       At d = 0 the value is 0.
    4. Back up along the path: N(b) += 1, N(b,a) += 1, Q(b,a) = mean of the returns q backed up through it.

    A belief that diverges inside G (non-finite EKF mean or covariance, e.g. a planar estimate with
    mu_v / m so large that explicit Euler is unstable) is terminal, as MCTS.jl's ``isterminal``: its
    transition's reward counts, nothing below it does.

    The root action is argmax Q over the visited root actions (``root_action="most_visited"``: argmax N).
    MCTS.jl's argmax also sees unlocked actions never visited (Q = 0); with W = 1 every unlocked root action
    is visited at once unless rewards can be positive, so the two agree for the paper's (negative) rewards.
    The discounted returns of a path are formed at once (a reverse discounted sum) and scattered.

    Args:
        model: the system the beliefs are over.
        config: :class:`DPWConfig`.
        filter: the EKF inside G (default ``EKF(model)``).
        rollout_policy: the roll-out policy, anything with ``action(mean (R, S), cov (R, S, S)) -> (R, U)``
            and ``config_dict()`` (a tuned :class:`PositionController` or
            :class:`~torchbamdp.planners.BeliefFeedbackPolicy`); default: ``PositionController`` with the
            config's ``rollout_kp``/``rollout_kd``.
    """

    def __init__(self, model: Model, config: DPWConfig | None = None, *, filter: EKF | None = None,
                 rollout_policy=None) -> None:
        self.model = model
        self.config = config or DPWConfig()
        self.mdp = BeliefMDP(model, filter)
        self._custom_rollout = rollout_policy is not None
        self.rollout_policy = rollout_policy if rollout_policy is not None else \
            PositionController(model, self.config.rollout_kp, self.config.rollout_kd)

    def config_dict(self) -> dict:
        out = {"class": type(self).__name__, **self.config.to_dict(), "filter": self.mdp.filter.config_dict()}
        if self._custom_rollout:
            out["rollout_policy"] = self.rollout_policy.config_dict()
        return out

    # --------------------------------------------------------------------------------------------------
    def _sample_actions(self, rng: RowRNG, tag: tuple[int, ...], ka: int, dtype) -> Tensor:
        u = rng.uniform(tag, ka, self.model.u_dim, dtype=dtype)
        return (2.0 * u - 1.0) * self.model.u_max

    def _rollout(self, mean: Tensor, cov: Tensor, steps: Tensor, rng: RowRNG, wave: int) -> Tensor:
        """Discounted return (R,) of the roll-out policy for ``steps`` (R,) steps from each belief."""
        gamma = self.config.discount
        ret = torch.zeros(mean.shape[0], dtype=mean.dtype, device=mean.device)
        horizon = int(steps.max()) if steps.numel() else 0
        disc = 1.0
        alive = torch.ones_like(steps, dtype=torch.bool)
        for t in range(horizon):
            with torch.no_grad():  # a tunable policy's parameters require grad: no graph inside the search
                u = self.rollout_policy.action(mean, cov)
            nm, nc, r = self.mdp._generate(mean, cov, u, rng, (_TAG_ROLLOUT, wave, t))
            ret = ret + torch.where((steps > t) & alive, disc * r, torch.zeros_like(r))
            alive = alive & _finite_rows(nm, nc)
            mean = torch.where(alive.unsqueeze(1), nm, mean)
            cov = torch.where(alive.view(-1, 1, 1), nc, cov)
            disc *= gamma
        return ret

    def plan(self, belief: Belief, *, generator: torch.Generator | None = None, row_ids: Tensor | None = None,
             return_tree: bool = False) -> PlanResult:
        """Plan one action per belief row.

        Args:
            belief: (B, S) beliefs, one tree each.
            generator: the source of all randomness (one seed is drawn per call).
            row_ids: (B,) ids of the rows' random streams (default ``arange(B)``).
            return_tree: also put the :class:`~torchbamdp.planners.tree.Tree` in ``info["tree"]``.

        Returns:
            :class:`PlanResult` with ``action`` (B, U), ``value`` (B,) = Q of that action, and ``info``:
            ``root_actions`` (B, Ka, U), ``root_q`` (B, Ka) and ``root_n`` (B, Ka) (NaN / 0 for locked slots),
            ``tree_size`` (B,), ``max_depth`` (B,), ``iterations`` (int), ``void_simulations`` (B,),
            ``plan_time_s`` (float).
        """
        t_start = time.perf_counter()
        cfg, m = self.config, self.model
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp.Belief, got {type(belief).__name__}")
        belief.validate(s_dim=m.s_dim)
        dev, dt = belief.device, belief.dtype
        B, S, U = belief.batch_size, m.s_dim, m.u_dim
        n_iter, D = cfg.n_iterations, cfg.depth
        W = min(cfg.simulations_in_flight, n_iter)
        Ka, Ks = cfg.action_slots, cfg.child_slots
        N1 = n_iter + 2  # node ids 0..n_iter, plus one trash slot for masked writes
        trash = N1 - 1
        i64 = torch.int64
        rng = RowRNG.from_generator(generator, B, row_ids=row_ids, device=dev)
        wid = torch.arange(W, dtype=i64, device=dev)
        rng_w = RowRNG(_mix(rng.keys.unsqueeze(1) + (wid + 1) * _GOLD).reshape(-1))  # (B*W,) streams
        base = torch.arange(B, dtype=i64, device=dev) * N1  # (B,)
        trash_f = base + trash

        # ---- tree storage, flat over (B * N1) ----
        mean = torch.zeros(B * N1, S, dtype=dt, device=dev)
        cov = torch.zeros(B * N1, S, S, dtype=dt, device=dev)
        # counts are kept as floats (exact below 2**53): they enter the widening and UCB formulas directly
        visits = torch.zeros(B * N1, dtype=dt, device=dev)
        depth = torch.zeros(B * N1, dtype=i64, device=dev)
        parent = torch.full((B * N1,), -1, dtype=i64, device=dev)
        pslot = torch.full((B * N1,), -1, dtype=i64, device=dev)
        reward = torch.zeros(B * N1, dtype=dt, device=dev)
        nact = torch.zeros(B * N1, dtype=dt, device=dev)
        terminal = torch.zeros(B * N1, dtype=torch.bool, device=dev)
        actions = torch.zeros(B * N1, Ka, U, dtype=dt, device=dev)
        qsum = torch.zeros(B * N1, Ka, dtype=dt, device=dev)
        ndone = torch.zeros(B * N1, Ka, dtype=dt, device=dev)
        qmean = torch.zeros(B * N1, Ka, dtype=dt, device=dev)  # qsum / ndone, refreshed at each backup
        nsa = torch.zeros(B * N1, Ka, dtype=dt, device=dev)
        nchild = torch.zeros(B * N1, Ka, dtype=i64, device=dev)
        nchild_done = torch.zeros(B * N1, Ka, dtype=i64, device=dev)
        edge_id = torch.full((B * N1, Ka), -1, dtype=i64, device=dev)
        child_tab = torch.zeros(B * N1, Ks, dtype=i64, device=dev)  # row = b * N1 + edge id
        n_nodes = torch.ones(B, dtype=i64, device=dev)
        n_edges = torch.zeros(B, dtype=i64, device=dev)

        mean[base] = belief.mean
        cov[base] = belief.cov
        actions[base] = self._sample_actions(rng, (_TAG_ROOT_ACTIONS,), Ka, dt)

        slots = torch.arange(Ka, dtype=i64, device=dev)
        c, ka_, aa, ks_, as_ = cfg.exploration, cfg.k_action, cfg.alpha_action, cfg.k_state, cfg.alpha_state
        gamma = cfg.discount
        lev = torch.arange(D, dtype=dt, device=dev)
        disc_mat = torch.where(lev.unsqueeze(1) >= lev.unsqueeze(0), gamma ** (lev.unsqueeze(1) - lev.unsqueeze(0)),
                               torch.zeros((), dtype=dt, device=dev))  # [k, l] = gamma^(k-l), k >= l
        neg_inf = torch.tensor(-math.inf, dtype=dt, device=dev)
        one = torch.ones((), dtype=dt, device=dev)
        zero_r = torch.zeros((), dtype=dt, device=dev)

        it = 0
        wave = 0
        void = torch.zeros(B, dtype=i64, device=dev)
        while it < n_iter:
            if cfg.time_budget_s is not None and wave > 0 and time.perf_counter() - t_start > cfg.time_budget_s:
                break
            w_now = min(W, n_iter - it)
            rec = []  # per simulation: (path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, has_exp)
            for j in range(w_now):
                sim = it + j
                node = torch.zeros(B, dtype=i64, device=dev)
                active = torch.ones(B, dtype=torch.bool, device=dev)
                path_f = trash_f.unsqueeze(1).repeat(1, D)
                path_s = torch.zeros(B, D, dtype=i64, device=dev)
                path_r = torch.zeros(B, D, dtype=dt, device=dev)
                exp_level = torch.full((B,), -1, dtype=i64, device=dev)
                exp_f = trash_f.clone()
                exp_slot = torch.zeros(B, dtype=i64, device=dev)
                dead = torch.zeros(B, dtype=torch.bool, device=dev)
                pick = rng.uniform((_TAG_CHILD, sim), D, dtype=dt)  # (B, D): which existing child, per level
                for level in range(D):
                    active = active & ~terminal[base + node]
                    if not bool(active.any()):
                        break
                    f = torch.where(active, base + node, trash_f)
                    nb = visits[f]
                    na = nact[f]
                    na = na + (active & (na < Ka) & (na <= ka_ * nb ** aa))
                    nact[f] = na
                    qrow = qmean[f]
                    nrow = nsa[f]
                    ltn = torch.log(nb).unsqueeze(1)
                    plain = ((nrow == 0) & (ltn <= 0)) if c > 0 else torch.ones_like(nrow, dtype=torch.bool)
                    ucb = torch.where(plain, qrow, qrow + c * torch.sqrt(ltn / nrow))
                    usable = slots < na.unsqueeze(1)
                    if W > 1:  # an edge whose children are all in flight and that has no room is blocked
                        usable = usable & ~((nchild[f] >= Ks) & (nchild_done[f] == 0))
                    ucb = torch.where(usable, ucb, neg_inf)
                    a = torch.argmax(ucb, dim=1)
                    path_f[:, level] = f
                    path_s[:, level] = a
                    n_a = nrow.gather(1, a.unsqueeze(1)).squeeze(1)
                    nc = nchild[f, a]
                    ncd = nchild_done[f, a]
                    room = nc < Ks
                    widen_s = (nc == 0) | (room & (nc <= ks_ * n_a ** as_)) | (room & (ncd == 0))
                    expand = active & widen_s
                    visits[f] += active
                    nsa[f, a] += active
                    exp_level = torch.where(expand, level, exp_level)
                    exp_f = torch.where(expand, f, exp_f)
                    exp_slot = torch.where(expand, a, exp_slot)
                    go = active & ~expand & (ncd > 0)
                    dead = dead | (active & ~expand & (ncd == 0))  # W > 1 only: every child still in flight
                    ncd1 = ncd.clamp_min(1)
                    jj = torch.minimum((pick[:, level] * ncd1).long(), ncd1 - 1)
                    child = child_tab[base + edge_id[f, a].clamp_min(0), jj]
                    path_r[:, level] = torch.where(go, reward[base + child], zero_r)
                    node = torch.where(go, child, node)
                    active = go
                if bool(dead.any()):
                    # A void simulation: it reached an edge whose children are all still in flight and that has
                    # no room for another. Take back its in-flight visits and back up nothing (backing up 0
                    # would bias Q upwards, rewards being negative). An action it unlocked on the way stays
                    # unlocked: a later descent of the same wave may already have used a slot after it.
                    vf = torch.where(dead.unsqueeze(1), path_f, trash_f.unsqueeze(1)).reshape(-1)
                    vs = path_s.reshape(-1)
                    minus = torch.full(vf.shape, -1.0, dtype=dt, device=dev)
                    visits.index_put_((vf,), minus, accumulate=True)
                    nsa.index_put_((vf, vs), minus, accumulate=True)
                    path_f = torch.where(dead.unsqueeze(1), trash_f.unsqueeze(1), path_f)
                    void += dead.long()
                # allocate the new children (their beliefs are computed at the end of the wave)
                has_exp = exp_level >= 0
                new_id = torch.where(has_exp, n_nodes, trash)
                n_nodes = n_nodes + has_exp.long()
                new_f = base + new_id
                parent[new_f] = exp_f - base
                pslot[new_f] = exp_slot
                depth[new_f] = exp_level + 1
                eid = edge_id[exp_f, exp_slot]
                need = has_exp & (eid < 0)
                eid = torch.where(need, n_edges, eid)
                n_edges = n_edges + need.long()
                edge_id[exp_f, exp_slot] = torch.where(has_exp, eid, edge_id[exp_f, exp_slot])
                col = nchild[exp_f, exp_slot].clamp(max=Ks - 1)
                erow = torch.where(has_exp, base + eid, base + trash)
                child_tab[erow, col] = torch.where(has_exp, new_id, child_tab[erow, col])
                nchild[exp_f, exp_slot] += has_exp.long()
                rec.append((path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, has_exp))

            # ---- the wave's expansions and roll-outs, batched over (B, w_now) ----
            stack = [torch.stack(x, dim=1) for x in zip(*rec)]
            path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, has_exp = stack
            R = B * w_now
            rng_r = rng_w if w_now == W else RowRNG(rng_w.keys.view(B, W)[:, :w_now].reshape(-1))
            ef, es, nf = exp_f.reshape(R), exp_slot.reshape(R), new_f.reshape(R)
            hx = has_exp.reshape(R)
            el = exp_level.reshape(R)
            u = actions[ef, es]
            pm, pc = mean[ef], cov[ef]
            m1, c1, r1 = self.mdp._generate(pm, pc, u, rng_r, (_TAG_EXPAND, wave))
            ok = _finite_rows(m1, c1)
            terminal[nf] = hx & ~ok  # a diverged belief is terminal: value 0 below it
            m1 = torch.where(ok.unsqueeze(1), m1, pm)
            c1 = torch.where(ok.view(-1, 1, 1), c1, pc)
            mean[nf] = m1
            cov[nf] = c1
            reward[nf] = r1
            actions[nf] = self._sample_actions(rng_r, (_TAG_ACTIONS, wave), Ka, dt)
            remaining = D - el - 1
            if cfg.rollout_depth is not None:
                remaining = remaining.clamp(max=cfg.rollout_depth)
            remaining = torch.where(hx & ok, remaining, torch.zeros_like(remaining))
            v = self._rollout(m1, c1, remaining, rng_r, wave)
            leaf_q = torch.where(hx, r1 + gamma * v, torch.zeros_like(v))
            pr = path_r.reshape(R, D).clone()
            rows = torch.arange(R, device=dev)
            lvl = el.clamp_min(0)
            pr[rows, lvl] = torch.where(hx, leaf_q, pr[rows, lvl])
            q = pr @ disc_mat  # (R, D): q_l = sum_{k >= l} gamma^(k-l) r'_k
            pf, ps = path_f.reshape(-1), path_s.reshape(-1)
            qsum.index_put_((pf, ps), q.reshape(-1), accumulate=True)
            ndone.index_put_((pf, ps), one.expand(pf.shape[0]), accumulate=True)
            qmean[pf, ps] = qsum[pf, ps] / ndone[pf, ps].clamp_min(1)
            nchild_done.index_put_((ef, es), hx.long(), accumulate=True)
            it += w_now
            wave += 1

        # ---- root decision ----
        r_f = base
        rq = qmean[r_f]
        rn = ndone[r_f].long()
        unlocked = slots < nact[r_f].unsqueeze(1)
        visited = unlocked & (rn > 0)
        score = rq if cfg.root_action == "max_q" else rn.to(dt)
        best = torch.argmax(torch.where(visited, score, neg_inf), dim=1)
        act = actions[r_f].gather(1, best.view(B, 1, 1).expand(B, 1, U)).squeeze(1)
        value = rq.gather(1, best.unsqueeze(1)).squeeze(1)
        node_ok = torch.arange(N1, device=dev).unsqueeze(0) < n_nodes.unsqueeze(1)
        max_depth = torch.where(node_ok, depth.view(B, N1), torch.zeros((), dtype=i64, device=dev)).amax(1)
        info = {
            "root_actions": actions[r_f],
            "root_q": torch.where(unlocked, rq, torch.full_like(rq, math.nan)),
            "root_n": torch.where(unlocked, rn, torch.zeros_like(rn)),
            "tree_size": n_nodes.clone(),
            "max_depth": max_depth,
            "iterations": it,
            "void_simulations": void,
            "plan_time_s": time.perf_counter() - t_start,
        }
        if return_tree:
            keep = slice(0, N1 - 1)

            def v2(t, *tail):
                return t.view(B, N1, *tail)[:, keep]

            info["tree"] = Tree(
                mean=v2(mean, S), cov=v2(cov, S, S), visits=v2(visits).long(), depth=v2(depth),
                parent=v2(parent), parent_slot=v2(pslot), reward=v2(reward), n_actions=v2(nact).long(),
                actions=v2(actions, Ka, U), q=v2(qmean, Ka), edge_visits=v2(ndone, Ka).long(),
                n_children=v2(nchild, Ka), size=n_nodes.clone())
        return PlanResult(act, value, info)
