"""metastep on every gymnasium it declares (the lowest and the newest run in CI)."""

import gymnasium
import pytest

import metastep
from metastep.vector import VECTOR_API


def test_the_single_environments_work_and_the_vector_one_says_what_it_needs():
    env = gymnasium.make("metastep/CartPole-v0")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs.astype(env.observation_space.dtype))
    if VECTOR_API:
        vec = metastep.ContextualVectorEnv("nav2d", 2)
        assert isinstance(vec, gymnasium.vector.VectorEnv)
    else:
        with pytest.raises(ImportError, match="gymnasium >= 1.1"):
            metastep.ContextualVectorEnv("nav2d", 2)
