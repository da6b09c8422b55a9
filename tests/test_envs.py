import warnings

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")

import torchbamdp as tb  # noqa: E402
from torchbamdp.envs import (ENV_ID, BeliefEnv, BeliefVectorEnv, EnvConfig, belief_from_observation,  # noqa: E402
                             belief_observation, episode_seed)
from torchbamdp.planners import PositionController  # noqa: E402
from torchbamdp.recording import inspect_log, load_runs, read_run  # noqa: E402

# measurement noise > 0 so that both of the true system's noise streams are exercised
SC = tb.default_scenario().replace(steps=12, measurement_noise_std=0.05)


def _episode(env, seed, policy, *, reset=True):
    """Run one episode of a single env under the belief policy; per-step rewards, observations, infos."""
    obs, info = env.reset(seed=seed) if reset else env.reset()
    rews, obss, infos, acts = [], [obs], [info], []
    done = False
    while not done:
        a = policy.plan(belief_from_observation(obs, env.model.s_dim)).action[0].numpy()
        obs, r, term, trunc, info = env.step(a)
        assert term is False
        rews.append(r), obss.append(obs), infos.append(info), acts.append(a)
        done = trunc
    return np.array(rews), np.array(obss), infos, np.array(acts)


def _sim(sc, seed, trials=3):
    return tb.simulate(sc, PositionController(sc.make_model()), trials=trials, seed=seed, record=False)


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice (unbounded Box, action range) is not a failure
        check_env(BeliefEnv(SC.replace(steps=4)))
        check_env(BeliefEnv(SC.replace(steps=4), normalized_actions=True))
        check_env(gym.make(ENV_ID, scenario=SC.replace(steps=4)).unwrapped)


def test_position_controller_replays_simulate_trial_by_trial():
    """The env under the roll-out controller acting on its own belief is simulate's closed loop: trial j of
    simulate(seed) step by step (rewards, true parameters, beliefs)."""
    tr = _sim(SC, seed=7)
    model = SC.make_model()
    pc = PositionController(model)
    X = model.x_dim
    for j in range(3):
        rews, obss, infos, acts = _episode(BeliefEnv(SC, first_trial=j), 7, pc)
        np.testing.assert_allclose(rews, tr.rewards[j].numpy(), rtol=1e-12, atol=0)
        assert rews.sum() == pytest.approx(float(tr.total_reward[j]), rel=1e-12)
        np.testing.assert_allclose(acts, tr.actions[j].numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(obss, belief_observation(tr.means[j], tr.covs[j]).numpy(), rtol=1e-10,
                                   atol=1e-14)
        true_p = model.physical_params(tr.states[j, :1], torch.zeros(1, 3, 3))[0][0].numpy()
        for k, info in enumerate(infos):
            np.testing.assert_allclose(info["true_params"], true_p, rtol=1e-15)
            np.testing.assert_allclose(info["true_state"], tr.states[j, k].numpy(), rtol=1e-12, atol=1e-12)
            assert info["trial"] == j and info["t"] == k and info["episode_seed"] == 7
            if k:
                assert info["update_ok"] == bool(tr.update_ok[j, k - 1])
        # the belief's parameter std in info is the physical one of the belief (1/m filtered: delta method)
        pm, ps = model.physical_params(tr.means[j, -1:], tr.covs[j, -1:])
        np.testing.assert_allclose(infos[-1]["param_std"], ps[0].numpy(), rtol=1e-10)
        # the reward is R(s_t, u_t) on the true state before the step
        r0 = model.reward(torch.as_tensor(infos[0]["true_state"])[None], torch.as_tensor(acts[0])[None])
        assert rews[0] == pytest.approx(float(r0[0]), rel=1e-15)


def test_vector_env_rows_are_simulate_trials_whatever_B():
    tr = _sim(SC, seed=3, trials=10)
    model = SC.make_model()
    pc = PositionController(model)
    for B in (3, 10):  # 3 rows take the filters' few-row loops, 10 the batched torch path
        env = BeliefVectorEnv(SC, num_envs=B)
        obs, info = env.reset(seed=3)
        assert obs.shape == (B, 9) and env.observation_space.contains(obs)
        rews = []
        for t in range(SC.steps):
            a = pc.plan(belief_from_observation(obs, model.s_dim)).action.numpy()
            obs, r, term, trunc, info = env.step(a)
            rews.append(r)
            assert not term.any() and trunc.all() == (t == SC.steps - 1) and info["_update_ok"].all()
        np.testing.assert_allclose(np.stack(rews, 1), tr.rewards[:B].numpy(), rtol=1e-11, atol=0)
        np.testing.assert_array_equal(info["trial"], np.arange(B))


def test_reset_seed_and_episode_sequence():
    """Same seed, same episode; reset() without a seed goes on to simulate(seed=episode_seed(seed, k))."""
    pc = PositionController(SC.make_model())
    env = BeliefEnv(SC)
    a = _episode(env, 11, pc)
    b = _episode(env, 11, pc)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    nxt = _episode(env, None, pc, reset=False)
    assert nxt[2][0]["episode_seed"] == episode_seed(11, 1) != 11
    assert not np.allclose(nxt[0], a[0])
    np.testing.assert_allclose(nxt[0], _sim(SC, episode_seed(11, 1), trials=1).rewards[0].numpy(), rtol=1e-12)
    assert episode_seed(11, 0) == 11 and episode_seed(11, 2) not in (11, episode_seed(11, 1))


def test_vector_autoreset_next_step():
    env = BeliefVectorEnv(SC.replace(steps=3), num_envs=2)
    obs0, _ = env.reset(seed=1)
    zero = np.zeros((2, 1))
    for _ in range(3):
        _, r, term, trunc, info = env.step(zero)
    assert trunc.all() and (info["episode_seed"] == 1).all()
    obs, r, term, trunc, info = env.step(np.full((2, 1), 1e9))  # ignored: the rows start episode 1
    np.testing.assert_array_equal(obs, obs0)  # the prior belief
    assert (r == 0).all() and not term.any() and not trunc.any() and (info["t"] == 0).all()
    assert (info["episode_seed"] == episode_seed(1, 1)).all()
    _, r, _, trunc, _ = env.step(zero)
    ref = BeliefVectorEnv(SC.replace(steps=3), num_envs=2)
    ref.reset(seed=1)
    ref.loop.reset(None)  # episode 1 directly
    _, r_ref, *_ = ref.step(zero)
    np.testing.assert_array_equal(r, r_ref)
    assert not trunc.any()


def test_actions_clipped_and_normalized():
    u_max = float(SC.make_model().u_max[0])
    runs = []
    for kwargs, a in (({}, [u_max]), ({}, [50 * u_max]), ({"normalized_actions": True}, [1.0]),
                      ({"normalized_actions": True}, [3.0])):
        env = BeliefEnv(SC, **kwargs)
        env.reset(seed=2)
        runs.append(env.step(np.array(a)))
    for run in runs[1:]:
        np.testing.assert_array_equal(run[0], runs[0][0])
        assert run[1] == runs[0][1]
    env = BeliefEnv(SC, normalized_actions=True)
    assert env.action_space.high.tolist() == [1.0]
    env.reset(seed=2)
    half = env.step(np.array([0.5]))
    env2 = BeliefEnv(SC)
    env2.reset(seed=2)
    np.testing.assert_array_equal(half[0], env2.step(np.array([0.5 * u_max]))[0])


def test_bad_input_names_the_field():
    env = BeliefEnv(SC)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action: expected shape \(1, 1\)"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action: expected finite"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"x": 1})
    for field, value in (("steps", 0), ("order", "later"), ("first_trial", -1), ("normalized_actions", 1),
                         ("record", 3), ("policy_name", "")):
        with pytest.raises(ValueError, match=f"^{field}:"):
            EnvConfig(**{field: value})
    with pytest.raises(ValueError, match="num_envs"):
        BeliefVectorEnv(SC, num_envs=0)
    with pytest.raises(ValueError, match="seed: expected one integer"):
        BeliefVectorEnv(SC, num_envs=2).reset(seed=[1, 2])
    with pytest.raises(ValueError, match=r"obs: expected shape \(B, 9\)"):
        belief_from_observation(np.zeros(8), 3)


def test_recorded_episodes_read_back(tmp_path):
    env = BeliefVectorEnv(SC.replace(steps=4), num_envs=2, record=tmp_path, policy_name="zero")
    env.reset(seed=5)
    states = [env.loop.s]
    for _ in range(4):
        env.step(np.zeros((2, 1)))
        states.append(env.loop.s)
    env.step(np.zeros((2, 1)))  # autoreset: episode 1 opens its run folder
    env.step(np.zeros((2, 1)))
    env.close()  # episode 1 stopped after one step
    df = load_runs(tmp_path)
    assert len(df) == 4 and sorted(df.status) == ["complete", "complete", "interrupted", "interrupted"]
    done = sorted(p for p in tmp_path.rglob("*.mcap") if read_run(p).outcome["status"] == "complete")
    assert [p.name for p in done] == ["trial_000.mcap", "trial_001.mcap"] and "_zero_seed5_" in done[0].parent.name
    for i, p in enumerate(done):
        log = read_run(p)
        assert log.outcome["steps"] == 4 and log.run["seed"] == 5 and log.run["trial"] == i
        np.testing.assert_array_equal(log.states, torch.stack(states, 1)[i].numpy())
        assert log.config["env"]["episode_seed"] == 5
        assert inspect_log(p)["config"]["planner"] == {"class": "zero", "source": "torchbamdp.envs"}  # inspect's column


def test_gymnasium_imported_only_by_the_envs_package():
    """`import torchbamdp` (and every module outside torchbamdp/envs/) never imports gymnasium."""
    import re
    from pathlib import Path

    root = Path(tb.__file__).parent
    pattern = re.compile(r"^\s*(import|from)\s+(gymnasium|torchbamdp\.envs|\.+envs)\b", re.M)
    offenders = [f"{f}: {m.group(0).strip()}" for f in root.rglob("*.py") if "envs" not in f.relative_to(root).parts
                 for m in pattern.finditer(f.read_text())]
    assert offenders == []
    assert "envs" not in tb._SUBMODULES  # not imported by attribute access on the package either


def test_replaying_an_mcts_runs_actions_gives_its_rewards_and_beliefs():
    """A stochastic planner's run replayed action by action: the env meets simulate's true masses and noise."""
    from torchbamdp.planners import DPWConfig, MCTSDPW

    sc = SC.replace(steps=4)
    model = sc.make_model()
    cfg = DPWConfig.paper_1d(n_iterations=6, simulations_in_flight=3, depth=4, rollout_mode="state")
    tr = tb.simulate(sc, MCTSDPW(model, cfg), trials=2, seed=9, record=False)
    env = BeliefVectorEnv(sc, num_envs=2)
    obs, _ = env.reset(seed=9)
    for t in range(sc.steps):
        obs, r, _, trunc, info = env.step(tr.actions[:, t].numpy())
        np.testing.assert_allclose(r, tr.rewards[:, t].numpy(), rtol=1e-12, atol=0)
        np.testing.assert_allclose(obs, belief_observation(tr.means[:, t + 1], tr.covs[:, t + 1]).numpy(),
                                   rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(info["update_ok"], tr.update_ok[:, t].numpy())
    assert trunc.all()
