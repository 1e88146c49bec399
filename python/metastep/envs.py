"""The contextual tasks of metastep as gymnasium environments, stepping in Rust."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _native

# gymnasium id -> the registered name of the Rust environment.
ENV_IDS = {
    "metastep/Nav2D-v0": "nav2d",
    "metastep/Minigolf-v0": "minigolf",
    "metastep/CartPole-v0": "cartpole",
}


class ContextualEnv(gym.Env):
    """A metastep task: one context per episode, given as ``options={"context": c}`` to
    :meth:`reset` or drawn uniformly from the context box (``self.context_space``).

    The episode's random stream is the Rust side's stream of the reset's seed, so the same
    seed, context and actions give the trajectory of the Rust environment to the bit. The
    episode is truncated at the task's horizon.
    """

    metadata = {"render_modes": []}

    def __init__(self, name, render_mode=None):
        if render_mode is not None:
            raise ValueError(f"{name} renders nothing, got render_mode={render_mode!r}")
        self._env = _native.Env(name)
        self.name = name
        dim = self._env.obs_dim
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float64)
        kind, size = self._env.action_space
        if kind == "discrete":
            self.action_space = spaces.Discrete(size)
        else:
            # The environment clips actions itself; the linear-Gaussian policy's draws are
            # unbounded.
            self.action_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float64)
        low, high = self._env.context_low, self._env.context_high
        self.context_space = spaces.Box(low, high, dtype=np.float64)
        self.horizon = self._env.horizon
        self.discount = self._env.discount
        self.context = None
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "context" in options:
            context = np.asarray(options["context"], dtype=np.float64).reshape(-1)
        else:
            low, high = self.context_space.low, self.context_space.high
            context = low + (high - low) * self.np_random.random(low.shape)
        stream = seed if seed is not None else int(self.np_random.integers(0, 2**63 - 1))
        obs = self._env.reset(context, stream)
        self.context, self._t = context, 0
        return obs, {"context": context.copy()}

    def step(self, action):
        if isinstance(self.action_space, spaces.Discrete):
            a = np.asarray([int(action)], dtype=np.float64)
        else:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        obs, reward, terminated = self._env.step(a)
        self._t += 1
        truncated = (not terminated) and self._t >= self.horizon
        return obs, float(reward), bool(terminated), truncated, {}


def register_envs():
    """Registers the ids of :data:`ENV_IDS` with gymnasium (again is harmless)."""
    for env_id, name in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=ContextualEnv, kwargs={"name": name})
