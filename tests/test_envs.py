"""The env factory on real Meta-World v3 (no mocks): fresh goals, seeding, errors, exact restore."""

import numpy as np
import pytest

from cuprl.envs import EnvPool, make_env
from cuprl.envs.factory import validate_task
from cuprl.errors import CuprlError


def _goals(env, n):
    return [env.reset()[0][-3:].copy() for _ in range(n)]


def test_fresh_goal_every_episode():
    goals = _goals(make_env("push-wall-v3", seed=1), 6)
    assert len({tuple(np.round(g, 6)) for g in goals}) == 6


def test_fixed_goal_mode_uses_mt1_goal_set():
    env = make_env("reach-v3", seed=1, fixed_goals=True)
    goals = [env.reset(seed=1 if i == 0 else None)[0][-3:] for i in range(60)]
    assert len({tuple(np.round(g, 6)) for g in goals}) <= 50


def test_same_seed_identical_episodes_and_distinct_seeds_differ():
    def rollout(seed):
        pool = EnvPool("reach-v3", [seed])
        obs = [pool.reset()]
        rng = np.random.default_rng(0)
        for _ in range(20):
            obs.append(pool.step(rng.uniform(-1, 1, (1, 4)))[0])
        return np.concatenate(obs)

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.allclose(rollout(5), rollout(6))


@pytest.mark.parametrize("task", ["Pendulum-v1", "cuprl/PointGoal-v0"])
def test_gymnasium_env_is_seeded_by_make_env_for_unseeded_resets(task):
    # The zoo builders reset without a seed; before make_env seeded Gymnasium envs, these episodes
    # came from OS entropy and differed on every run.
    def starts(seed):
        env = make_env(task, seed)
        return np.stack([env.reset()[0] for _ in range(3)])

    np.testing.assert_array_equal(starts(4), starts(4))
    assert not np.allclose(starts(4), starts(5))


def test_pool_copies_get_distinct_goals():
    pool = EnvPool("push-v3", [11, 12, 13])
    goals = pool.reset()[:, -3:]
    assert len({tuple(np.round(g, 6)) for g in goals}) == 3


def test_unknown_task_lists_close_matches():
    with pytest.raises(CuprlError, match="push-wall-v3") as e:
        validate_task("push-wal-v3")
    assert "\n" not in str(e.value)


def test_gymnasium_env_and_success_is_nan_when_not_reported():
    pool = EnvPool("Pendulum-v1", [0, 1])
    pool.reset()
    finished = []
    for _ in range(200):
        finished += pool.step(np.zeros((2, 1)))[-1]
    assert len(finished) == 2 and all(ep.length == 200 and np.isnan(ep.success) for ep in finished)


def test_truncation_reports_true_final_observation():
    pool = EnvPool("cuprl/PointGoal-v0", [0])
    pool.reset()
    for _ in range(50):
        next_obs, _, term, trunc, obs, finished = pool.step(np.ones((1, 2)))
    assert trunc[0] and not term[0] and finished
    assert not np.allclose(next_obs, obs)  # next_obs is the final state, obs the new episode's start


@pytest.mark.parametrize("task", ["push-v3", "Pendulum-v1"])
def test_restore_mid_episode_replays_exactly(task):
    rng = np.random.default_rng(0)
    act_dim = 4 if task == "push-v3" else 1
    length = 500 if task == "push-v3" else 200
    a = EnvPool(task, [3, 4])
    a.reset()
    for _ in range(length + 17):  # past one episode end, into the second episode
        a.step(rng.uniform(-1, 1, (2, act_dim)))
    b = EnvPool(task, [3, 4])
    obs_b = b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(obs_b, a._obs)
    for _ in range(30):
        act = rng.uniform(-1, 1, (2, act_dim))
        ra, rb = a.step(act), b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        np.testing.assert_array_equal(ra[1], rb[1])


def _linear_policy(obs_dim, act_dim, seed=0):
    w = np.random.default_rng(seed).normal(0, 1.0, (obs_dim, act_dim))
    return lambda obs: np.tanh(obs @ w)


@pytest.mark.parametrize("task", ["hammer-v3", "pick-place-wall-v3", "Pendulum-v1"])
def test_rewound_evaluator_replays_a_fresh_pools_episodes(task):
    # The run's evaluator is built once and rewound; every evaluation must equal a fresh build's.
    from cuprl.training.evaluate import Evaluator, evaluate

    env = make_env(task, 0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    fresh = [evaluate(_linear_policy(obs_dim, act_dim, k), task, 3, episodes=2) for k in range(2)]
    evaluator = Evaluator(task, 3, episodes=2)
    for k in (0, 1, 0):  # the later calls run on a rewound, dirty pool
        again = evaluator(_linear_policy(obs_dim, act_dim, k))
        np.testing.assert_array_equal(again.returns, fresh[k].returns)
        np.testing.assert_array_equal(again.successes, fresh[k].successes)  # nan == nan here
    assert evaluator.rebuilds == 0
    evaluator.close()


def test_evaluator_rebuilds_when_a_rewind_does_not_reproduce_the_first_layout():
    from cuprl.training.evaluate import Evaluator, evaluate

    policy = _linear_policy(39, 4)
    evaluator = Evaluator("reach-v3", 1, episodes=2)
    evaluator(policy)
    evaluator.pool._built_rng_state = [np.random.default_rng(99).bit_generator.state] * 2  # a rewind that drifts
    assert evaluator(policy).returns == evaluate(policy, "reach-v3", 1, episodes=2).returns
    assert evaluator.rebuilds == 1
    evaluator.close()
