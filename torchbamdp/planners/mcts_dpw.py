"""MCTS with UCT and double progressive widening over EKF beliefs, B trees advanced in lockstep.

The search is split the way mctx splits it: one mutable :class:`SearchTree` (flat tensor storage of B
trees) carried through :meth:`MCTSDPW._descend` (selection and widening of a wave's W simulations, the
in-flight rule of :class:`DPWConfig`), :meth:`MCTSDPW._expand` (G for the new children, validity and
pessimistic values, roll-outs) and :meth:`MCTSDPW._backup` (discounted returns scattered along the paths).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ..belief import Belief, valid_moments
from ..belief_mdp import BeliefMDP, sample_gaussian
from ..filters.ekf import EKF
from ..models.base import Model
from ..random import RowRNG, _GOLD, _mix, _srl, _tag_key
from .base import PlanResult
from .dpw_config import DPWConfig
from .rollout import PositionController
from .tree import Tree

__all__ = ["MCTSDPW", "SearchTree", "Wave", "numba_available"]

_TAG_ROOT_ACTIONS, _TAG_CHILD, _TAG_EXPAND, _TAG_ACTIONS, _TAG_ROLLOUT, _TAG_ROOT_VALUE = 11, 12, 13, 14, 15, 16
_CHILD_H0 = _tag_key((_TAG_CHILD,))  # the prefix key of the child-choice tags (_TAG_CHILD, iteration)
_GOLD_CRN, _CRN_WAVE = 0x2545F4914F6CDD1D, -1000  # the root's common-random-number streams and their wave tag


@functools.lru_cache(maxsize=None)
def _numba_kernel():
    """The numba kernels' module (:mod:`._descent_numba`: ``descend_wave``, ``backup_levels``,
    ``backup_scatter``), or None when numba does not import."""
    try:
        from . import _descent_numba
    except Exception:  # numba missing or broken: the torch path
        return None
    return _descent_numba


def numba_available() -> bool:
    """True when the numba descent and backup kernels import."""
    return _numba_kernel() is not None


@functools.lru_cache(maxsize=64)
def _count_tables(n: int, ka: float, aa: float, ks: float, as_: float) -> tuple[tuple, tuple, tuple]:
    """k_a N^alpha_a, k_s N^alpha_s and log N for N = 0..n (Python floats: one source for both kernels)."""
    wa = tuple(ka * math.pow(i, aa) for i in range(n + 1))
    ws = tuple(ks * math.pow(i, as_) for i in range(n + 1))
    ln = tuple(math.log(i) if i > 0 else -math.inf for i in range(n + 1))
    return wa, ws, ln


def _uniform_tags(rng: RowRNG, tags: list[tuple[int, ...]], n: int, dtype) -> Tensor:
    """(R, len(tags), n): ``rng.uniform(tag, n)`` for every tag at once (the same numbers)."""
    tk = torch.tensor([_tag_key(t) for t in tags], dtype=torch.int64, device=rng.keys.device)
    base = _mix(rng.keys.unsqueeze(1) + tk)  # (R, T)
    idx = torch.arange(n, dtype=torch.int64, device=rng.keys.device) * _GOLD
    return _srl(_mix(base.unsqueeze(2) + idx), 11).to(dtype) * (2.0 ** -53)


def _halving_schedule(n: int, m: int) -> list[tuple[int, int]]:
    """Sequential halving of n simulations over m root candidates (Karnin et al., ICML 2013; the root search
    of Danihelka et al., ICLR 2022): ceil(log2 m) phases of (visits per candidate k_p, candidates r_p), r_0 = m
    halved (rounded up) each phase, k_p = max(1, floor(n / (phases r_p))); the last phase takes what is left of
    n (so at most r_last - 1 simulations go unused). Identical for every row."""
    P = max(1, math.ceil(math.log2(m))) if m > 1 else 1
    out, r, used = [], m, 0
    for p in range(P):
        k = max(1, n // (P * r))
        if p == P - 1:
            k = max(1, (n - used) // r)
        if used + k * r > n:
            k = (n - used) // r
            if k <= 0:
                break
        out.append((k, r))
        used += k * r
        r = max(1, math.ceil(r / 2))
    return out


@dataclass
class SearchTree:
    """Working storage of B search trees, flat over B * N1 nodes (N1 = n + 2; the last node of each tree is a
    trash slot for masked writes). Mutated in place during one :meth:`MCTSDPW.plan` call; the exported,
    frozen view is :class:`~torchbamdp.planners.tree.Tree`. Counts are float64 (exact below 2**53): they
    index the widening tables and enter the UCB formula directly.
    """

    mean: Tensor         # (B*N1, S) belief mean of each node
    cov: Tensor          # (B*N1, S, S) belief covariance
    visits: Tensor       # (B*N1,) float64 N(b), in-flight visits included
    depth: Tensor        # (B*N1,) int64 depth (root 0)
    parent: Tensor       # (B*N1,) int64 parent node id within its tree (-1 root)
    pslot: Tensor        # (B*N1,) int64 action slot of the incoming edge (-1 root)
    reward: Tensor       # (B*N1,) reward R(mean(parent), a) of the incoming transition
    terminal: Tensor     # (B*N1,) bool: a diverged belief (nothing below it)
    tval: Tensor         # (B*N1,) value of the horizon below a terminal node (pessimistic), 0 otherwise
    vsum: Tensor         # (B*N1,) roll-out value at creation + completed returns through the node
    vcnt: Tensor         # (B*N1,) number of terms in vsum (node value V(b) = vsum / vcnt)
    nact: Tensor         # (B*N1,) float64 unlocked actions
    actions: Tensor      # (B*N1, Ka, U) candidate actions, drawn at creation
    qsum: Tensor         # (B*N1, Ka) sum of completed returns
    rq2: Tensor          # (B, Ka) sum of squared completed returns of the root's edges (``prior_unless_better``)
    qmean: Tensor        # (B*N1, Ka) Q(b, a) = qsum / ndone (0 before any)
    ndone: Tensor        # (B*N1, Ka) float64 completed returns
    nsa: Tensor          # (B*N1, Ka) float64 N(b, a), in-flight visits included
    nchild: Tensor       # (B*N1, Ka) int64 children generated, in flight included
    nchild_done: Tensor  # (B*N1, Ka) int64 children whose belief is computed
    edge_id: Tensor      # (B*N1, Ka) int64 row of the edge in child_tab (-1 before its first child)
    child_tab: Tensor    # (B*N1, Ks) int64 children node ids per edge, row b * N1 + edge id
    n_nodes: Tensor      # (B,) int64
    n_edges: Tensor      # (B,) int64
    base: Tensor         # (B,) int64 flat index of each root, b * N1
    n1: int              # nodes per tree, trash included

    @classmethod
    def empty(cls, B: int, n_iter: int, S: int, U: int, Ka: int, Ks: int, *, dtype, device) -> "SearchTree":
        N1 = n_iter + 2
        R = B * N1
        f = dict(dtype=dtype, device=device)
        i = dict(dtype=torch.int64, device=device)
        return cls(
            mean=torch.zeros(R, S, **f), cov=torch.zeros(R, S, S, **f), visits=torch.zeros(R, **f),
            depth=torch.zeros(R, **i), parent=torch.full((R,), -1, **i), pslot=torch.full((R,), -1, **i),
            reward=torch.zeros(R, **f), terminal=torch.zeros(R, dtype=torch.bool, device=device),
            tval=torch.zeros(R, **f), vsum=torch.zeros(R, **f), vcnt=torch.zeros(R, **f), nact=torch.zeros(R, **f),
            actions=torch.zeros(R, Ka, U, **f), qsum=torch.zeros(R, Ka, **f), rq2=torch.zeros(B, Ka, **f), qmean=torch.zeros(R, Ka, **f),
            ndone=torch.zeros(R, Ka, **f), nsa=torch.zeros(R, Ka, **f), nchild=torch.zeros(R, Ka, **i),
            nchild_done=torch.zeros(R, Ka, **i), edge_id=torch.full((R, Ka), -1, **i),
            child_tab=torch.zeros(R, Ks, **i), n_nodes=torch.ones(B, **i), n_edges=torch.zeros(B, **i),
            base=torch.arange(B, **i) * N1, n1=N1)

    def reset(self) -> "SearchTree":
        """Back to the state of :meth:`empty` in place (a planner reuses its working tree between calls: filling
        warm memory is several times cheaper than allocating ~170 MB of fresh zeroed pages at B = 30, n = 2000)."""
        for name in ("mean", "cov", "visits", "depth", "reward", "terminal", "tval", "vsum", "vcnt", "nact",
                     "actions", "qsum", "rq2", "qmean", "ndone", "nsa", "nchild", "nchild_done", "child_tab", "n_edges"):
            getattr(self, name).zero_()
        for name in ("parent", "pslot", "edge_id"):
            getattr(self, name).fill_(-1)
        self.n_nodes.fill_(1)
        return self

    @property
    def trash(self) -> Tensor:
        """(B,) flat index of each tree's trash node."""
        return self.base + (self.n1 - 1)

    # numpy views for the numba descent kernel, made once per tree (the storage is mutated in place, never
    # replaced, so the views stay valid across waves, calls and :meth:`reset`)
    _KERNEL_FIELDS = ("visits", "nact", "qmean", "nsa", "ndone", "vsum", "vcnt", "nchild", "nchild_done", "edge_id",
                      "child_tab", "terminal", "reward", "tval", "parent", "pslot", "depth", "n_nodes", "n_edges")

    def numpy_views(self) -> tuple:
        """The descent kernel's tree arrays (``_KERNEL_FIELDS``) as numpy views of this tree's CPU tensors."""
        v = self.__dict__.get("_np_views")
        if v is None:
            v = self.__dict__["_np_views"] = tuple(self.numpy_view(k) for k in self._KERNEL_FIELDS)
        return v

    def numpy_view(self, name: str):
        """The numpy view of the field ``name`` (a CPU tensor of this tree), made once."""
        c = self.__dict__.setdefault("_np_view", {})
        v = c.get(name)
        if v is None:
            v = c[name] = getattr(self, name).numpy()
        return v

    def u_max_np(self, u_max: Tensor):
        """(U,) float64 numpy copy of the action bound (for the kernel's proposals), kept while it is the same."""
        c = self.__dict__.get("_np_umax")
        if c is None or c[0] is not u_max or c[1] != u_max._version:
            c = self.__dict__["_np_umax"] = (u_max, u_max._version, u_max.detach().to(torch.float64).cpu().numpy().copy())
        return c[2]

    def numpy_tables(self, tables: tuple[Tensor, ...]) -> tuple:
        """numpy views of the widening tables (kept with the tensors they view)."""
        c = self.__dict__.get("_np_tables")
        if c is None or c[0] is not tables:
            c = self.__dict__["_np_tables"] = (tables, tuple(x.numpy() for x in tables))
        return c[1]

    def wave_buffers(self, w: int, D: int) -> tuple["Wave", tuple]:
        """(a :class:`Wave` of fresh-per-shape output tensors (B, w, ...), their numpy views in the kernel's
        order), reused by every wave of width w: a wave's outputs are consumed by its expansion and backup
        before the next wave is descended."""
        cache = self.__dict__.setdefault("_wave_bufs", {})
        hit = cache.get((w, D))
        if hit is None:
            B, i64 = self.n_nodes.shape[0], torch.int64
            dev, dt = self.mean.device, self.mean.dtype
            wave = Wave(path_f=torch.empty(B, w, D, dtype=i64, device=dev),
                        path_s=torch.empty(B, w, D, dtype=i64, device=dev),
                        path_r=torch.empty(B, w, D, dtype=dt, device=dev),
                        exp_level=torch.empty(B, w, dtype=i64, device=dev), exp_f=torch.empty(B, w, dtype=i64, device=dev),
                        exp_slot=torch.empty(B, w, dtype=i64, device=dev), new_f=torch.empty(B, w, dtype=i64, device=dev),
                        void=torch.empty(B, w, dtype=torch.bool, device=dev))
            hit = cache[(w, D)] = (wave, tuple(getattr(wave, f.name).numpy() for f in fields(Wave)))
        return hit


@dataclass(frozen=True)
class Wave:
    """The W descents of one wave in B trees (output of the selection, input of expansion and backup)."""

    path_f: Tensor     # (B, W, D) int64 flat node per level (the tree's trash node past the path's end)
    path_s: Tensor     # (B, W, D) int64 action slot per level
    path_r: Tensor     # (B, W, D) reward of each transition taken to an existing child (+ gamma tval if terminal)
    exp_level: Tensor  # (B, W) int64 level of the expanded edge, -1 for none (terminal, depth D, or void)
    exp_f: Tensor      # (B, W) int64 flat node of the expanded edge
    exp_slot: Tensor   # (B, W) int64 its action slot
    new_f: Tensor      # (B, W) int64 flat id allocated for the new child (trash if none)
    void: Tensor       # (B, W) bool: no selectable action was found (W > 1 only); nothing is backed up


class MCTSDPW:
    """Monte Carlo tree search with double progressive widening on the belief MDP (Sec. IV-A).

    One tree per belief row; all trees advance in lockstep as tensors, on the belief's device. A row's
    result depends only on its belief, the seed drawn from ``generator`` and its row id, never on the other
    rows or on B (except under ``time_budget_s``). A fresh tree is built at every call (MCTS.jl's
    ``keep_tree`` cannot match continuous beliefs); its working storage (B * (n + 2) nodes) is kept between calls
    of the same shapes and reset in place, which is several times cheaper than fresh zeroed memory
    (:meth:`release` drops it; a call with ``return_tree=True`` uses storage of its own).

    Semantics (MCTS.jl ``DPWSolver``, exactly when ``simulations_in_flight == 1``). For each simulation,
    descend from the root with d = depth:

    1. At belief node b: if #actions(b) <= k_action * N(b)^alpha_action (N(b) before this visit, so the
       first visit adds one), unlock the next candidate action (``action_proposal``).
    2. Choose argmax over unlocked actions of UCB = Q(b,a) + c sqrt(log N(b) / N(b,a)); when log N(b) <= 0
       and N(b,a) = 0 (or c = 0), UCB = Q(b,a); otherwise N(b,a) = 0 gives +inf. Ties go to the first.
       Q starts at 0.
    3. At (b, a): if it has no child or #children <= k_state * N(b,a)^alpha_state, generate a child with
       G (:class:`~torchbamdp.BeliefMDP`) and take q = r + gamma * V, V the discounted return of the roll-out
       policy from the child (``rollout_depth``, ``rollout_mode``); else revisit a child drawn uniformly
       among the generated transitions, q = r + gamma * simulate(child, d - 1). At d = 0 the value is 0.
    4. Back up along the path: N(b) += 1, N(b,a) += 1, Q(b,a) = mean of the returns q backed up through it.

    With W > 1 simulations in flight, the batching rule of :class:`DPWConfig` (WU-UCT counts, parent-value
    Q for edges with no completed return, in-flight children counted against the widening bound). Diverged
    beliefs (:func:`~torchbamdp.belief.valid_moments` fails) are terminal with a pessimistic value
    (:class:`DPWConfig`).

    The root action is argmax Q over the visited root actions (``root_action="most_visited"``: argmax N;
    ``"prior_unless_better"``: the root prior's action unless another beats it with confidence). The root's own
    options (``root_prior``, ``root_crn``, ``root_search="sequential_halving"``) are :class:`DPWConfig`'s.
    MCTS.jl's argmax also sees unlocked actions never visited (Q = 0); with W = 1 every unlocked root action
    is visited at once unless rewards can be positive, so the two agree for the paper's (negative) rewards.

    Args:
        model: the system the beliefs are over.
        config: :class:`DPWConfig`.
        filter: the EKF inside G (default ``EKF(model)``).
        rollout_policy: the roll-out policy, anything with ``action(mean (R, S), cov (R, S, S)) -> (R, U)``
            and ``config_dict()`` (a tuned :class:`PositionController` or
            :class:`~torchbamdp.planners.BeliefFeedbackPolicy`); default: ``PositionController`` with the
            config's ``rollout_kp``/``rollout_kd``.
        root_prior: the planner whose action is the root's first candidate when ``config.root_prior ==
            "mpc"`` (anything with ``plan(belief) -> PlanResult`` and ``config_dict()``; default
            ``MPC(model, MPCConfig(fallback_gain=rollout_kp))``, built at the first call).
    """

    def __init__(self, model: Model, config: DPWConfig | None = None, *, filter: EKF | None = None,
                 rollout_policy=None, root_prior=None) -> None:
        self.model = model
        self.config = config or DPWConfig()
        if root_prior is not None and self.config.root_prior != "mpc":
            raise ValueError(f"root_prior: a prior planner is used only with DPWConfig.root_prior='mpc', "
                             f"got root_prior={self.config.root_prior!r}")
        self._root_prior = root_prior
        self.mdp = BeliefMDP(model, filter, learn_params=self.config.learn_in_search,
                             reward_at=self.config.reward_at)
        self._custom_rollout = rollout_policy is not None
        self.rollout_policy = rollout_policy if rollout_policy is not None else \
            PositionController(model, self.config.rollout_kp, self.config.rollout_kd)

    def config_dict(self) -> dict:
        out = {"class": type(self).__name__, **self.config.to_dict(), "filter": self.mdp.filter.config_dict()}
        if self._custom_rollout:
            out["rollout_policy"] = self.rollout_policy.config_dict()
        if self.config.root_prior == "mpc":
            out["root_prior_planner"] = self._prior_planner().config_dict()
        return out

    def _prior_planner(self):
        """The planner of ``root_prior="mpc"`` (the one given, else a CE-MPC built once)."""
        if self._root_prior is None:
            from .mpc import MPC, MPCConfig
            kp = self.config.rollout_kp
            self._root_prior = MPC(self.model, MPCConfig(fallback_gain=float(kp if isinstance(kp, (int, float))
                                                                             else max(kp))))
        return self._root_prior

    def _root_candidates(self, belief: Belief, rng: RowRNG, Ka: int) -> tuple[Tensor, Tensor | None]:
        """The root's Ka candidate actions (B, Ka, U): the proposal rule's, slot 0 replaced by the root prior's
        action (``DPWConfig.root_prior``); and that prior action (B, U) (None without a root prior)."""
        acts = self._propose(belief.mean, belief.cov, rng, (_TAG_ROOT_ACTIONS,), Ka)
        kind = self.config.root_prior
        if kind == "none":
            return acts, None
        if kind == "policy":
            prior = self.rollout_policy.action(belief.mean, belief.cov)
        else:
            prior = self._prior_planner().plan(belief).action.to(dtype=belief.dtype, device=belief.device)
        m = self.model
        prior = torch.maximum(torch.minimum(prior, m.u_max), -m.u_max)
        acts = acts.clone()
        acts[:, 0] = prior
        return acts, prior
    # ---------------------------------------------------------------------------------------------- helpers
    def _propose(self, mean: Tensor, cov: Tensor, rng: RowRNG, tag: tuple[int, ...], ka: int) -> Tensor:
        """Ka candidate actions (R, Ka, U) for nodes with beliefs ``mean`` (R, S), ``cov`` (R, S, S)."""
        cfg, m = self.config, self.model
        u = rng.uniform(tag, ka, m.u_dim, dtype=mean.dtype)
        acts = (2.0 * u - 1.0) * m.u_max
        if cfg.action_proposal == "uniform":
            return acts
        with torch.no_grad():  # a tunable policy's parameters require grad: no graph inside the search
            pol = self.rollout_policy.action(mean, cov)  # (R, U), as in the belief roll-out
        if cfg.action_proposal == "policy_gaussian":
            z = rng.normal(tag + (1,), ka, m.u_dim, dtype=mean.dtype)
            acts = torch.maximum(torch.minimum(pol.unsqueeze(1) + cfg.proposal_std * m.u_max * z, m.u_max),
                                 -m.u_max)
        acts = acts.clone()
        acts[:, 0] = pol
        return acts

    def _worst_reward(self, mean: Tensor) -> Tensor:
        """(R,) smallest reward over the 2^U corners of the action box at belief means ``mean`` (R, S)."""
        m = self.model
        U = m.u_dim
        bits = torch.tensor([[(k >> j) & 1 for j in range(U)] for k in range(2 ** U)], dtype=mean.dtype,
                            device=mean.device)
        corners = (2.0 * bits - 1.0) * m.u_max  # (2^U, U)
        R = mean.shape[0]
        r = m.reward(mean.repeat_interleave(2 ** U, 0), corners.repeat(R, 1)).view(R, 2 ** U)
        return r.amin(1)

    def _pessimistic(self, mean: Tensor, steps: Tensor) -> Tensor:
        """(R,) r_worst(mean) * (1 + gamma + ... + gamma^(steps - 1)): the value of a diverged horizon."""
        g = self.config.discount
        k = steps.to(mean.dtype)
        geo = k if g == 1.0 else (1.0 - g ** k) / (1.0 - g)
        return self._worst_reward(mean) * geo

    def _compiled_rollout(self):
        """The compiled steps (:mod:`._compiled_rollout`) when ``TORCHBAMDP_COMPILE=1`` asks for them and they
        compute what the eager steps do, else None (eager, the reference); looked up once per plan call (the
        environment, the model and the filter do not change during one: :meth:`_per_call`)."""
        return self._per_call("comp", self._find_compiled_rollout)

    def _per_call(self, key: str, make):
        """``make()``, computed once per :meth:`plan` call and kept under ``key`` until the call ends (what cannot
        change during a search: the compiled steps, the proposal rule, the roll-out gains and noise constants the
        compiled steps read); outside a plan call computed every time."""
        memo = self.__dict__.get("_plan_memo")
        if memo is None:
            return make()
        if key not in memo:
            memo[key] = make()
        return memo[key]

    def _find_compiled_rollout(self):
        from ._compiled_rollout import CompiledRollout, compile_requested
        if not compile_requested() or not CompiledRollout.usable(self):
            return None
        comp = self.__dict__.get("_compiled")
        if comp is False:  # compiling failed once in this planner
            return None
        if comp is None:
            comp = self.__dict__["_compiled"] = CompiledRollout(self)
        return comp

    def _compiled_call(self, comp, name: str, *args):
        """The compiled steps' method ``name`` (*args), or None after warning once and turning them off when
        compiling or running them fails (no working compiler: inductor needs a C++ toolchain). Graphs built with
        inductor's C++ wrapper are first rebuilt once without it (``CompiledRollout(cpp_wrapper=False)``) and the
        call retried."""
        try:
            return getattr(comp, name)(*args)
        except Exception as exc:
            if comp.options.get("cpp_wrapper"):
                from ._compiled_rollout import CompiledRollout
                warnings.warn(f"TORCHBAMDP_COMPILE=1: the compiled roll-out failed with inductor's C++ wrapper "
                              f"({type(exc).__name__}: {str(exc)[:200]}); retrying with its Python wrapper",
                              RuntimeWarning, stacklevel=3)
                new = self.__dict__["_compiled"] = CompiledRollout(
                    self, compile=comp.compiled, belief_graph=comp.belief_graph, belief_rollout=comp.belief_rollout,
                    cpp_wrapper=False)
                self.__dict__.get("_plan_memo", {}).pop("comp", None)
                if not new.options.get("cpp_wrapper"):  # (never again with it: no second retry)
                    return self._compiled_call(new, name, *args)
            warnings.warn(f"TORCHBAMDP_COMPILE=1: the compiled roll-out failed ({type(exc).__name__}: "
                          f"{str(exc)[:200]}); using the eager roll-out", RuntimeWarning, stacklevel=3)
            self.__dict__["_compiled"] = False
            self.__dict__.get("_plan_memo", {}).pop("comp", None)
            return None

    def _rollout(self, mean: Tensor, cov: Tensor, steps: Tensor, rng: RowRNG, wave: int) -> Tensor:
        """Discounted return (R,) of the roll-out policy for ``steps`` (R,) steps from each belief. With
        ``TORCHBAMDP_COMPILE=1`` every step is one call of a compiled graph (:meth:`_compiled_rollout`); the rows
        that needed an eager fallback (eigh factor, LU gain) in some live step are redone eagerly."""
        horizon = int(steps.max()) if steps.numel() else 0
        if self.config.rollout_mode == "state":
            s = self.model.clamp_params(sample_gaussian(mean, cov, rng, (_TAG_ROLLOUT, wave, -1)))
            comp = self._compiled_rollout() if horizon > 0 else None
            if comp is not None:
                out = self._compiled_call(comp, "rollout", s, None, steps, rng.keys, (_TAG_ROLLOUT, wave),
                                          horizon, True)
                if out is not None:
                    return out[0]
            return self._rollout_state(s, steps, rng, wave, horizon)
        comp = self._compiled_rollout() if horizon > 0 else None
        if comp is not None and comp.belief_rollout:
            out = self._compiled_call(comp, "rollout", mean, cov, steps, rng.keys, (_TAG_ROLLOUT, wave), horizon)
            if out is not None:
                ret, redo = out
                if bool(redo.any()):  # one host read per roll-out; the rows that needed a fallback, eagerly
                    i = redo.nonzero().squeeze(1)
                    ret = ret.clone()
                    ret[i] = self._rollout_eager(mean[i], cov[i], steps[i], rng[i], wave, int(steps[i].max()))
                return ret
        return self._rollout_eager(mean, cov, steps, rng, wave, horizon)

    def _rollout_eager(self, mean: Tensor, cov: Tensor, steps: Tensor, rng: RowRNG, wave: int, horizon: int
                       ) -> Tensor:
        """The eager belief roll-out (the reference of the compiled one)."""
        gamma = self.config.discount
        ret = torch.zeros(mean.shape[0], dtype=mean.dtype, device=mean.device)
        disc = 1.0
        alive = torch.ones_like(steps, dtype=torch.bool)
        for t in range(horizon):
            with torch.no_grad():  # a tunable policy's parameters require grad: no graph inside the search
                u = self.rollout_policy.action(mean, cov)
            nm, nc, r = self.mdp._generate(mean, cov, u, rng, (_TAG_ROLLOUT, wave, t))
            ok = valid_moments(nm, nc)
            live = (steps > t) & alive
            ret = ret + torch.where(live, disc * r, torch.zeros_like(r))
            broke = live & ~ok & (steps > t + 1)
            if bool(broke.any()):  # the rest of a diverged roll-out is valued pessimistically
                ret = ret + torch.where(broke, disc * gamma * self._pessimistic(mean, steps - t - 1),
                                        torch.zeros_like(r))
            alive = alive & ok
            mean = torch.where(alive.unsqueeze(1), nm, mean)
            cov = torch.where(alive.view(-1, 1, 1), nc, cov)
            disc *= gamma
        return ret

    def _rollout_state(self, s: Tensor, steps: Tensor, rng: RowRNG, wave: int, horizon: int) -> Tensor:
        """``rollout_mode="state"`` (eager): the augmented states s (R, S) drawn from the beliefs, rolled forward
        with the model's dynamics and process noise; policy and reward on that state."""
        m, gamma = self.model, self.config.discount
        lq, _ = self.mdp._noise_factors()
        ret = torch.zeros(s.shape[0], dtype=s.dtype, device=s.device)
        disc = 1.0
        alive = torch.ones_like(steps, dtype=torch.bool)
        for t in range(horizon):
            with torch.no_grad():
                u = self.rollout_policy.action(s)
            r = m.reward(s, u)
            live = (steps > t) & alive
            ret = ret + torch.where(live, disc * r, torch.zeros_like(r))
            sn = m.clamp_params(m.dynamics(s, u) + rng.normal((_TAG_ROLLOUT, wave, t), m.s_dim, dtype=s.dtype)
                                @ lq.T)
            ok = torch.isfinite(sn).all(1)
            broke = live & ~ok & (steps > t + 1)
            if bool(broke.any()):
                ret = ret + torch.where(broke, disc * gamma * self._pessimistic(s, steps - t - 1),
                                        torch.zeros_like(r))
            alive = alive & ok
            s = torch.where(alive.unsqueeze(1), sn, s)
            disc *= gamma
        return ret

    def _kernel(self, device: torch.device):
        d = self.config.descent
        if d == "torch" or (d == "auto" and device.type != "cpu"):
            return None
        k = _numba_kernel()
        if k is None and d == "numba":
            raise ValueError("DPWConfig.descent: 'numba' needs the numba package (pip install numba)")
        if k is not None and device.type != "cpu":
            raise ValueError(f"DPWConfig.descent: 'numba' needs CPU tensors, got device {device}")
        return k

    # ---------------------------------------------------------------------------------------------- search
    def _descend(self, tree: SearchTree, rng: RowRNG, it: int, w: int, tables: tuple[Tensor, Tensor, Tensor],
                 root_unreturned: Tensor, in_flight: bool, rng_w: RowRNG, wave_no: int,
                 root_force: Tensor | None = None) -> Wave:
        """Selection and widening of one wave: w descents per tree, one after another, new children allocated
        (their beliefs are computed by :meth:`_expand`). Descent j draws its child choices from ``rng`` at the tag
        ``(_TAG_CHILD, it + j)`` (uniform (B, D), one per level). The numba kernel also draws the new children's
        uniform candidate actions (:meth:`_kernel_proposes`; descent j's stream of ``rng_w``, the tag
        ``(_TAG_ACTIONS, wave_no)``: the numbers :meth:`_propose` draws in :meth:`_expand` otherwise).
        ``root_force`` (B, w) int64: the root slot each descent must take (sequential halving; -1: UCB)."""
        kernel = self._kernel(tree.mean.device)
        if kernel is not None:
            return self._descend_numba(kernel, tree, rng, it, w, tables, root_unreturned, in_flight, rng_w,
                                       wave_no, root_force)
        pick = _uniform_tags(rng, [(_TAG_CHILD, it + j) for j in range(w)], self.config.depth,
                             tree.mean.dtype)  # (B, w, D)
        return self._descend_torch(tree, pick, tables, root_unreturned, in_flight, root_force)

    def _descend_numba(self, kernel, tree: SearchTree, rng: RowRNG, it: int, w: int, tables,
                       root_unreturned: Tensor, in_flight: bool, rng_w: RowRNG, wave_no: int,
                       root_force: Tensor | None = None) -> Wave:
        cfg = self.config
        t = tree
        B, D = t.n_nodes.shape[0], cfg.depth
        if root_force is None:
            free = t.__dict__.setdefault("_root_free", {})
            root_force = free.get(w)
            if root_force is None:
                root_force = free[w] = torch.full((B, w), -1, dtype=torch.int64)
        out = t.wave_buffers(w, D)
        Ka, Ks = t.nsa.shape[1], t.child_tab.shape[1]
        tab = t.numpy_tables(tables)
        kw = rng_w.keys
        kernel.descend_wave(*t.numpy_views(), rng.keys.numpy(), _CHILD_H0, it, w, D, *tab, t.n1, Ka, Ks,
                            float(cfg.exploration), float(cfg.discount), in_flight, *out[1], root_unreturned.numpy(),
                            self._kernel_proposes(t), kw.numpy(), kw.shape[0] // B,
                            _tag_key((_TAG_ACTIONS, wave_no)), t.numpy_view("actions"), t.u_max_np(self.model.u_max),
                            root_force.numpy(), cfg.root_search == "sequential_halving",
                            cfg.q_normalization == "min_max")
        # (uniform proposals of a float64 tree: ``_kernel_proposes``; otherwise the kernel only allocates)
        return out[0]

    def _kernel_proposes(self, tree: SearchTree) -> bool:
        """True when the numba descent kernel draws the new children's candidate actions (uniform proposals:
        they do not depend on the child's belief; float64 trees and bounds, the kernel's arithmetic)."""
        return self._per_call("proposes", lambda: (
            self.config.action_proposal == "uniform" and tree.mean.dtype == torch.float64
            and self.model.u_max.dtype == torch.float64 and self._kernel(tree.mean.device) is not None))

    def _descend_torch(self, tree: SearchTree, pick: Tensor, tables, root_unreturned: Tensor,
                       in_flight: bool, root_force: Tensor | None = None) -> Wave:
        """The reference: the same descents as tensor operations over the B trees, one level at a time."""
        cfg = self.config
        t = tree
        B, w, D = pick.shape
        dev, dt = t.mean.device, t.mean.dtype
        i64 = torch.int64
        Ka, Ks = t.nsa.shape[1], t.child_tab.shape[1]
        widen_a, widen_s, log_n = tables
        c, gamma = cfg.exploration, cfg.discount
        base, trash_f = t.base, t.trash
        trash = t.n1 - 1
        slots = torch.arange(Ka, dtype=i64, device=dev)
        neg_inf = torch.tensor(-math.inf, dtype=dt, device=dev)
        rows = torch.arange(B, device=dev)
        recs = []
        for j in range(w):
            node = torch.zeros(B, dtype=i64, device=dev)
            active = torch.ones(B, dtype=torch.bool, device=dev)
            path_f = trash_f.unsqueeze(1).repeat(1, D)
            path_s = torch.zeros(B, D, dtype=i64, device=dev)
            path_r = torch.zeros(B, D, dtype=dt, device=dev)
            exp_level = torch.full((B,), -1, dtype=i64, device=dev)
            exp_f = trash_f.clone()
            exp_slot = torch.zeros(B, dtype=i64, device=dev)
            dead = torch.zeros(B, dtype=torch.bool, device=dev)
            for level in range(D):
                active = active & ~t.terminal[base + node]
                if not bool(active.any()):
                    break
                f = torch.where(active, base + node, trash_f)
                nb = t.visits[f]
                nbi = nb.long()
                na = t.nact[f]
                fixed = level == 0 and cfg.root_search == "sequential_halving"  # no widening at the root
                na = na + (active & (na < Ka) & (na <= widen_a[nbi]) & (not fixed))
                t.nact[f] = na
                qrow = t.qmean[f]
                nrow = t.nsa[f]
                usable = slots < na.unsqueeze(1)
                if in_flight:
                    ncr, ncdr = t.nchild[f], t.nchild_done[f]
                    blocked = (ncr > 0) & (ncdr == 0) & ~((ncr < Ks) & (ncr <= widen_s[nrow.long()]))
                    usable = usable & ~blocked
                    vhat = t.vsum[f] / t.vcnt[f].clamp_min(1.0)
                    qrow = torch.where((t.ndone[f] == 0) & (nrow > 0), vhat.unsqueeze(1), qrow)
                if cfg.q_normalization == "min_max":  # Q on [0, 1] over the node's actions with a value
                    has = usable & ((t.ndone[f] > 0) | (nrow > 0))
                    inf = torch.tensor(math.inf, dtype=dt, device=dev)
                    lo = torch.where(has, qrow, inf).amin(1, keepdim=True)
                    hi = torch.where(has, qrow, -inf).amax(1, keepdim=True)
                    qn = torch.where(hi > lo, (qrow - lo) / (hi - lo), torch.zeros((), dtype=dt, device=dev))
                    qrow = torch.where((t.ndone[f] == 0) & (nrow == 0), torch.ones((), dtype=dt, device=dev), qn)
                ltn = log_n[nbi].unsqueeze(1)
                plain = ((nrow == 0) & (ltn <= 0)) if c > 0 else torch.ones_like(nrow, dtype=torch.bool)
                ucb = torch.where(plain, qrow, qrow + c * torch.sqrt(ltn / nrow))
                ucb = torch.where(usable, ucb, neg_inf)
                a = torch.argmax(ucb, dim=1)
                if level == 0 and root_force is not None:  # a forced slot that is selectable, else UCB
                    fs = root_force[:, j]
                    okf = (fs >= 0) & usable.gather(1, fs.clamp_min(0).unsqueeze(1)).squeeze(1)
                    a = torch.where(okf, fs, a)
                if in_flight:
                    stuck = active & ~usable.any(1)
                    dead = dead | stuck
                    active = active & ~stuck
                    f = torch.where(active, f, trash_f)
                path_f[:, level] = torch.where(active, f, trash_f)
                path_s[:, level] = a
                n_a = nrow.gather(1, a.unsqueeze(1)).squeeze(1)
                nc = t.nchild[f, a]
                ncd = t.nchild_done[f, a]
                if level == 0:
                    fresh = active & (t.ndone[f, a] == 0)
                    root_unreturned[rows, a] += fresh.to(dt)
                widen = (nc == 0) | ((nc < Ks) & (nc <= widen_s[n_a.long()]))
                expand = active & widen
                t.visits[f] += active
                t.nsa[f, a] += active
                exp_level = torch.where(expand, level, exp_level)
                exp_f = torch.where(expand, f, exp_f)
                exp_slot = torch.where(expand, a, exp_slot)
                go = active & ~expand
                ncd1 = ncd.clamp_min(1)
                jj = torch.minimum((pick[:, j, level] * ncd1).long(), ncd1 - 1)
                child = t.child_tab[base + t.edge_id[f, a].clamp_min(0), jj]
                path_r[:, level] = torch.where(go, t.reward[base + child] + gamma * t.tval[base + child],
                                               torch.zeros((), dtype=dt, device=dev))
                node = torch.where(go, child, node)
                active = go
            if bool(dead.any()):  # void: take back the in-flight visits, back up nothing
                vf = torch.where(dead.unsqueeze(1), path_f, trash_f.unsqueeze(1)).reshape(-1)
                vs = path_s.reshape(-1)
                minus = -dead.unsqueeze(1).expand(B, D).reshape(-1).to(dt)  # -1 on the void paths only
                t.visits.index_put_((vf,), minus, accumulate=True)
                t.nsa.index_put_((vf, vs), minus, accumulate=True)
                path_f = torch.where(dead.unsqueeze(1), trash_f.unsqueeze(1), path_f)
                exp_level = torch.where(dead, -1, exp_level)
            # allocate the new children
            has_exp = exp_level >= 0
            new_id = torch.where(has_exp, t.n_nodes, trash)
            t.n_nodes += has_exp.long()
            new_f = base + new_id
            t.parent[new_f] = exp_f - base
            t.pslot[new_f] = exp_slot
            t.depth[new_f] = exp_level + 1
            eid = t.edge_id[exp_f, exp_slot]
            need = has_exp & (eid < 0)
            eid = torch.where(need, t.n_edges, eid)
            t.n_edges += need.long()
            t.edge_id[exp_f, exp_slot] = torch.where(has_exp, eid, t.edge_id[exp_f, exp_slot])
            col = t.nchild[exp_f, exp_slot].clamp(max=Ks - 1)
            erow = torch.where(has_exp, base + eid, trash_f)
            t.child_tab[erow, col] = torch.where(has_exp, new_id, t.child_tab[erow, col])
            t.nchild[exp_f, exp_slot] += has_exp.long()
            recs.append((path_f, path_s, path_r, exp_level, exp_f, exp_slot, new_f, dead))
        st = [torch.stack(x, dim=1) for x in zip(*recs)]
        return Wave(*st)

    def _expand(self, tree: SearchTree, wave: Wave, rng_w: RowRNG, wave_no: int, crn_keys: Tensor | None = None
                ) -> Tensor:
        """Beliefs, rewards, candidate actions and values of the wave's new children: one batched G over the
        expanding rows, validity by :func:`valid_moments` (diverged children terminal, pessimistic value),
        one batched roll-out. Returns the leaf returns (B, w): r + gamma * V at the expanded level (0 where
        no child was made). On CPU with numba the gathers of the expanding rows and the writes of the new
        children are two kernel calls (``expand_gather`` / ``expand_scatter``: the same values, bit for bit)."""
        cfg, t = self.config, tree
        B, w = wave.exp_level.shape
        gamma = cfg.discount
        # (float64 trees: the kernel's arithmetic, r + gamma V, is float64's; a float32 tree takes the torch path)
        kernel = self._kernel(t.mean.device) if t.mean.dtype == torch.float64 else None
        g = self._expand_gather_numba(kernel, t, wave, rng_w) if kernel is not None else self._expand_gather(
            t, wave, rng_w)
        if g is None:
            return torch.zeros(B, w, dtype=t.mean.dtype, device=t.mean.device)
        idx, ef, es, nf, rng, u, pm, pc, steps = g
        root = None
        if crn_keys is not None:  # common random numbers for the root's children (DPWConfig.root_crn)
            root = ef == t.base[idx // w]
            if not bool(root.any()):
                root = None
        if root is None:
            m1, c1, r1, ok, v = self._children(pm, pc, u, rng, (_TAG_EXPAND, wave_no), (_TAG_ROLLOUT, wave_no),
                                               wave_no, steps)
        else:
            m1, c1, r1, ok, v = self._children_crn(t, root, idx // w, ef, es, nf, pm, pc, u, rng, wave_no, steps,
                                                   crn_keys)
        if not self._kernel_proposes(t):  # else drawn by the descent kernel (the same numbers)
            t.actions[nf] = self._propose(m1, c1, rng, (_TAG_ACTIONS, wave_no), t.actions.shape[1])
        bad = ~ok
        pess = torch.zeros_like(r1)
        if not bool(ok.numpy().all() if ok.device.type == "cpu" else ok.all()):
            pess = torch.where(bad, self._pessimistic(pm, steps), pess)
            t.terminal[nf] = bad
            t.tval[nf] = pess
        if kernel is not None:
            leaf = t.__dict__["_expand_bufs"][w][-1]
            kernel.expand_scatter(idx.shape[0], idx.numpy(), ef.numpy(), es.numpy(), nf.numpy(), m1.numpy(),
                                  c1.numpy(), r1.numpy(), ok.numpy(), v.numpy(), pess.numpy(), float(gamma),
                                  *(t.numpy_view(k) for k in ("mean", "cov", "reward", "vsum", "vcnt", "nchild_done")),
                                  leaf.numpy())
            return leaf.view(B, w)
        t.mean[nf], t.cov[nf], t.reward[nf] = m1, c1, r1
        v = torch.where(ok, v, pess)
        t.vsum[nf] = v
        t.vcnt[nf] = 1.0
        t.nchild_done.index_put_((ef, es), torch.ones_like(ef), accumulate=True)
        leaf = torch.zeros(B * w, dtype=t.mean.dtype, device=t.mean.device)
        leaf[idx] = r1 + gamma * v
        return leaf.view(B, w)

    def _children(self, pm: Tensor, pc: Tensor, u: Tensor, rng: RowRNG, tag_g: tuple[int, ...],
                  tag_r: tuple[int, ...], wave_no: int, steps: Tensor):
        """G from parents (pm (R, S), pc (R, S, S)) under actions u (R, U) and the roll-out from each valid child
        (``steps`` (R,) long): (mean, cov, reward, valid, roll-out return (R,)); fused into one compiled call
        where it applies (:meth:`_expand_rollout_compiled`)."""
        fused = self._expand_rollout_compiled(pm, pc, u, rng, wave_no, steps, tag_g=tag_g, tag_r=tag_r)
        if fused is not None:
            return fused
        m1, c1, r1, ok = self._generate_checked(pm, pc, u, rng, tag_g)
        v = self._rollout(m1, c1, torch.where(ok, steps, torch.zeros_like(steps)), rng, tag_r[1])
        return m1, c1, r1, ok, v

    def _children_crn(self, t: SearchTree, root: Tensor, tree_of: Tensor, ef: Tensor, es: Tensor, nf: Tensor,
                      pm: Tensor, pc: Tensor, u: Tensor, rng: RowRNG, wave_no: int, steps: Tensor, crn_keys: Tensor):
        """:meth:`_children` with common random numbers at the root: the k-th child of every root action draws
        its G and its roll-out from one stream of its tree, keyed by k alone (not by the descent or the wave),
        so sibling root actions meet the same sampled state, parameters and noise and their returns are paired.
        The other rows keep their descents' streams."""
        ri = root.nonzero().squeeze(1)
        oi = (~root).nonzero().squeeze(1)
        tab = t.child_tab[tree_of[ri] * t.n1 + t.edge_id[ef[ri], es[ri]]]  # (r, Ks) the edges' children (tree ids)
        local = nf[ri] - t.base[tree_of[ri]]
        k = (tab == local.unsqueeze(1)).to(torch.int64).argmax(1)  # which child of its edge each new one is
        keys = _mix(crn_keys[tree_of[ri]] + (k + 1) * _GOLD_CRN)
        out = self._children(pm[ri], pc[ri], u[ri], RowRNG(keys), (_TAG_EXPAND, _CRN_WAVE), (_TAG_ROLLOUT, _CRN_WAVE),
                             _CRN_WAVE, steps[ri])
        if oi.numel() == 0:
            return out
        rest = self._children(pm[oi], pc[oi], u[oi], rng[oi], (_TAG_EXPAND, wave_no), (_TAG_ROLLOUT, wave_no),
                              wave_no, steps[oi])
        merged = []
        for a, b in zip(out, rest):
            x = torch.empty((root.shape[0],) + a.shape[1:], dtype=a.dtype, device=a.device)
            x[ri], x[oi] = a, b
            merged.append(x)
        return tuple(merged)

    def _expand_gather(self, t: SearchTree, wave: Wave, rng_w: RowRNG):
        """The expanding descents of a wave (torch, the reference of :meth:`_expand_gather_numba`): (flat index in
        (B * w,), edge node, edge slot, new node (R,), their RowRNG streams, actions (R, U), parent means (R, S),
        covariances (R, S, S), roll-out lengths (R,)), or None when no descent expands."""
        B, w = wave.exp_level.shape
        has = (wave.exp_level >= 0).reshape(-1)
        idx = has.nonzero().squeeze(1)
        if idx.numel() == 0:
            return None
        ef = wave.exp_f.reshape(-1)[idx]
        es = wave.exp_slot.reshape(-1)[idx]
        nf = wave.new_f.reshape(-1)[idx]
        el = wave.exp_level.reshape(-1)[idx]
        rng = RowRNG(rng_w.keys.view(B, -1)[:, :w].reshape(-1)[idx])
        left = self.config.depth - el - 1  # tree depth left below the child
        steps = left if self.config.rollout_depth is None else torch.full_like(left, self.config.rollout_depth)
        return idx, ef, es, nf, rng, t.actions[ef, es], t.mean[ef], t.cov[ef], steps

    def _expand_gather_numba(self, kernel, t: SearchTree, wave: Wave, rng_w: RowRNG):
        """:meth:`_expand_gather` as one numba call into buffers kept per wave width (views of their first R
        rows; the wave's expansion consumes them before the next wave)."""
        B, w = wave.exp_level.shape
        bufs = t.__dict__.setdefault("_expand_bufs", {})
        b = bufs.get(w)
        if b is None:
            S, U = t.mean.shape[1], t.actions.shape[2]
            i64, dt, n = torch.int64, t.mean.dtype, B * w
            b = bufs[w] = (torch.empty(n, dtype=i64), torch.empty(n, dtype=i64), torch.empty(n, dtype=i64),
                           torch.empty(n, dtype=i64), torch.empty(n, dtype=i64), torch.empty(n, U, dtype=dt),
                           torch.empty(n, S, dtype=dt), torch.empty(n, S, S, dtype=dt), torch.empty(n, dtype=i64),
                           torch.empty(n, dtype=dt))  # (the last: the leaf returns, written by expand_scatter)
        kw = rng_w.keys
        rd = self.config.rollout_depth
        R = kernel.expand_gather(wave.exp_level.numpy(), wave.exp_f.numpy(), wave.exp_slot.numpy(), wave.new_f.numpy(),
                                 kw.numpy(), kw.shape[0] // B, *(t.numpy_view(k) for k in ("actions", "mean", "cov")),
                                 self.config.depth, -1 if rd is None else int(rd), *(x.numpy() for x in b[:9]))
        if R == 0:
            return None
        idx, ef, es, nf, keys, u, pm, pc, steps = (x[:R] for x in b[:9])
        return idx, ef, es, nf, RowRNG(keys), u, pm, pc, steps

    def _expand_rollout_compiled(self, pm: Tensor, pc: Tensor, u: Tensor, rng: RowRNG, wave_no: int,
                                 steps: Tensor, *, tag_g: tuple[int, ...] | None = None,
                                 tag_r: tuple[int, ...] | None = None
                                 ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None:
        """G and the belief roll-out from its result in one compiled call (``TORCHBAMDP_COMPILE=1``, the
        position controller as roll-out policy, belief roll-outs): (mean (R, S), cov, reward (R,), valid (R,),
        roll-out return (R,) for ``steps`` where valid, 0 elsewhere), what :meth:`_generate_checked` and
        :meth:`_rollout` compute one after the other; rows that needed an eager fallback are redone eagerly.
        None when the fused call does not apply (the caller runs the two)."""
        if self.config.rollout_mode != "belief":
            return None
        comp = self._compiled_rollout()
        if comp is None or not comp.fused_expansion:
            return None
        tag_g = (_TAG_EXPAND, wave_no) if tag_g is None else tag_g
        tag_r = (_TAG_ROLLOUT, wave_no) if tag_r is None else tag_r
        out = self._compiled_call(comp, "expand_rollout", pm, pc, u, rng.keys, tag_g, steps, tag_r)
        if out is None:
            return None
        m1, c1, r1, ok, v, redo = out
        if bool(redo.any()):  # one host read per wave; the rows that needed a fallback, eagerly (G, roll-out)
            i = redo.nonzero().squeeze(1)
            m1, c1, r1, ok, v = m1.clone(), c1.clone(), r1.clone(), ok.clone(), v.clone()
            m1[i], c1[i], r1[i], ok[i] = self._generate_eager(pm[i], pc[i], u[i], rng[i], tag_g)
            si = torch.where(ok[i], steps[i], torch.zeros_like(steps[i]))
            hi = int(si.max())
            v[i] = self._rollout_eager(m1[i], c1[i], si, rng[i], tag_r[1], hi) if hi > 0 else torch.zeros_like(v[i])
        return m1, c1, r1, ok, v

    def _generate_checked(self, pm: Tensor, pc: Tensor, u: Tensor, rng: RowRNG, tag: tuple[int, ...]
                          ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """G on R rows with its validity: (mean (R, S), cov (R, S, S), reward (R,), valid (R,)), the parent's
        moments kept where the new belief is not valid. One compiled graph call with ``TORCHBAMDP_COMPILE=1``
        (the roll-out step's graph with the action given), redone eagerly when a row needed a fallback."""
        comp = self._compiled_rollout()
        if comp is not None and comp.belief_graph:
            out = self._compiled_call(comp, "expand", pm, pc, u, rng.keys, tag)
            if out is not None:
                m1, c1, r1, ok, redo = out
                if bool(redo.any()):  # the rows that needed a fallback, eagerly
                    i = redo.nonzero().squeeze(1)
                    m1, c1, r1, ok = m1.clone(), c1.clone(), r1.clone(), ok.clone()
                    m1[i], c1[i], r1[i], ok[i] = self._generate_eager(pm[i], pc[i], u[i], rng[i], tag)
                return m1, c1, r1, ok
        return self._generate_eager(pm, pc, u, rng, tag)

    def _generate_eager(self, pm: Tensor, pc: Tensor, u: Tensor, rng: RowRNG, tag: tuple[int, ...]
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The eager reference of :meth:`_generate_checked`."""
        m1, c1, r1 = self.mdp._generate(pm, pc, u, rng, tag)
        ok = valid_moments(m1, c1)
        m1 = torch.where(ok.unsqueeze(1), m1, pm)
        c1 = torch.where(ok.view(-1, 1, 1), c1, pc)
        return m1, c1, r1, ok

    def _backup(self, tree: SearchTree, wave: Wave, leaf_q: Tensor, in_flight: bool) -> None:
        """Discounted returns of every path, q_l = sum_{k >= l} gamma^(k-l) r'_k with the leaf return at the
        expanded level, scattered into Q and the node values; void descents back up nothing. On CPU with numba
        the gathers and scatters are two kernel calls around the same matrix product (the same sums, in the same
        order: the same bits as the torch reference :meth:`_backup_torch`)."""
        kernel = self._kernel(tree.mean.device)
        if kernel is None:
            return self._backup_torch(tree, wave, leaf_q, in_flight)
        t = tree
        B, w, D = wave.path_r.shape
        pr = t.__dict__.get("_backup_pr")
        if pr is None or pr.shape[0] < B * w or pr.shape[1] < D:
            pr = t.__dict__["_backup_pr"] = torch.empty(B * w, D, dtype=t.mean.dtype)
        pf, prn = wave.path_f.numpy(), pr.numpy()
        used = kernel.backup_levels(pf, wave.path_r.numpy(), wave.exp_level.numpy(), leaf_q.numpy(), t.n1, prn)
        if used <= 0:
            return
        q = pr[:B * w, :used].contiguous() @ self._backup_discounts(used, t.mean.dtype)  # (R, used)
        self._root_squares(t, wave, q[:, 0])
        kernel.backup_scatter(q.numpy(), pf, wave.path_s.numpy(), used,
                              *(t.numpy_view(k) for k in ("qsum", "ndone", "qmean", "vsum", "vcnt")), in_flight)

    def _root_squares(self, t: SearchTree, wave: Wave, q0: Tensor) -> None:
        """Add the squares of the root-level returns q0 (B * w,) of the wave's descents to ``t.rq2`` (the
        variance of the root's Q estimates, for ``root_action="prior_unless_better"``; skipped otherwise)."""
        if self.config.root_action != "prior_unless_better":
            return
        B, w = wave.exp_level.shape
        at_root = (wave.path_f[:, :, 0] == t.base.view(B, 1)).reshape(-1)  # void descents back up nothing
        Ka = t.rq2.shape[1]
        flat = (torch.arange(B, device=q0.device).view(B, 1) * Ka + wave.path_s[:, :, 0].clamp_min(0)).reshape(-1)
        t.rq2.view(-1).index_put_((flat[at_root],), q0[at_root].square(), accumulate=True)

    def _backup_discounts(self, used: int, dt, device=None) -> Tensor:
        """(used, used) [k, l] = gamma^(k-l) for k >= l, else 0 (cached per size, dtype and device)."""
        key = (used, dt, torch.device(device or "cpu"), float(self.config.discount))
        cache = self.__dict__.setdefault("_disc_tabs", {})
        d = cache.get(key)
        if d is None:
            lev = torch.arange(used, dtype=dt, device=device)
            g = self.config.discount
            d = cache[key] = torch.where(lev.unsqueeze(1) >= lev.unsqueeze(0), g ** (lev.unsqueeze(1) - lev.unsqueeze(0)),
                                         torch.zeros((), dtype=dt, device=device))
        return d

    def _backup_torch(self, tree: SearchTree, wave: Wave, leaf_q: Tensor, in_flight: bool) -> None:
        """The reference backup as tensor operations (any device)."""
        t = tree
        B, w, D = wave.path_r.shape
        used = int((wave.path_f != t.trash.view(B, 1, 1)).sum(2).max()) if B * w else 0  # deepest level used
        if used <= 0:
            return
        disc = self._backup_discounts(used, t.mean.dtype, leaf_q.device)  # [k, l] = gamma^(k-l), k >= l
        R = B * w
        pr = wave.path_r[:, :, :used].reshape(R, used).clone()
        el = wave.exp_level.reshape(R)
        hx = el >= 0
        rows = torch.arange(R, device=leaf_q.device)
        lvl = el.clamp_min(0)
        pr[rows, lvl] = torch.where(hx, leaf_q.reshape(R), pr[rows, lvl])
        q = pr @ disc  # (R, used)
        self._root_squares(t, wave, q[:, 0])
        pf = wave.path_f[:, :, :used].reshape(-1)
        ps = wave.path_s[:, :, :used].reshape(-1)
        qf = q.reshape(-1)
        t.qsum.index_put_((pf, ps), qf, accumulate=True)
        t.ndone.index_put_((pf, ps), torch.ones_like(qf), accumulate=True)
        t.qmean[pf, ps] = t.qsum[pf, ps] / t.ndone[pf, ps].clamp_min(1)
        if in_flight:
            t.vsum.index_put_((pf,), qf, accumulate=True)
            t.vcnt.index_put_((pf,), torch.ones_like(qf), accumulate=True)

    # ---------------------------------------------------------------------------------------------- plan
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
            ``root_unreturned`` (B, waves, Ka): descents of each wave to each root action that had no
            completed return when chosen, ``plan_time_s`` (float).
        """
        # The search is not differentiated: no graph through the tree even when the roll-out gains or the model
        # require grad (the EKF's Jacobians enable grad locally).
        self.__dict__["_plan_memo"] = {}  # what cannot change during the call, looked up once (_per_call)
        try:
            with torch.no_grad():
                return self._plan(belief, generator, row_ids, return_tree)
        finally:
            self.__dict__.pop("_plan_memo", None)

    def _plan(self, belief: Belief, generator, row_ids, return_tree: bool) -> PlanResult:
        t_start = time.perf_counter()
        cfg, m = self.config, self.model
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp.Belief, got {type(belief).__name__}")
        belief.validate(s_dim=m.s_dim)
        dev, dt = belief.device, belief.dtype
        B, S, U = belief.batch_size, m.s_dim, m.u_dim
        n_iter, D = cfg.n_iterations, cfg.depth
        W = min(cfg.simulations_in_flight, n_iter)
        in_flight = W > 1
        Ka, Ks = cfg.action_slots, cfg.child_slots
        rng = RowRNG.from_generator(generator, B, row_ids=row_ids, device=dev)
        wid = torch.arange(W, dtype=torch.int64, device=dev)
        rng_w = RowRNG(_mix(rng.keys.unsqueeze(1) + (wid + 1) * _GOLD).reshape(-1))  # (B*W,) streams
        tables = tuple(torch.tensor(x, dtype=dt, device=dev) for x in _count_tables(
            n_iter, float(cfg.k_action), float(cfg.alpha_action), float(cfg.k_state), float(cfg.alpha_state)))

        tree_key, tree = self._working_tree(B, n_iter, S, U, Ka, Ks, dt, dev, reuse=not return_tree)
        base = tree.base
        tree.mean[base] = belief.mean
        tree.cov[base] = belief.cov
        tree.actions[base], prior_action = self._root_candidates(belief, rng, Ka)
        if in_flight:  # the root's own value estimate v0, the prior of its in-flight-only edges
            tree.vsum[base] = self._rollout(belief.mean, belief.cov, torch.full((B,), D if cfg.rollout_depth is None
                                            else cfg.rollout_depth, dtype=torch.int64, device=dev), rng,
                                            -1 - _TAG_ROOT_VALUE)
            tree.vcnt[base] = 1.0

        halving = cfg.root_search == "sequential_halving"
        if halving:  # all m candidates unlocked at once; the schedule says which one each descent takes
            m = min(cfg.root_candidates, Ka, n_iter)
            tree.nact[base] = float(m)
            alive = torch.arange(m, dtype=torch.int64, device=dev).repeat(B, 1)  # (B, r) slots still in the race
            phases, ph, ph_left = _halving_schedule(n_iter, m), 0, None
        it = wave_no = 0
        void = torch.zeros(B, dtype=torch.int64, device=dev)
        unreturned = []
        while it < n_iter:
            if cfg.time_budget_s is not None and wave_no > 0 and time.perf_counter() - t_start > cfg.time_budget_s:
                break
            w = min(W, n_iter - it)
            if cfg.wave_growth is not None:  # waves that grow with the completed simulations (DPWConfig)
                w = min(w, max(1, int(cfg.wave_growth * it)))
            force = None
            if halving:
                if ph_left is None:  # a phase starts: k_p visits for each of the r_p candidates, round-robin
                    if ph == len(phases):
                        break
                    ph_left, ph_pos = phases[ph][0] * phases[ph][1], 0
                r = alive.shape[1]
                w = min(w, ph_left)
                force = alive[:, (ph_pos + torch.arange(w, device=dev)) % r]  # (B, w)
                ph_pos += w
                ph_left -= w
            root_un = torch.zeros(B, Ka, dtype=dt, device=dev)
            wave = self._descend(tree, rng, it, w, tables, root_un, in_flight, rng_w, wave_no, force)
            leaf_q = self._expand(tree, wave, rng_w, wave_no, rng.keys if cfg.root_crn else None)
            self._backup(tree, wave, leaf_q, in_flight)
            void += wave.void.sum(1)
            unreturned.append(root_un)
            it += w
            wave_no += 1
            if halving and ph_left == 0:  # the phase is complete: keep the better half by Q
                keep = phases[ph + 1][1] if ph + 1 < len(phases) else 1
                q = tree.qmean[base].gather(1, alive)
                order = torch.sort(-q, dim=1, stable=True).indices[:, :keep]
                alive = alive.gather(1, order)
                ph, ph_left = ph + 1, None
        survivor = None
        if halving:  # the best remaining candidate (one after the last phase; more if stopped early)
            q = tree.qmean[base].gather(1, alive)
            survivor = alive.gather(1, q.argmax(1, keepdim=True)).squeeze(1)
        out = self._result(tree, belief, it, void, torch.stack(unreturned, 1), t_start, return_tree, survivor)
        if prior_action is not None:
            out.info["prior_action"] = prior_action
        if not return_tree:  # the result holds no view of the tree: keep it for the next call
            self.__dict__["_tree_cache"] = (tree_key, tree)
        return out

    def _working_tree(self, B: int, n_iter: int, S: int, U: int, Ka: int, Ks: int, dt, dev, *, reuse: bool
                      ) -> tuple[tuple, SearchTree]:
        """(shape key, the working tree of this call): with ``reuse``, the tree kept from the previous call when
        the shapes match (taken out of the cache while in use, reset in place), else a fresh one. ``_plan``
        keeps it for the next call unless the caller got views of it (``return_tree``); :meth:`release` drops
        it."""
        key = (B, n_iter, S, U, Ka, Ks, dt, torch.device(dev))
        hit = self.__dict__.get("_tree_cache")
        if reuse and hit is not None and hit[0] == key:
            del self.__dict__["_tree_cache"]  # a re-entrant call meanwhile gets its own
            return key, hit[1].reset()
        return key, SearchTree.empty(B, n_iter, S, U, Ka, Ks, dtype=dt, device=dev)

    def release(self) -> None:
        """Drop the working tree kept between :meth:`plan` calls (B * (n + 2) nodes; ~170 MB at B = 30,
        n = 2000 in 1D), e.g. before planning with other shapes for a long time."""
        self.__dict__.pop("_tree_cache", None)

    def _prior_unless_better(self, q: Tensor, n: Tensor, q2: Tensor, visited: Tensor, raced: int | None = None
                             ) -> tuple[Tensor, Tensor]:
        """The root slot of ``root_action="prior_unless_better"`` (B,) and the standard error of each root
        action's difference to the prior (slot 0), (B, Ka): Q (B, Ka) means of n (B, Ka) completed returns whose
        squares sum to q2 (B, Ka); candidates need n >= 2 (a sample variance); an edge with fewer returns
        (the prior after one bad draw, say) takes the variance pooled over the root's edges. ``raced``: the
        survivor of sequential halving was chosen among that many candidates, so the Bonferroni count is theirs."""
        dof = (n - 1.0).clamp_min(0.0)
        ss = (q2 - n * q.square()).clamp_min(0.0) * (n >= 2.0)  # sum of squared deviations
        var = ss / dof.clamp_min(1.0)  # unbiased sample variance where n >= 2
        pooled = ss.sum(1, keepdim=True) / dof.sum(1, keepdim=True).clamp_min(1.0)  # (B, 1) over the root's edges
        var = torch.where(n >= 2.0, var, pooled)  # an edge with one return (the prior, say) takes the pooled one
        vm = var / n.clamp_min(1.0)
        se = (vm + vm[:, :1]).sqrt()
        tested = visited & (n >= 2.0)
        tested[:, 0] = False
        k = tested.sum(1, keepdim=True).clamp_min(1).to(q.dtype)  # Bonferroni over the candidates tested
        if raced is not None:
            k = torch.full_like(k, float(max(raced, 1)))
        z = torch.special.ndtri(1.0 - self.config.root_alpha / k)
        lcb = q - z * se
        ok = tested & (lcb > q[:, :1])
        neg = torch.tensor(-math.inf, dtype=q.dtype, device=q.device)
        pick = torch.argmax(torch.where(ok, lcb, neg), dim=1)
        return torch.where(ok.any(1), pick, torch.zeros_like(pick)), se

    def _result(self, tree: SearchTree, belief: Belief, it: int, void: Tensor, unreturned: Tensor, t_start: float,
                return_tree: bool, survivor: Tensor | None = None) -> PlanResult:
        cfg, t = self.config, tree
        B, U = belief.batch_size, self.model.u_dim
        dt, dev = belief.dtype, belief.device
        N1, Ka = t.n1, t.nsa.shape[1]
        r_f = t.base
        slots = torch.arange(Ka, device=dev)
        rq = t.qmean[r_f]
        rn = t.ndone[r_f].long()
        unlocked = slots < t.nact[r_f].unsqueeze(1)
        visited = unlocked & (rn > 0)
        if survivor is not None:  # sequential halving: its survivor (against the prior, under the keep rule)
            best = survivor
            if cfg.root_action == "prior_unless_better":
                only = slots.unsqueeze(0) == survivor.unsqueeze(1)
                best, se = self._prior_unless_better(rq, t.ndone[r_f], t.rq2, visited & (only | (slots == 0)),
                                                     raced=int(t.nact[r_f][0]) - 1)
        elif cfg.root_action == "prior_unless_better":
            best, se = self._prior_unless_better(rq, t.ndone[r_f], t.rq2, visited)
        else:
            score = rq if cfg.root_action == "max_q" else rn.to(dt)
            best = torch.argmax(torch.where(visited, score, torch.tensor(-math.inf, dtype=dt, device=dev)), dim=1)
        act = t.actions[r_f].gather(1, best.view(B, 1, 1).expand(B, 1, U)).squeeze(1)
        value = rq.gather(1, best.unsqueeze(1)).squeeze(1)
        node_ok = torch.arange(N1, device=dev).unsqueeze(0) < t.n_nodes.unsqueeze(1)
        max_depth = torch.where(node_ok, t.depth.view(B, N1), torch.zeros((), dtype=torch.int64, device=dev)).amax(1)
        info = {
            "root_actions": t.actions[r_f],
            "root_q": torch.where(unlocked, rq, torch.full_like(rq, math.nan)),
            "root_n": torch.where(unlocked, rn, torch.zeros_like(rn)),
            "tree_size": t.n_nodes.clone(),
            "max_depth": max_depth,
            "iterations": it,
            "void_simulations": void,
            "root_unreturned": unreturned,
            "plan_time_s": time.perf_counter() - t_start,
        }
        if cfg.root_action == "prior_unless_better":
            info["root_se"] = torch.where(unlocked, se, torch.full_like(se, math.nan))
        if return_tree:
            keep = slice(0, N1 - 1)

            def v2(x, *tail):
                return x.view(B, N1, *tail)[:, keep]

            info["tree"] = Tree(
                mean=v2(t.mean, belief.dim), cov=v2(t.cov, belief.dim, belief.dim), visits=v2(t.visits).long(),
                depth=v2(t.depth), parent=v2(t.parent), parent_slot=v2(t.pslot), reward=v2(t.reward),
                n_actions=v2(t.nact).long(), actions=v2(t.actions, Ka, U), q=v2(t.qmean, Ka),
                edge_visits=v2(t.ndone, Ka).long(), n_children=v2(t.nchild, Ka), size=t.n_nodes.clone(),
                terminal=v2(t.terminal), terminal_value=v2(t.tval))
        return PlanResult(act, value, info)
