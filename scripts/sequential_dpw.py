"""A plain, sequential numpy MCTS-DPW on the EKF belief MDP: the baseline of the batched-planner benchmark.

    python scripts/sequential_dpw.py              # time plan() on the 1D and planar presets
    python scripts/sequential_dpw.py --selftest   # numpy EKF vs torchbamdp's EKF, Jacobians vs finite differences

This is what a user would otherwise write in numpy: one tree, one belief at a time, Python recursion,
per-node lists, hand-written analytic Jacobians F = df/ds and H = dh/ds (numpy has no autograd). It follows
MCTS.jl's DPW (src/dpw.jl, see shared/notes/batched-dpw.md):

* action widening: a new action, uniform in [-u_max, u_max]^U, when #actions(b) <= k_a * N(b)^alpha_a;
* UCB Q + c sqrt(log N(b) / N(b,a)), with UCB = Q when (log N(b) <= 0 and N(b,a) == 0) or c == 0,
  +inf for an unvisited action otherwise, ties to the first maximum, Q starting at 0;
* state widening: a new child from G when the edge has none or #children <= k_s * N(b,a)^alpha_s, valued by
  r + gamma * rollout(child, d - 1); otherwise a uniformly drawn existing child, r + gamma * simulate(child, d - 1);
* backup N(b,a) += 1, N(b) += 1, Q += (q - Q) / N(b,a); depth 0 returns 0; root action argmax Q; fresh tree
  per call. The rollout runs to the remaining depth with u = clip(-gain * p_hat) on the actuated positions.
* a belief whose EKF update diverged (singular S or non-finite values; it happens in the planar model) is
  terminal, as MCTS.jl's isterminal: simulate returns 0 there and a rollout stops.

The models, EKF and generative model are the same equations as torchbamdp.models.DoubleIntegrator1D
(b_form "paper"), torchbamdp.models.PlanarManipulation (torque_form "physical"), torchbamdp.filters.EKF
(bound_mode "clamp") and torchbamdp.BeliefMDP. Only the self-test imports torch.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

DT = 0.1


# ------------------------------------------------------------------------------------------------------
# Models: f(s, u) -> (s', F) and h(s, u) -> (o, H), with analytic Jacobians
# ------------------------------------------------------------------------------------------------------

def di_dynamics(s, u, dt=DT):
    """1D double integrator, s = (v, p, m): v' = v + dt/m f, p' = p + dt v + (dt/m)^2 f, m' = m."""
    v, p, m = float(s[0]), float(s[1]), float(s[2])
    f = float(u[0])
    a = dt / m
    s_next = np.array([v + a * f, p + dt * v + a * a * f, m])
    F = np.array([
        [1.0, 0.0, -dt * f / (m * m)],
        [dt, 1.0, -2.0 * dt * dt * f / (m * m * m)],
        [0.0, 0.0, 1.0],
    ])
    return s_next, F


_DI_H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def di_observe(s, u):
    """Observation (v, p); H is constant."""
    return s[:2].copy(), _DI_H


def _planar_terms(s, u):
    """The shared terms of planar.py `_terms` (torque_form "physical") and their partial derivatives."""
    th, vx, vy = float(s[2]), float(s[3]), float(s[4])
    m, mu, J, rx, ry = float(s[6]), float(s[7]), float(s[8]), float(s[9]), float(s[10])
    fx, fy, T = float(u[0]), float(u[1]), float(u[2])
    c, sn = math.cos(th), math.sin(th)
    rwx = c * rx - sn * ry                   # lever arm in the world frame, R(theta) r
    rwy = sn * rx + c * ry
    lever = rwx * fy - rwy * fx              # r_w x F
    alpha = (T + lever) / J
    ax = (fx - mu * vx) / m                  # friction inside the acceleration
    ay = (fy - mu * vy) / m
    # d rwx / d(th, rx, ry) = (-rwy, c, -sn);  d rwy / d(th, rx, ry) = (rwx, sn, c)
    d = {
        "al_th": (-rwy * fy - rwx * fx) / J,
        "al_J": -alpha / J,
        "al_rx": (c * fy - sn * fx) / J,
        "al_ry": (-sn * fy - c * fx) / J,
    }
    return (c, sn, rwx, rwy, ax, ay, alpha, m, mu, J, vx, vy), d


def planar_dynamics(s, u, dt=DT):
    """Planar box, s = (p_x, p_y, theta, v_x, v_y, omega, m, mu_v, J, r_x, r_y); explicit Euler."""
    (c, sn, rwx, rwy, ax, ay, alpha, m, mu, J, vx, vy), d = _planar_terms(s, u)
    s_next = s.copy()
    s_next[0:3] = s[0:3] + dt * s[3:6]
    s_next[3] = vx + dt * ax
    s_next[4] = vy + dt * ay
    s_next[5] = s[5] + dt * alpha
    F = np.eye(11)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    F[3, 3] = 1.0 - dt * mu / m
    F[3, 6] = -dt * ax / m
    F[3, 7] = -dt * vx / m
    F[4, 4] = 1.0 - dt * mu / m
    F[4, 6] = -dt * ay / m
    F[4, 7] = -dt * vy / m
    F[5, 2] = dt * d["al_th"]
    F[5, 8] = dt * d["al_J"]
    F[5, 9] = dt * d["al_rx"]
    F[5, 10] = dt * d["al_ry"]
    return s_next, F


def planar_observe(s, u):
    """The 9 grip-point values (p, theta, v, omega, a, alpha) of planar.py `observe`."""
    (c, sn, rwx, rwy, ax, ay, alpha, m, mu, J, vx, vy), d = _planar_terms(s, u)
    px, py, th, om = float(s[0]), float(s[1]), float(s[2]), float(s[5])
    om2 = om * om
    o = np.array([
        px + rwx, py + rwy, th,
        vx - om * rwy, vy + om * rwx, om,
        ax - alpha * rwy - om2 * rwx, ay + alpha * rwx - om2 * rwy, alpha,
    ])
    H = np.zeros((9, 11))
    # positions of the grip point
    H[0, 0], H[0, 2], H[0, 9], H[0, 10] = 1.0, -rwy, c, -sn
    H[1, 1], H[1, 2], H[1, 9], H[1, 10] = 1.0, rwx, sn, c
    H[2, 2] = 1.0
    # velocities of the grip point
    H[3, 3], H[3, 5], H[3, 2], H[3, 9], H[3, 10] = 1.0, -rwy, -om * rwx, -om * sn, -om * c
    H[4, 4], H[4, 5], H[4, 2], H[4, 9], H[4, 10] = 1.0, rwx, -om * rwy, om * c, -om * sn
    H[5, 5] = 1.0
    # accelerations of the grip point
    H[6, 3], H[6, 6], H[6, 7] = -mu / m, -ax / m, -vx / m
    H[6, 2] = -d["al_th"] * rwy - alpha * rwx + om2 * rwy
    H[6, 5] = -2.0 * om * rwx
    H[6, 8] = -d["al_J"] * rwy
    H[6, 9] = -d["al_rx"] * rwy - alpha * sn - om2 * c
    H[6, 10] = -d["al_ry"] * rwy - alpha * c + om2 * sn
    H[7, 4], H[7, 6], H[7, 7] = -mu / m, -ay / m, -vy / m
    H[7, 2] = d["al_th"] * rwx - alpha * rwy - om2 * rwx
    H[7, 5] = -2.0 * om * rwy
    H[7, 8] = d["al_J"] * rwx
    H[7, 9] = d["al_rx"] * rwx + alpha * c - om2 * sn
    H[7, 10] = d["al_ry"] * rwx - alpha * sn - om2 * c
    # angular acceleration
    H[8, 2], H[8, 8], H[8, 9], H[8, 10] = d["al_th"], d["al_J"], d["al_rx"], d["al_ry"]
    return o, H


class NumpyModel:
    """Everything the planner needs about one system, as plain numpy data."""

    def __init__(self, name, dynamics, observe, x_dim, p_dim, z_dim, u_max, lower_params, state_w, action_w,
                 position_index, sigma=0.1, drift_var=1e-6, meas_var=1e-9):
        self.name = name
        self.dynamics = dynamics
        self.observe = observe
        self.x_dim, self.s_dim, self.z_dim = x_dim, x_dim + p_dim, z_dim
        self.u_max = np.asarray(u_max, dtype=float)
        self.u_dim = self.u_max.shape[0]
        self.lower = np.concatenate([np.full(x_dim, -np.inf), np.asarray(lower_params, dtype=float)])
        self.bounded = [i for i in range(self.s_dim) if np.isfinite(self.lower[i])]
        self.state_w = np.asarray(state_w, dtype=float)
        self.action_w = np.asarray(action_w, dtype=float)
        self.position_index = list(position_index)
        self.Q = np.diag(np.concatenate([np.full(x_dim, sigma ** 2), np.full(p_dim, drift_var)]))
        self.q_std = np.sqrt(np.diag(self.Q))
        self.R = meas_var * np.eye(z_dim)
        self.eye = np.eye(self.s_dim)

    def clamp(self, s):
        """Hold the bounded parameters at their lower bounds."""
        s = s.copy()
        for i in self.bounded:
            if s[i] < self.lower[i]:
                s[i] = self.lower[i]
        return s

    def reward(self, mean, u):
        """L1 reward on the belief mean: sum_i w_i |x_i| + sum_j w_u,j |u_j|."""
        return float(self.state_w @ np.abs(mean[:self.x_dim]) + self.action_w @ np.abs(u))


def make_model(name, sigma=0.1):
    if name == "1d":
        return NumpyModel("1d", di_dynamics, di_observe, x_dim=2, p_dim=1, z_dim=2, u_max=[300.0],
                          lower_params=[1.0], state_w=[-3.0, -10.0], action_w=[-1.0], position_index=[1],
                          sigma=sigma)
    if name == "planar":
        return NumpyModel("planar", planar_dynamics, planar_observe, x_dim=6, p_dim=5, z_dim=9,
                          u_max=[100.0, 100.0, 100.0], lower_params=[1.0, 1.0, 1.0, -np.inf, -np.inf],
                          state_w=[-1.0] * 6, action_w=[-0.1] * 3, position_index=[0, 1, 2], sigma=sigma)
    raise ValueError(f"model_name: expected '1d' or 'planar', got {name!r}")


# ------------------------------------------------------------------------------------------------------
# EKF and the generative model G(b, a)
# ------------------------------------------------------------------------------------------------------

def ekf_step(model, mean, cov, u, o):
    """Predict with u, then update with the observation o of the propagated state (Joseph form, clamp)."""
    # predict
    mean, F = model.dynamics(mean, u)
    cov = F @ cov @ F.T + model.Q
    cov = 0.5 * (cov + cov.T)
    # update
    h, H = model.observe(mean, u)
    y = o - h
    HP = H @ cov                                  # (Z, S) = (P H^T)^T
    S = HP @ H.T + model.R
    S = 0.5 * (S + S.T)
    K = np.linalg.solve(S, HP).T                  # (S, Z)
    mean = mean + K @ y
    IKH = model.eye - K @ H
    cov = IKH @ cov @ IKH.T + K @ model.R @ K.T
    cov = 0.5 * (cov + cov.T)
    return model.clamp(mean), cov


def sample_gaussian(mean, cov, rng):
    """One draw from N(mean, cov) via Cholesky with a tiny jitter (eigen-decomposition if that fails)."""
    jitter = 1e-12 * max(1.0, float(np.max(np.diag(cov))))
    try:
        L = np.linalg.cholesky(cov + jitter * np.identity(cov.shape[0]))
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        L = v * np.sqrt(np.maximum(w, 0.0))
    return mean + L @ rng.standard_normal(mean.shape[0])


def generate(model, belief, u, rng):
    """G(b, a) -> (b', r): s ~ b, s' = f(s, a) + noise, o = h(s', a), b' = EKF(b, a, o), r = R(mean(b), a).

    b' is None when the filter diverged (singular innovation covariance or a non-finite belief); the planner
    treats such a belief as terminal. This happens in the planar model: a belief with m near 1 and mu_v
    above 20 has |1 - dt mu_v / m| > 1, so explicit Euler makes the velocities grow geometrically.
    """
    mean, cov = belief
    r = model.reward(mean, u)
    s = model.clamp(sample_gaussian(mean, cov, rng))
    s_next, _ = model.dynamics(s, u)
    s_next = model.clamp(s_next + model.q_std * rng.standard_normal(model.s_dim))
    o, _ = model.observe(s_next, u)               # no measurement noise (R = 0 in the true system)
    try:
        mean, cov = ekf_step(model, mean, cov, u, o)
    except np.linalg.LinAlgError:
        return None, r
    if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
        return None, r
    return (mean, cov), r


# ------------------------------------------------------------------------------------------------------
# MCTS with double progressive widening (MCTS.jl semantics)
# ------------------------------------------------------------------------------------------------------

class BeliefNode:
    def __init__(self, belief, depth):
        self.belief = belief          # (mean, cov), or None: terminal (the filter diverged)
        self.depth = depth            # distance from the root
        self.N = 0                    # N(b)
        self.actions = []             # list of action arrays
        self.n = []                   # N(b, a), one per action
        self.q = []                   # Q(b, a), one per action
        self.children = []            # per action: list of (BeliefNode, r), duplicates kept


class DPW:
    def __init__(self, model, *, depth, c, k_a, alpha_a, k_s, alpha_s, gamma, gain, rng):
        self.model = model
        self.depth = depth
        self.c, self.k_a, self.alpha_a, self.k_s, self.alpha_s = c, k_a, alpha_a, k_s, alpha_s
        self.gamma, self.gain, self.rng = gamma, gain, rng
        self.n_nodes = 0
        self.max_depth = 0
        self.n_diverged = 0           # calls of G whose belief update diverged (terminal beliefs)

    def new_node(self, belief, depth):
        self.n_nodes += 1
        self.max_depth = max(self.max_depth, depth)
        return BeliefNode(belief, depth)

    def rollout(self, belief, d):
        """Discounted return of d steps of the position controller u = clip(-gain * p_hat)."""
        m = self.model
        total, discount = 0.0, 1.0
        for _ in range(d):
            if belief is None:        # terminal: the return stops here
                break
            mean = belief[0]
            u = np.clip(-self.gain * mean[m.position_index], -m.u_max, m.u_max)
            belief, r = generate(m, belief, u, self.rng)
            self.n_diverged += belief is None
            total += discount * r
            discount *= self.gamma
        return total

    def select(self, node):
        ltn = math.log(node.N) if node.N > 0 else -math.inf
        best, best_ucb = 0, -math.inf
        for i in range(len(node.actions)):
            n, q = node.n[i], node.q[i]
            if (ltn <= 0 and n == 0) or self.c == 0:
                ucb = q
            elif n == 0:
                ucb = math.inf
            else:
                ucb = q + self.c * math.sqrt(ltn / n)
            if ucb > best_ucb:
                best, best_ucb = i, ucb
        return best

    def simulate(self, node, d):
        if d == 0 or node.belief is None:
            return 0.0
        m = self.model
        # action progressive widening
        if len(node.actions) <= self.k_a * node.N ** self.alpha_a:
            node.actions.append(self.rng.uniform(-m.u_max, m.u_max))
            node.n.append(0)
            node.q.append(0.0)
            node.children.append([])
        i = self.select(node)
        a = node.actions[i]
        # state progressive widening
        kids = node.children[i]
        if len(kids) == 0 or len(kids) <= self.k_s * node.n[i] ** self.alpha_s:
            belief, r = generate(m, node.belief, a, self.rng)
            self.n_diverged += belief is None
            child = self.new_node(belief, node.depth + 1)
            kids.append((child, r))
            q = r + self.gamma * self.rollout(belief, d - 1)
        else:
            child, r = kids[self.rng.integers(len(kids))]
            q = r + self.gamma * self.simulate(child, d - 1)
        # backup
        node.n[i] += 1
        node.N += 1
        node.q[i] += (q - node.q[i]) / node.n[i]
        return q


def plan(model_name, mean, cov, *, n_iterations, depth=20, c, k_a=8.0, alpha_a=0.2, k_s=8.0, alpha_s=0.2,
         gamma=0.99, gain, sigma=0.1, rng=None):
    """Build a fresh DPW tree from the belief N(mean, cov) and return (root action, info).

    info: root "actions" (A, U), "Q" (A,), "N" (A,), "tree_size" (belief nodes, root included),
    "max_depth" (of a belief node below the root), "n_diverged" (terminal, diverged beliefs met).
    """
    model = make_model(model_name, sigma=sigma)
    rng = rng if rng is not None else np.random.default_rng()
    solver = DPW(model, depth=depth, c=c, k_a=k_a, alpha_a=alpha_a, k_s=k_s, alpha_s=alpha_s, gamma=gamma,
                 gain=gain, rng=rng)
    root = solver.new_node((np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)), 0)
    for _ in range(n_iterations):
        solver.simulate(root, depth)
    best = int(np.argmax(root.q))  # first maximum
    info = {
        "actions": np.array(root.actions),
        "Q": np.array(root.q),
        "N": np.array(root.n),
        "tree_size": solver.n_nodes,
        "max_depth": solver.max_depth,
        "n_diverged": solver.n_diverged,
    }
    return root.actions[best].copy(), info


# ------------------------------------------------------------------------------------------------------
# Presets, timing and self-test
# ------------------------------------------------------------------------------------------------------

PRESETS = {
    "1d": dict(c=300.0, gain=4.0, sigma=0.1, mean=[0.0, 10.0, 5.0], cov=np.diag([0.0, 0.0, 10.0])),
    "planar": dict(c=100.0, gain=8.0, sigma=0.1, mean=[10.0, 10.0, 1.0, 0.0, 0.0, 0.0, 5.0, 2.0, 2.0, 0.5, 0.5],
                   cov=np.diag([0.0] * 6 + [10.0, 10.0, 10.0, 0.25, 0.25])),
}


def time_plan(name, n, repeats, seed, gamma):
    p = PRESETS[name]
    rng = np.random.default_rng(seed)
    times, n_diverged = [], 0
    for _ in range(repeats):
        t = time.perf_counter()
        a, info = plan(name, np.array(p["mean"]), p["cov"], n_iterations=n, c=p["c"], gain=p["gain"],
                       sigma=p["sigma"], gamma=gamma, rng=rng)
        times.append(time.perf_counter() - t)
        n_diverged += info["n_diverged"]
    ms = 1e3 * statistics.median(times)
    print(f"{name:>6} n={n:5d} repeats={repeats}: {ms:9.1f} ms per planning step (median), "
          f"{ms / n:.3f} ms per iteration; action {np.round(a, 3).tolist()}, "
          f"{len(info['Q'])} root actions, tree {info['tree_size']} nodes, max depth {info['max_depth']}, "
          f"{n_diverged} diverged beliefs in all repeats")


def _finite_difference(fn, s, u, eps=1e-6):
    cols = []
    for j in range(s.shape[0]):
        e = np.zeros_like(s)
        e[j] = eps
        cols.append((fn(s + e, u)[0] - fn(s - e, u)[0]) / (2 * eps))
    return np.stack(cols, axis=1)


def selftest(seed=0, trials=5):
    import torch

    import torchbamdp as tb
    from torchbamdp.filters import EKF, EKFConfig

    rng = np.random.default_rng(seed)
    ok = True

    def report(label, err, tol):
        nonlocal ok
        passed = err <= tol
        ok &= passed
        print(f"  {label:<44} max abs err {err:.2e}  (tol {tol:.0e})  {'ok' if passed else 'FAIL'}")

    cases = [
        ("1d", tb.models.DoubleIntegrator1D(process_noise_std=0.1)),
        ("planar", tb.models.PlanarManipulation(process_noise_std=0.1)),
    ]
    for name, tmodel in cases:
        model = make_model(name, sigma=0.1)
        ekf = EKF(tmodel, EKFConfig(bound_mode="clamp"))
        S = model.s_dim
        print(f"{name}:")
        err_ekf, err_F, err_H, err_f, err_h = 0.0, 0.0, 0.0, 0.0, 0.0
        for _ in range(trials):
            mean = rng.normal(size=S) * 2.0
            for i in model.bounded:  # parameters above their bound, some close to it
                mean[i] = model.lower[i] + rng.uniform(0.05, 4.0)
            A = rng.normal(size=(S, S))
            cov = 0.2 * A @ A.T / S + 1e-3 * np.eye(S)
            u = rng.uniform(-model.u_max, model.u_max)
            s_true = mean + np.linalg.cholesky(cov) @ rng.normal(size=S)
            s_true = model.clamp(s_true)
            o = model.observe(model.dynamics(s_true, u)[0], u)[0]
            # the numpy EKF vs torchbamdp's
            nm, nc = ekf_step(model, mean, cov, u, o)
            with torch.no_grad():
                b = ekf.step(tb.Belief(torch.tensor(mean[None]), torch.tensor(cov[None])),
                             torch.tensor(u[None]), torch.tensor(o[None]))
            err_ekf = max(err_ekf, np.abs(b.mean[0].numpy() - nm).max(), np.abs(b.cov[0].numpy() - nc).max())
            # the numpy model functions vs torchbamdp's
            fs, F = model.dynamics(mean, u)
            hs, H = model.observe(mean, u)
            with torch.no_grad():
                ts, tu = torch.tensor(mean[None]), torch.tensor(u[None])
                err_f = max(err_f, np.abs(tmodel.dynamics(ts, tu)[0].numpy() - fs).max())
                err_h = max(err_h, np.abs(tmodel.observe(ts, tu)[0].numpy() - hs).max())
            # analytic Jacobians vs central finite differences
            err_F = max(err_F, np.abs(F - _finite_difference(model.dynamics, mean, u)).max())
            err_H = max(err_H, np.abs(H - _finite_difference(model.observe, mean, u)).max())
        # a 30-step closed-loop belief trajectory from the preset (singular covariance, bounds get hit)
        pre = PRESETS[name]
        mean, cov = np.array(pre["mean"]), pre["cov"].copy()
        err_traj, n_clamped = 0.0, 0
        for _ in range(30):
            u = rng.uniform(-model.u_max, model.u_max)
            s_true = model.clamp(sample_gaussian(mean, cov, rng))
            s_true = model.clamp(model.dynamics(s_true, u)[0] + model.q_std * rng.standard_normal(S))
            o = model.observe(s_true, u)[0]
            with torch.no_grad():
                b = ekf.step(tb.Belief(torch.tensor(mean[None]), torch.tensor(cov[None])),
                             torch.tensor(u[None]), torch.tensor(o[None]))
            mean, cov = ekf_step(model, mean, cov, u, o)
            err_traj = max(err_traj, np.abs(b.mean[0].numpy() - mean).max(), np.abs(b.cov[0].numpy() - cov).max())
            n_clamped += sum(int(mean[i] == model.lower[i]) for i in model.bounded)
        report("f(s, u) vs torch model.dynamics", err_f, 1e-12)
        report("h(s, u) vs torch model.observe", err_h, 1e-12)
        report(f"EKF step vs torchbamdp EKF ({trials} beliefs)", err_ekf, 1e-9)
        report(f"EKF 30-step trajectory ({n_clamped} clamps)", err_traj, 1e-9)
        report("F vs finite differences", err_F, 1e-5)
        report("H vs finite differences", err_H, 1e-5)
    # a short planning run of each model, for smoke
    for name in ("1d", "planar"):
        p = PRESETS[name]
        a, info = plan(name, np.array(p["mean"]), p["cov"], n_iterations=50, c=p["c"], gain=p["gain"],
                       rng=np.random.default_rng(seed))
        sane = bool(np.all(np.abs(a) <= make_model(name).u_max) and info["N"].sum() == 50)
        ok &= sane
        print(f"  plan({name!r}, n=50): action {np.round(a, 3).tolist()}, root visits {int(info['N'].sum())}"
              f"  {'ok' if sane else 'FAIL'}")
    print("SELFTEST", "PASSED" if ok else "FAILED")
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--selftest", action="store_true", help="check the numpy EKF and Jacobians, then exit")
    ap.add_argument("--repeats", type=int, default=5, help="planning steps timed at n=200 (1D) and n=100 (planar)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gamma", type=float, default=0.99)
    args = ap.parse_args(argv)
    if args.selftest:
        return 0 if selftest(args.seed) else 1
    print(f"sequential numpy MCTS-DPW, depth 20, k = 8, alpha = 0.2, gamma = {args.gamma} (numpy {np.__version__})")
    time_plan("1d", 200, args.repeats, args.seed, args.gamma)
    time_plan("1d", 2000, 1, args.seed, args.gamma)
    time_plan("planar", 100, args.repeats, args.seed, args.gamma)
    return 0


if __name__ == "__main__":
    sys.exit(main())
