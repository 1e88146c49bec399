"""The gymnasium environments: registered, checked by gymnasium, and the Rust ones to the bit."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import metastep

IDS = ["metastep/Nav2D-v0", "metastep/Minigolf-v0", "metastep/CartPole-v0"]


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_checks_each_environment(env_id):
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_a_trajectory_is_the_rust_environments_for_the_same_seed_context_and_actions(env_id):
    env = gym.make(env_id)
    rng = np.random.default_rng(3)
    for seed in [0, 7, 2**40]:
        obs, info = env.reset(seed=seed)
        context = info["context"]
        assert env.unwrapped.context_space.contains(context)
        actions, observations, rewards = [], [], []
        for _ in range(env.unwrapped.horizon):
            a = env.action_space.sample() if env_id.endswith("CartPole-v0") else rng.normal(0, 1, env.action_space.shape)
            obs, r, terminated, truncated, _ = env.step(a)
            actions.append(np.atleast_1d(np.asarray(a, dtype=np.float64)))
            observations.append(obs)
            rewards.append(r)
            if terminated or truncated:
                break
        name = metastep.envs.ENV_IDS[env_id]
        ref_obs, ref_rewards, ref_dones = metastep.rollout(name, context, seed, np.array(actions))
        assert np.array_equal(np.concatenate(observations), ref_obs)
        assert np.array_equal(np.array(rewards), ref_rewards)
        assert terminated == ref_dones[-1]
        assert truncated == (len(rewards) == env.unwrapped.horizon and not terminated)


def test_the_context_is_an_option_of_reset_and_the_same_seed_repeats():
    env = gym.make("metastep/Minigolf-v0")
    context = np.array([15.0, 0.1])
    a, info = env.reset(seed=5, options={"context": context})
    assert np.array_equal(info["context"], context)
    b, _ = env.reset(seed=5, options={"context": context})
    assert np.array_equal(a, b)


def test_bad_input_is_a_python_error_naming_it():
    env = gym.make("metastep/Nav2D-v0")
    with pytest.raises(ValueError, match="context has 3 components"):
        env.reset(seed=0, options={"context": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"context\[1\] is NaN"):
        env.reset(seed=0, options={"context": [0.0, np.nan]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action has 3 components"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.array([np.inf, 0.0]))
    cart = gym.make("metastep/CartPole-v0")
    cart.reset(seed=0)
    with pytest.raises(ValueError, match="not one of 0..2"):
        cart.unwrapped._env.step(np.array([2.0]))
    with pytest.raises(ValueError, match="step before reset"):
        metastep._native.Env("nav2d").step(np.zeros(2))
    with pytest.raises(ValueError, match="nav2d, minigolf, cartpole"):
        metastep._native.Env("pong")


def test_a_context_or_an_action_of_the_wrong_length_is_a_value_error_naming_it():
    actions = np.zeros((3, 2))
    with pytest.raises(ValueError, match="context has 3 components, nav2d needs 2"):
        metastep.rollout("nav2d", [0.1, 0.2, 0.3], 0, actions)
    with pytest.raises(ValueError, match="action has 3 components"):
        metastep.rollout("nav2d", [0.1, 0.2], 0, np.zeros((3, 3)))
    env = gym.make("metastep/Nav2D-v0")
    with pytest.raises(ValueError, match="context"):
        env.reset(seed=0, options={"context": [0.1]})
    # Lists and integer arrays are read as numbers, as numpy reads them.
    obs, rewards, _ = metastep.rollout("nav2d", [0, 1], 0, [[0, 0], [1, 1]])
    want = metastep.rollout("nav2d", np.array([0.0, 1.0]), 0, np.array([[0.0, 0.0], [1.0, 1.0]]))
    assert np.array_equal(obs, want[0]) and np.array_equal(rewards, want[1])
