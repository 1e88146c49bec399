"""The vector form: each of its environments is the single one, and ended ones reset."""

import numpy as np
import pytest

import metastep
from metastep.vector import VECTOR_API

# The vector form is written for gymnasium's vector API with autoreset modes (1.1 on); on
# an older gymnasium `test_gymnasium_range.py` checks that it says so instead.
pytestmark = pytest.mark.skipif(not VECTOR_API, reason="gymnasium < 1.1 has no autoreset modes")


def test_each_environment_of_the_vector_is_the_single_environment():
    n = 4
    vec = metastep.ContextualVectorEnv("cartpole", n)
    obs, info = vec.reset(seed=10)
    singles = [metastep.ContextualEnv("cartpole") for _ in range(n)]
    single_obs = [s.reset(seed=10 + i, options={"context": info["contexts"][i]})[0] for i, s in enumerate(singles)]
    assert np.array_equal(obs, np.array(single_obs))
    rng = np.random.default_rng(0)
    live = np.ones(n, dtype=bool)
    for _ in range(300):
        actions = rng.integers(0, 2, n)
        obs, rewards, terminated, truncated, _ = vec.step(actions)
        for i in np.flatnonzero(live):
            o, r, te, tr, _ = singles[i].step(int(actions[i]))
            assert np.array_equal(obs[i], o) and rewards[i] == r and (te, tr) == (terminated[i], truncated[i])
            if te or tr:
                live[i] = False
        if not live.any():
            break
    assert not live.any(), "every CartPole episode ends within 300 steps of random pushes"


def test_an_ended_environment_is_reset_on_the_next_step_with_a_fresh_context():
    vec = metastep.ContextualVectorEnv("nav2d", 2)
    vec.reset(seed=1, options={"contexts": [[0.5, 0.5], [-0.5, 0.2]]})
    for _ in range(vec.horizon):
        _, _, terminated, truncated, _ = vec.step(np.zeros((2, 2)))
    assert truncated.all()
    before = vec.contexts.copy()
    obs, rewards, terminated, truncated, _ = vec.step(np.zeros((2, 2)))
    assert np.array_equal(obs, np.zeros((2, 2))) and np.array_equal(rewards, [0.0, 0.0])
    assert not (terminated | truncated).any()
    assert not np.array_equal(vec.contexts, before)


def test_wrong_shapes_are_python_errors():
    vec = metastep.ContextualVectorEnv("nav2d", 3)
    with pytest.raises(ValueError, match="contexts has shape"):
        vec.reset(options={"contexts": np.zeros((2, 2))})
    vec.reset(seed=0)
    with pytest.raises(ValueError):
        vec.step(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="0 environments"):
        metastep._native.VecEnv("nav2d", 0)
