"""Many contexts at once: a gymnasium ``VectorEnv`` whose environments step in Rust, all of
them in one call."""

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native
from .envs import ContextualEnv

try:
    from gymnasium.vector import AutoresetMode
except ImportError:  # gymnasium < 1.1: its vector API has no autoreset modes
    AutoresetMode = None

#: Whether this gymnasium has the vector API ContextualVectorEnv is written for (1.1 on).
VECTOR_API = AutoresetMode is not None


class ContextualVectorEnv(VectorEnv):
    """``num_envs`` environments of the task ``name`` (``nav2d``, ``minigolf``, ``cartpole``),
    each with a context of its own: ``reset(options={"contexts": C})`` with one row each, or
    drawn from the context box. An environment whose episode ended is reset on the next
    step, with a fresh context drawn from the box, and that step's action for it ignored
    (gymnasium's ``NEXT_STEP`` autoreset); its stream is then the next of the vector's.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP} if VECTOR_API else {}

    def __init__(self, name, num_envs):
        if not VECTOR_API:
            raise ImportError(
                "metastep.ContextualVectorEnv needs gymnasium >= 1.1 (its vector API with "
                f"autoreset modes); this is gymnasium {gymnasium.__version__}. The single "
                "environments (gymnasium.make('metastep/...')) work on it."
            )
        one = ContextualEnv(name)
        self.num_envs = num_envs
        self.single_observation_space = one.observation_space
        self.single_action_space = one.action_space
        self.observation_space = batch_space(one.observation_space, num_envs)
        self.action_space = batch_space(one.action_space, num_envs)
        self.context_space = one.context_space
        self.horizon = one.horizon
        self._native = _native.VecEnv(name, num_envs)
        self._discrete = isinstance(one.action_space, spaces.Discrete)
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._ended = np.zeros(num_envs, dtype=bool)
        self._obs = np.zeros((num_envs, one.observation_space.shape[0]))
        self.contexts = np.zeros((num_envs, self.context_space.shape[0]))

    def _draw_contexts(self, n):
        low, high = self.context_space.low, self.context_space.high
        return low + (high - low) * self.np_random.random((n, low.shape[0]))

    def _reset(self, indices, contexts, streams):
        """Resets the environments ``indices`` in one call."""
        obs = self._native.reset_many(list(indices), np.asarray(contexts, dtype=np.float64), list(streams))
        self._obs[indices] = obs.reshape(len(indices), -1)
        self.contexts[indices], self._t[indices], self._ended[indices] = contexts, 0, False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        contexts = options.get("contexts")
        if contexts is not None:
            contexts = np.asarray(contexts, dtype=np.float64)
            if contexts.shape != self.contexts.shape:
                raise ValueError(f"contexts has shape {contexts.shape}, need {self.contexts.shape}")
        if contexts is None:
            contexts = self._draw_contexts(self.num_envs)
        base = seed if seed is not None else int(self.np_random.integers(0, 2**62))
        everyone = np.arange(self.num_envs)
        self._reset(everyone, contexts, [base + int(i) for i in everyone])
        return self._obs.copy(), {"contexts": self.contexts.copy()}

    def step(self, actions):
        if self._discrete:
            a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 1)
        else:
            a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        ended = self._ended.copy()
        # Ended environments step with their previous episode's state: harmless, then reset.
        obs, rewards, terminated = self._native.step(a)
        obs = obs.reshape(self.num_envs, -1)
        terminated = np.asarray(terminated, dtype=bool)
        self._t += 1
        truncated = (~terminated) & (self._t >= self.horizon)
        self._obs[:] = obs
        rewards = np.asarray(rewards, dtype=np.float64)
        again = np.flatnonzero(ended)
        if again.size:
            streams = self.np_random.integers(0, 2**62, again.size)
            self._reset(again, self._draw_contexts(again.size), [int(s) for s in streams])
            rewards[again], terminated[again], truncated[again] = 0.0, False, False
        self._ended = terminated | truncated
        return self._obs.copy(), rewards, terminated, truncated, {}
