"""The descents of one MCTS-DPW wave, for all B trees and W simulations, as one compiled CPU loop (numba).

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

__all__ = ["descend_wave"]


@njit(cache=True, error_model="numpy")
def descend_wave(visits, nact, qmean, nsa, ndone, vsum, vcnt, nchild, nchild_done, edge_id, child_tab,
                 terminal, reward, tval, parent, pslot, depth, n_nodes, n_edges,
                 pick, widen_a, widen_s, log_n, n1, ka, ks, c, gamma, in_flight_rule,
                 path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, void, root_unreturned):
    """Run the w descents of a wave in each of the B trees, one after another within a tree.

    Tree arrays (flat over B * N1 nodes, mutated): visits, nact, vsum, vcnt, reward, tval (B*N1,) float64;
    qmean, nsa, ndone (B*N1, Ka) float64; nchild, nchild_done, edge_id (B*N1, Ka) int64; child_tab
    (B*N1, Ks) int64; terminal (B*N1,) bool; parent, pslot, depth (B*N1,) int64; n_nodes, n_edges (B,) int64.
    pick (B, w, D) float64: uniform draws choosing an existing child per level. widen_a, widen_s, log_n
    (n + 1,) float64: k_a N^alpha_a, k_s N^alpha_s, log N by count. Outputs (written): path_f, path_s
    (B, w, D) int64, path_r (B, w, D) float64, exp_level, exp_f, exp_slot, new_f (B, w) int64, void (B, w)
    bool, root_unreturned (B, Ka) float64 (incremented).
    """
    B = pick.shape[0]
    w = pick.shape[1]
    D = pick.shape[2]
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
            for lv in range(D):
                f = base + node
                if terminal[f]:
                    break
                nb = visits[f]
                na = nact[f]
                if na < ka and na <= widen_a[int(nb)]:
                    na = na + 1.0
                    nact[f] = na
                ltn = log_n[int(nb)]
                best = neg_inf
                a = -1
                if in_flight_rule:
                    vhat = vsum[f] / max(vcnt[f], 1.0)
                for s in range(int(na)):
                    nr = nsa[f, s]
                    q = qmean[f, s]
                    if in_flight_rule:
                        nc = nchild[f, s]
                        if nc > 0 and nchild_done[f, s] == 0 and not (nc < ks and nc <= widen_s[int(nr)]):
                            continue  # may not widen and every child is in flight: not selectable
                        if ndone[f, s] == 0.0 and nr > 0.0:
                            q = vhat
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
                jj = min(int(pick[b, j, lv] * ncd), ncd - 1)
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


def warm_up() -> None:
    """Compile (or load from the cache) the kernel for the dtypes the planner uses."""
    f8, i8 = np.zeros(2), np.zeros(2, dtype=np.int64)
    f8k, i8k = np.zeros((2, 1)), np.full((2, 1), -1, dtype=np.int64)
    descend_wave(f8.copy(), f8.copy(), f8k.copy(), f8k.copy(), f8k.copy(), f8.copy(), f8.copy(), i8k * 0,
                 i8k * 0, i8k.copy(), i8k * 0, np.zeros(2, dtype=np.bool_), f8.copy(), f8.copy(), i8.copy(),
                 i8.copy(), i8.copy(), np.ones(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                 np.zeros((1, 1, 1)), np.zeros(3), np.zeros(3), np.zeros(3), 2, 1, 1, 1.0, 0.99, True,
                 np.zeros((1, 1, 1), dtype=np.int64), np.zeros((1, 1, 1), dtype=np.int64), np.zeros((1, 1, 1)),
                 np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1), dtype=np.int64),
                 np.zeros((1, 1), dtype=np.int64), np.zeros((1, 1), dtype=np.int64),
                 np.zeros((1, 1), dtype=np.bool_), np.zeros((1, 1)))
