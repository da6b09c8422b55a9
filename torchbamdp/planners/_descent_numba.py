"""The descents of one MCTS-DPW wave, for all B trees and W simulations, as one compiled CPU loop (numba),
and the gathers and scatters of the wave's backup.

The same selection, widening and in-flight rule as ``MCTSDPW._descend_torch`` (the reference), on numpy
views of the same flat tree storage (shapes in :class:`~torchbamdp.planners.mcts_dpw.SearchTree`), mutated
in place. Floating-point operations are the reference's, in the same order, and every power and logarithm
comes from the shared tables (``widen_a``, ``widen_s``, ``log_n``), so the two give bit-identical trees.

Compiled on first use and cached on disk (``cache=True``: numba's ``__pycache__`` next to this file, or
``NUMBA_CACHE_DIR``); importing this module compiles nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["descend_wave", "backup_levels", "backup_scatter", "expand_gather", "expand_scatter"]

# splitmix64's finaliser and the golden-ratio step of :mod:`torchbamdp.random` (int64, wrapping arithmetic),
# written here rather than imported: numba freezes globals into its on-disk cache, which is keyed by this file only
# (tests/test_planner.py compares the kernels' draws with RowRNG's, bit for bit)
_M1 = -4658895280553007687
_M2 = -7723592293110705685
_GOLD = -7046029254386353131


@njit(cache=True, inline="always")
def _srl(z, k):
    return (z >> k) & ((1 << (64 - k)) - 1)


@njit(cache=True, inline="always")
def _mix(z):
    z = (z ^ _srl(z, 30)) * _M1
    z = (z ^ _srl(z, 27)) * _M2
    return z ^ _srl(z, 31)


@njit(cache=True, error_model="numpy")
def descend_wave(visits, nact, qmean, nsa, ndone, vsum, vcnt, nchild, nchild_done, edge_id, child_tab,
                 terminal, reward, tval, parent, pslot, depth, n_nodes, n_edges,
                 keys, child_h0, it0, w, depth_max, widen_a, widen_s, log_n, n1, ka, ks, c, gamma, in_flight_rule,
                 path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, void, root_unreturned,
                 propose, keys_w, w_full, act_h, actions, u_max, root_force, root_fixed, q_minmax):
    """Run the w descents of a wave in each of the B trees, one after another within a tree.

    Tree arrays (flat over B * N1 nodes, mutated): visits, nact, vsum, vcnt, reward, tval (B*N1,) float64;
    qmean, nsa, ndone (B*N1, Ka) float64; nchild, nchild_done, edge_id (B*N1, Ka) int64; child_tab
    (B*N1, Ks) int64; terminal (B*N1,) bool; parent, pslot, depth (B*N1,) int64; n_nodes, n_edges (B,) int64.
    keys (B,) int64: the rows' :class:`~torchbamdp.random.RowRNG` keys; descent j of the wave chooses an existing
    child at level l with ``RowRNG(keys).uniform((TAG_CHILD, it0 + j), D)[:, l]``, computed here when needed
    (``child_h0`` = ``_tag_key((TAG_CHILD,))``, the same integer hash: the same numbers as the torch
    reference's ``_uniform_tags``). w descents per tree, depth_max = D levels. widen_a, widen_s, log_n
    (n + 1,) float64: k_a N^alpha_a, k_s N^alpha_s, log N by count. Outputs (written): path_f, path_s
    (B, w, D) int64, path_r (B, w, D) float64, exp_level, exp_f, exp_slot, new_f (B, w) int64, void (B, w)
    bool, root_unreturned (B, Ka) float64 (incremented).
    propose: also draw each new child's Ka uniform candidate actions (``DPWConfig.action_proposal="uniform"``):
    actions (B*N1, Ka, U) float64 of the new child = (2 u - 1) u_max (u_max (U,)), u =
    ``RowRNG(keys_w[b * w_full + j]).uniform(TAG_ACTIONS, wave), Ka, U)`` with act_h its tag key: the numbers of
    ``MCTSDPW._propose`` on descent j's stream (keys_w (B * w_full,) int64).
    root_force (B, w) int64: the root action slot descent j must take (sequential halving), -1 for the UCB
    choice; a forced slot that is not selectable (locked, or blocked by the in-flight rule) falls back to UCB.
    root_fixed: the root's unlocked actions are fixed (no action widening at the root).
    q_minmax: UCB on Q normalised to [0, 1] by the min and max over the node's selectable actions with a value
    (``DPWConfig.q_normalization="min_max"``; 0 when they are all equal, 1 for an action without one).
    """
    B = keys.shape[0]
    D = depth_max
    trash = n1 - 1
    neg_inf = -math.inf
    for b in range(B):
        base = b * n1
        for j in range(w):
            for lv in range(D):
                path_f[b, j, lv] = base + trash
                path_s[b, j, lv] = 0
                path_r[b, j, lv] = 0.0
            exp_level[b, j] = -1
            exp_f[b, j] = base + trash
            exp_slot[b, j] = 0
            new_f[b, j] = base + trash
            void[b, j] = False
            node = 0
            dead_level = -1
            # this descent's stream: _tag_key((it0 + j,), child_h0) mixed with the row key (RowRNG._bits)
            tk = _mix(child_h0 + (it0 + j) * _GOLD + 1)
            row_base = _mix(keys[b] + tk)
            for lv in range(D):
                f = base + node
                if terminal[f]:
                    break
                nb = visits[f]
                na = nact[f]
                if na < ka and na <= widen_a[int(nb)] and not (lv == 0 and root_fixed):
                    na = na + 1.0
                    nact[f] = na
                ltn = log_n[int(nb)]
                best = neg_inf
                a = -1
                if in_flight_rule:
                    vhat = vsum[f] / max(vcnt[f], 1.0)
                if lv == 0 and root_force[b, j] >= 0:
                    s = root_force[b, j]
                    if s < int(na):
                        a = s
                        if in_flight_rule:
                            nc = nchild[f, s]
                            if nc > 0 and nchild_done[f, s] == 0 and not (nc < ks and nc <= widen_s[int(nsa[f, s])]):
                                a = -1
                lo = math.inf
                hi = -math.inf
                if q_minmax and a < 0:  # the range of the values the UCB below sees
                    for s in range(int(na)):
                        nr = nsa[f, s]
                        q = qmean[f, s]
                        if in_flight_rule:
                            nc = nchild[f, s]
                            if nc > 0 and nchild_done[f, s] == 0 and not (nc < ks and nc <= widen_s[int(nr)]):
                                continue
                            if ndone[f, s] == 0.0 and nr > 0.0:
                                q = vhat
                        if ndone[f, s] > 0.0 or nr > 0.0:
                            lo = min(lo, q)
                            hi = max(hi, q)
                for s in range(int(na) if a < 0 else 0):
                    nr = nsa[f, s]
                    q = qmean[f, s]
                    if in_flight_rule:
                        nc = nchild[f, s]
                        if nc > 0 and nchild_done[f, s] == 0 and not (nc < ks and nc <= widen_s[int(nr)]):
                            continue  # may not widen and every child is in flight: not selectable
                        if ndone[f, s] == 0.0 and nr > 0.0:
                            q = vhat
                    if q_minmax:
                        if ndone[f, s] == 0.0 and nr == 0.0:
                            q = 1.0
                        elif hi > lo:
                            q = (q - lo) / (hi - lo)
                        else:
                            q = 0.0
                    if c > 0 and not (nr == 0.0 and ltn <= 0.0):
                        u = q + c * math.sqrt(ltn / nr)
                    else:
                        u = q
                    if a < 0 or u > best:
                        best = u
                        a = s
                if a < 0:
                    dead_level = lv
                    break
                path_f[b, j, lv] = f
                path_s[b, j, lv] = a
                n_a = nsa[f, a]
                nc = nchild[f, a]
                ncd = nchild_done[f, a]
                if lv == 0 and ndone[f, a] == 0.0:
                    root_unreturned[b, a] += 1.0
                widen = nc == 0 or (nc < ks and nc <= widen_s[int(n_a)])
                visits[f] += 1.0
                nsa[f, a] += 1.0
                if widen:
                    exp_level[b, j] = lv
                    exp_f[b, j] = f
                    exp_slot[b, j] = a
                    break
                pk = float(_srl(_mix(row_base + lv * _GOLD), 11)) * (2.0 ** -53)
                jj = min(int(pk * ncd), ncd - 1)
                child = child_tab[base + edge_id[f, a], jj]
                path_r[b, j, lv] = reward[base + child] + gamma * tval[base + child]
                node = child
            if dead_level >= 0:
                for lv in range(dead_level):
                    visits[path_f[b, j, lv]] -= 1.0
                    nsa[path_f[b, j, lv], path_s[b, j, lv]] -= 1.0
                    path_f[b, j, lv] = base + trash
                void[b, j] = True
                exp_level[b, j] = -1
                continue
            if exp_level[b, j] >= 0:
                ef = exp_f[b, j]
                es = exp_slot[b, j]
                nid = n_nodes[b]
                n_nodes[b] = nid + 1
                nf = base + nid
                parent[nf] = ef - base
                pslot[nf] = es
                depth[nf] = exp_level[b, j] + 1
                e = edge_id[ef, es]
                if e < 0:
                    e = n_edges[b]
                    n_edges[b] = e + 1
                    edge_id[ef, es] = e
                child_tab[base + e, nchild[ef, es]] = nid
                nchild[ef, es] += 1
                new_f[b, j] = nf
                if propose:
                    U = u_max.shape[0]
                    abase = _mix(keys_w[b * w_full + j] + act_h)
                    for i in range(ka * U):
                        u = float(_srl(_mix(abase + i * _GOLD), 11)) * (2.0 ** -53)
                        actions[nf, i // U, i % U] = (2.0 * u - 1.0) * u_max[i % U]


def warm_up() -> None:
    """Compile (or load from the cache) the kernel for the dtypes the planner uses."""
    f8, i8 = np.zeros(2), np.zeros(2, dtype=np.int64)
    f8k, i8k = np.zeros((2, 1)), np.full((2, 1), -1, dtype=np.int64)
    descend_wave(f8.copy(), f8.copy(), f8k.copy(), f8k.copy(), f8k.copy(), f8.copy(), f8.copy(), i8k * 0,
                 i8k * 0, i8k.copy(), i8k * 0, np.zeros(2, dtype=np.bool_), f8.copy(), f8.copy(), i8.copy(),
                 i8.copy(), i8.copy(), np.ones(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                 np.zeros(1, dtype=np.int64), 1, 0, 1, 1, np.zeros(3), np.zeros(3), np.zeros(3), 2, 1, 1, 1.0, 0.99,
                 True,
                 np.zeros((1, 1, 1), dtype=np.int64), np.zeros((1, 1, 1), dtype=np.int64), np.zeros((1, 1, 1)),
                 np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1), dtype=np.int64),
                 np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1), dtype=np.int64),
                 np.zeros((1, 1), dtype=np.bool_), np.zeros((1, 1)), True, np.zeros(1, dtype=np.int64), 1, 0,
                 np.zeros((2, 1, 1)), np.ones(1), np.full((1, 1), -1, dtype=np.int64), False, False)
    pf, pr = np.ones((1, 1, 1), dtype=np.int64), np.zeros((1, 1))
    used = backup_levels(pf, np.zeros((1, 1, 1)), np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1)), 3, pr)
    backup_scatter(pr, pf, np.zeros((1, 1, 1), dtype=np.int64), used, np.zeros((2, 1)), np.zeros((2, 1)),
                   np.zeros((2, 1)), np.zeros(2), np.zeros(2), True)


@njit(cache=True)
def backup_levels(path_f, path_r, exp_level, leaf_q, n1, pr):
    """The backup's inputs: the deepest level used by any descent of the wave (path_f (B, w, D) int64 not the
    tree's trash node; 0 when none), and pr (B * w, D) float64 (written for the levels used) = path_r with
    the leaf return leaf_q (B, w) at the expanded level (exp_level (B, w) >= 0), as ``MCTSDPW._backup``."""
    B, w, D = path_f.shape
    used = 0
    for b in range(B):
        trash = b * n1 + n1 - 1
        for j in range(w):
            k = 0
            for lv in range(D):
                if path_f[b, j, lv] != trash:
                    k += 1
            if k > used:
                used = k
    for b in range(B):
        for j in range(w):
            r = b * w + j
            for lv in range(used):
                pr[r, lv] = path_r[b, j, lv]
            el = exp_level[b, j]
            if el >= 0:
                pr[r, el] = leaf_q[b, j]
    return used


@njit(cache=True)
def backup_scatter(q, path_f, path_s, used, qsum, ndone, qmean, vsum, vcnt, in_flight_rule):
    """Scatter the discounted path returns q (B * w, >= used) float64 into the tree: qsum, ndone (B*N1, Ka) +=
    (in the row-major order of index_put_'s serial accumulation, so the same sums), then qmean = qsum /
    max(ndone, 1) at every touched edge, and (in-flight rule) the node values vsum, vcnt (B*N1,)."""
    B, w, D = path_f.shape
    for b in range(B):
        for j in range(w):
            r = b * w + j
            for lv in range(used):
                f = path_f[b, j, lv]
                s = path_s[b, j, lv]
                qsum[f, s] += q[r, lv]
                ndone[f, s] += 1.0
    for b in range(B):
        for j in range(w):
            for lv in range(used):
                f = path_f[b, j, lv]
                s = path_s[b, j, lv]
                qmean[f, s] = qsum[f, s] / max(ndone[f, s], 1.0)
    if in_flight_rule:
        for b in range(B):
            for j in range(w):
                r = b * w + j
                for lv in range(used):
                    f = path_f[b, j, lv]
                    vsum[f] += q[r, lv]
                    vcnt[f] += 1.0


@njit(cache=True)
def expand_gather(exp_level, exp_f, exp_slot, new_f, keys_w, w_full, actions, mean, cov, depth_max, rollout_depth,
                  idx, ef, es, nf, keys, u, pm, pc, steps):
    """The expanding descents of a wave, in row-major (b, j) order (``MCTSDPW._expand``'s ``nonzero``): for each,
    idx (flat b * w + j), ef, es (the expanded edge's node and slot), nf (the new child's node), keys (its
    RowRNG stream: keys_w[b * w_full + j]), u (its edge's action), pm, pc (the parent's mean and covariance) and
    steps (the roll-out length: depth_max - level - 1, or rollout_depth when >= 0). Returns their number R; the
    outputs' first R rows are written."""
    B, w = exp_level.shape
    S = mean.shape[1]
    U = actions.shape[2]
    R = 0
    for b in range(B):
        for j in range(w):
            el = exp_level[b, j]
            if el < 0:
                continue
            f = exp_f[b, j]
            s = exp_slot[b, j]
            idx[R] = b * w + j
            ef[R] = f
            es[R] = s
            nf[R] = new_f[b, j]
            keys[R] = keys_w[b * w_full + j]
            for k in range(U):
                u[R, k] = actions[f, s, k]
            for k in range(S):
                pm[R, k] = mean[f, k]
                for l in range(S):
                    pc[R, k, l] = cov[f, k, l]
            steps[R] = depth_max - el - 1 if rollout_depth < 0 else rollout_depth
            R += 1
    return R


@njit(cache=True)
def expand_scatter(R, idx, ef, es, nf, m1, c1, r1, ok, v, pess, gamma, mean, cov, reward, vsum, vcnt, nchild_done,
                   leaf):
    """Write the R new children of a wave into the tree (mean, cov, reward of the incoming transition, vsum = its
    value: the roll-out return v where its belief is valid (ok), else the pessimistic value pess; vcnt = 1),
    count them done on their edges (nchild_done), and set the leaf returns leaf (B * w,) = r1 + gamma * value at
    the expanding descents, 0 elsewhere (``MCTSDPW._expand``'s writes, the same arithmetic)."""
    S = mean.shape[1]
    for i in range(leaf.shape[0]):
        leaf[i] = 0.0
    for i in range(R):
        n = nf[i]
        for k in range(S):
            mean[n, k] = m1[i, k]
            for l in range(S):
                cov[n, k, l] = c1[i, k, l]
        reward[n] = r1[i]
        val = v[i] if ok[i] else pess[i]
        vsum[n] = val
        vcnt[n] = 1.0
        nchild_done[ef[i], es[i]] += 1
        leaf[idx[i]] = r1[i] + gamma * val
