"""``DPWConfig``: every hyperparameter of the MCTS-DPW planner, with the paper's presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

__all__ = ["DPWConfig", "ROOT_ACTION_RULES", "ROOT_PRIORS", "ROOT_SEARCHES", "Q_NORMALIZATIONS", "ACTION_PROPOSALS", "ROLLOUT_MODES", "DESCENT_KERNELS"]

ROOT_ACTION_RULES = ("max_q", "most_visited", "prior_unless_better")
ROOT_PRIORS = ("none", "policy", "mpc")
ROOT_SEARCHES = ("ucb", "sequential_halving")
Q_NORMALIZATIONS = ("none", "min_max")
ACTION_PROPOSALS = ("uniform", "policy_first", "policy_gaussian")
ROLLOUT_MODES = ("belief", "state")
DESCENT_KERNELS = ("auto", "numba", "torch")


@dataclass(frozen=True)
class DPWConfig:
    """Settings of :class:`~torchbamdp.planners.MCTSDPW` (MCTS.jl's ``DPWSolver`` semantics).

    Attributes:
        n_iterations: simulations per tree and planning call (n). Default 2000 (Table I, 1D).
        depth: maximum tree depth (d of MCTS.jl; at depth 0 a simulation returns 0). Default 20.
        exploration: UCB constant c in Q + c sqrt(log N(b) / N(b, a)). Default 300 (1D).
        q_normalization: ``"none"`` (default, the paper: c is in reward units, so the 1D and planar presets and
            the L1 and L2 rewards each need their own c) or ``"min_max"``: the UCB uses Q normalised to [0, 1]
            by the smallest and largest Q among the node's selectable actions with a value (mctx's
            ``qtransform_by_min_max`` with the siblings' range; 0 when they are all equal; an action without a
            value counts as 1, the top of the range, as Q = 0 is for the paper's negative rewards), so c is
            unitless (~1, UCT's sqrt(2) for returns in [0, 1]) and one value serves every reward scale.
        k_action, alpha_action: action widening: a new action is drawn at a belief node when
            #actions <= k_action * N(b)^alpha_action. Default 8, 0.2.
        k_state, alpha_state: state widening: a new child belief is generated for (b, a) when it has none
            or #children <= k_state * N(b, a)^alpha_state; otherwise an existing child is revisited,
            drawn uniformly among the generated transitions. Default 8, 0.2.
        discount: gamma of the discounted returns. Default 0.99 (the paper's code).
        time_budget_s: stop adding simulations once this much wall time is spent (checked between waves;
            at least one wave runs). ``None`` (default): no budget. With a budget the number of simulations
            depends on the machine and on B, so this is the one exception to "a row's result depends only on
            its belief, seed and row id".
        root_action: ``"max_q"`` (MCTS.jl: the root action of largest Q among those visited),
            ``"most_visited"`` (largest N(b0, a); ties to the first unlocked) or ``"prior_unless_better"``:
            the prior's action (root slot 0: the ``root_prior``'s action, or the roll-out policy's under
            ``"policy_first"`` / ``"policy_gaussian"`` proposals) unless another root action with at least two
            completed returns beats it with confidence, Q(a) - z se > Q(prior), se = sqrt(var(a) / N(a) +
            var(prior) / N(prior)) from the returns' sample variances (Welch's standard error; an edge with one
            return takes the variance pooled over the root's edges) and z = Phi^-1(1 - root_alpha / k) for the k
            candidates tested (Bonferroni: the chance that any of them passes by noise alone is at most
            root_alpha); among those, the one of largest lower bound Q(a) - z se. A search that finds nothing
            significant acts like its prior, so noisy Q estimates cannot make a good prior worse by the arg-max
            over ~36 candidates (the winner's curse of ``"max_q"``).
        root_alpha: the family-wise level of ``"prior_unless_better"`` (default 0.05), in (0, 1].
        root_search: ``"ucb"`` (default: the root chooses like every node, by UCB with action widening) or
            ``"sequential_halving"``: the root's first ``root_candidates`` actions (the proposal rule's draws,
            slot 0 the prior's) are all unlocked at once and raced by sequential halving (Karnin, Koren, Somekh,
            ICML 2013, the root search of Danihelka, Guez, Schrittwieser, Silver, ICLR 2022, "Policy improvement
            by planning with Gumbel"; with candidates sampled from the prior their Gumbel scores are all equal,
            so the race is decided by Q): ceil(log2 m) phases, each giving every remaining candidate the same
            number of simulations (the budget split evenly over the phases), then keeping the better half by
            Q. The survivor is the action (with ``"prior_unless_better"``: the survivor only when it beats the
            prior with confidence, Bonferroni over the m - 1 candidates it was chosen from). Below the root the search is DPW as usual.
        root_candidates: m of ``"sequential_halving"`` (default 16, at most ``action_slots``).
        root_crn: False (default). True: common random numbers at the root: the k-th child of every root
            action is generated (G: the sampled state and parameters, process and measurement noise) and rolled
            out on the same draws of its tree, whatever the descent or wave that creates it, so the root
            actions' Q estimates are compared on paired futures (their difference has the variance of the
            actions' effect, not of the noise). Deeper levels keep their descents' streams.
        root_prior: the root's first candidate action: ``"none"`` (default: what ``action_proposal`` draws),
            ``"policy"`` (the roll-out policy's action at the root belief, whatever the proposal rule) or
            ``"mpc"`` (the certainty-equivalent MPC's action: one solve per tree and call, by the planner's
            ``root_prior`` object or an :class:`~torchbamdp.planners.MPC` with ``fallback_gain`` =
            ``rollout_kp``), so the search can only move away from it when its statistics say so.
        rollout_kp, rollout_kd: gains of the roll-out position controller
            u = clip(-K_p p_hat - K_d v_hat) per actuated axis (Table I: K_p = 4 in 1D, 8 planar; K_d = 0).
        rollout_depth: roll-out length. ``None`` (default, the paper and MCTS.jl in 2017): the remaining tree
            depth, depth - depth(child). An integer k: exactly k steps from every new child whatever its depth
            (MCTS.jl's ``RolloutEstimator(max_depth=k)``); 0 values every new child by its reward alone.
        rollout_mode: ``"belief"`` (default, the paper): the roll-out policy acts on the belief mean and G
            (sample, EKF predict and update) advances the belief; the reward is at the belief mean.
            ``"state"``: draw one augmented state (physical state and parameters) from the new child's
            belief and roll the model's dynamics with process noise forward, the policy and the reward on
            that sampled state: no filter in the roll-out (much cheaper), but a different value estimate
            (it ignores what the roll-out would learn).
        action_proposal: how a node's candidate actions are drawn (MCTS.jl's ``next_action`` hook, as data).
            ``"uniform"`` (default, the paper): uniform in the box [-u_max, u_max]^U. ``"policy_first"``:
            the roll-out policy's action at the node's belief mean is the first candidate, the others
            uniform. ``"policy_gaussian"``: the policy's action first, the others drawn from
            N(policy action, (proposal_std * u_max)^2) per axis, clipped to the box.
        proposal_std: std of ``"policy_gaussian"`` proposals as a fraction of u_max per axis. Default 0.1.
        simulations_in_flight: W, simulations per tree whose expansions and roll-outs are batched together.
            1 (default) is MCTS.jl's exact one-at-a-time semantics. With W > 1 the W descents of a wave run
            one after another on the current statistics, the earlier ones still "in flight" (their returns
            unknown) while the later ones descend. The in-flight rule:

            * counts (WU-UCT, Liu et al., ICLR 2020, "Watch the Unobserved: a simple approach to
              parallelizing Monte Carlo tree search"): an in-flight simulation counts as a visit in N(b)
              and N(b, a) at once, so widening and the exploration term see it; Q averages completed
              returns only;
            * an edge with in-flight visits but no completed return takes its parent's current value
              estimate as Q ("initialise to the parent's value", the first-play rule of mctx /
              AlphaZero-style searches, e.g. mctx's ``qtransform_by_parent_and_siblings``): the node value
              V(b) = (v0(b) + sum of completed returns through b) / (1 + their number), v0 the roll-out
              value of b computed when b was created (for the root, one extra roll-out when W > 1). Such an
              edge therefore looks average, never better than its siblings' mean merely for being unknown
              (with all-negative rewards Q = 0 would be the most optimistic value there is);
            * state widening counts in-flight children: a new child for (b, a) only when it has none or
              #children (in flight included) <= k_state * N(b, a)^alpha_state with N(b, a) counting
              in-flight visits, exactly the test one-at-a-time DPW applies after the same number of
              visits, so no edge ever has more children than sequential DPW allows
              (k_state (N - 1)^alpha_state + 1 for N visits). An edge that may not widen and whose children
              are all in flight is not selectable during that wave; a descent that finds no selectable
              action at a node is void (its in-flight visits are taken back, nothing is backed up;
              ``info["void_simulations"]``).

            All of this is inert at W = 1 (no edge is ever in flight when the next descent starts).
        wave_growth: ``None`` (default): every wave holds W descents (the last one what is left). A number
            g > 0: the wave after k completed simulations holds max(1, floor(g k)) descents, at most W, so
            the waves grow with the tree (1, 1, ..., then by a factor of about 1 + g per wave up to W) and a
            descent never misses more than a share g of the returns one-at-a-time DPW would have seen
            (after the first 1 / g simulations, which run one at a time, exactly as W = 1). Fixed waves of W
            miss up to W - 1 returns whatever the tree's size: most of them in the first waves, where each
            return moves the statistics most. The schedule depends only on k, never on the rows, so rows
            stay independent of B. Costs more waves: about 1/g (1 + ln(g W)) + (n - W/g) / W instead of n / W.
            Measured (1D, n = 2000, W = 100, g in {0.1, 0.2, 0.5}, 10 paired trials x 100 steps): no better than
            fixed waves of 100 against exact W = 1 (docs/results.md): the late waves' size is what costs reward,
            so the default batched mode caps W instead (``planners.factory.default_in_flight``).
        learn_in_search: True (default): the search's belief MDP G updates the parameters like the closed
            loop's filter. False: the information ablation, a search whose model of the future never learns
            the parameters (``BeliefMDP(learn_params=False)``: the update leaves the parameters' mean and
            covariance as predicted); eager only. Planning-to-learn minus this ablation, on paired trials, is
            the value of planning to learn.
        reward_at: ``"mean"`` (default, the paper: R(b, a) = R(mean(b), a)) or ``"sample"``: G rewards the
            state it draws from the belief, a one-sample estimate of E_b[R(s, a)] that charges the belief's
            spread, so the search can value what it will learn about the state too
            (``BeliefMDP(reward_at=)``); eager only. A diverged child is still valued with r_worst at the
            parent's belief mean (below). ``torchbamdp.tuning`` tunes roll-out gains on the learning,
            mean-reward G whatever these two fields say.
        descent: the kernel that runs a wave's descents: ``"numba"`` (one compiled CPU loop over all B
            trees and W descents), ``"torch"`` (tensor operations over B per level: any device, the
            reference), ``"auto"`` (default): numba for CPU tensors when numba imports, else torch. Both give
            bit-identical trees.

    Diverged beliefs: a child belief (or a roll-out step) that fails :func:`torchbamdp.belief.valid_moments`
    (non-finite, asymmetric or not PSD) is terminal, and the rest of its horizon is valued pessimistically:
    r_worst * (1 + gamma + ... + gamma^(k - 1)) for the k steps left, r_worst the smallest reward over the
    corners of the action box at the parent's (last valid) belief mean, the worst one-step reward reachable
    under u_max there. It is never 0, which with all-negative rewards would make breaking the filter the best
    thing the planner could do.

    The action generator draws all Ka candidate actions of a node when the node is created and unlocks them
    in order (same distribution, static shapes).
    """

    n_iterations: int = 2000
    depth: int = 20
    exploration: float = 300.0
    q_normalization: str = "none"
    k_action: float = 8.0
    alpha_action: float = 0.2
    k_state: float = 8.0
    alpha_state: float = 0.2
    discount: float = 0.99
    time_budget_s: float | None = None
    root_action: str = "max_q"
    root_alpha: float = 0.05
    root_prior: str = "none"
    root_crn: bool = False
    root_search: str = "ucb"
    root_candidates: int = 16
    rollout_kp: float | tuple[float, ...] = 4.0
    rollout_kd: float | tuple[float, ...] = 0.0
    rollout_depth: int | None = None
    rollout_mode: str = "belief"
    action_proposal: str = "uniform"
    proposal_std: float = 0.1
    simulations_in_flight: int = 1
    wave_growth: float | None = None
    learn_in_search: bool = True
    reward_at: str = "mean"
    descent: str = "auto"

    def __post_init__(self) -> None:
        def bad(field: str, expected: str) -> None:
            raise ValueError(f"DPWConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

        for f in ("n_iterations", "depth", "simulations_in_flight"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(f, "an integer >= 1")
        for f in ("exploration", "k_action", "k_state"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                bad(f, "a finite number >= 0")
        for f in ("alpha_action", "alpha_state"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not 0 <= v <= 1:
                bad(f, "a number in [0, 1]")
        if not isinstance(self.discount, (int, float)) or not 0 <= self.discount <= 1:
            bad("discount", "a number in [0, 1]")
        if self.time_budget_s is not None and not (self.time_budget_s > 0):
            bad("time_budget_s", "None or a positive number of seconds")
        if self.root_action not in ROOT_ACTION_RULES:
            bad("root_action", f"one of {ROOT_ACTION_RULES}")
        if isinstance(self.root_alpha, bool) or not isinstance(self.root_alpha, (int, float)) \
                or not 0 < self.root_alpha <= 1:
            bad("root_alpha", "a number in (0, 1] (the family-wise error level)")
        if self.q_normalization not in Q_NORMALIZATIONS:
            bad("q_normalization", f"one of {Q_NORMALIZATIONS}")
        if self.root_search not in ROOT_SEARCHES:
            bad("root_search", f"one of {ROOT_SEARCHES}")
        if isinstance(self.root_candidates, bool) or not isinstance(self.root_candidates, int) \
                or self.root_candidates < 2:
            bad("root_candidates", "an integer >= 2")
        if not isinstance(self.root_crn, bool):
            bad("root_crn", "True or False")
        if self.root_prior not in ROOT_PRIORS:
            bad("root_prior", f"one of {ROOT_PRIORS}")
        if self.root_action == "prior_unless_better" and self.root_prior == "none" \
                and self.action_proposal == "uniform":
            bad("root_action", "a prior for 'prior_unless_better' (root_prior 'policy' or 'mpc', or action_proposal "
                "'policy_first' / 'policy_gaussian'); with uniform proposals and no root_prior it has none")
        if self.rollout_mode not in ROLLOUT_MODES:
            bad("rollout_mode", f"one of {ROLLOUT_MODES}")
        if self.action_proposal not in ACTION_PROPOSALS:
            bad("action_proposal", f"one of {ACTION_PROPOSALS}")
        if not isinstance(self.proposal_std, (int, float)) or not math.isfinite(self.proposal_std) \
                or self.proposal_std <= 0:
            bad("proposal_std", "a finite number > 0 (a fraction of u_max)")
        if self.wave_growth is not None and (isinstance(self.wave_growth, bool) or not isinstance(
                self.wave_growth, (int, float)) or not math.isfinite(self.wave_growth) or self.wave_growth <= 0):
            bad("wave_growth", "None or a finite number > 0")
        if not isinstance(self.learn_in_search, bool):
            bad("learn_in_search", "True or False")
        if self.reward_at not in ("mean", "sample"):
            bad("reward_at", "'mean' or 'sample'")
        if self.descent not in DESCENT_KERNELS:
            bad("descent", f"one of {DESCENT_KERNELS}")
        if self.rollout_depth is not None and (not isinstance(self.rollout_depth, int) or self.rollout_depth < 0):
            bad("rollout_depth", "None or an integer >= 0")

    @property
    def action_slots(self) -> int:
        """Ka = ceil(k_action * n^alpha_action) + 1: the most actions a node can get."""
        return math.ceil(self.k_action * self.n_iterations ** self.alpha_action) + 1

    @property
    def child_slots(self) -> int:
        """Ks = ceil(k_state * n^alpha_state) + 1: the most children an action edge can get."""
        return math.ceil(self.k_state * self.n_iterations ** self.alpha_state) + 1

    def replace(self, **changes) -> "DPWConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def paper_1d(cls, **changes) -> "DPWConfig":
        """Table I, 1D: c = 300, k = 8, alpha = 0.2 (actions and states), depth 20, n = 2000, gain 4."""
        return replace(cls(n_iterations=2000, depth=20, exploration=300.0, rollout_kp=4.0), **changes)

    @classmethod
    def paper_planar(cls, n_iterations: int = 100, **changes) -> "DPWConfig":
        """Table I, planar: c = 100, k = 8, alpha = 0.2, depth 20, n in {10, 100}, gain 8."""
        return replace(cls(n_iterations=n_iterations, depth=20, exploration=100.0, rollout_kp=8.0), **changes)
