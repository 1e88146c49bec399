"""metastep from Python: learn the step size of policy gradient methods by meta reinforcement
learning, with the Rust core of the ``metastep`` project.

- ``metastep/Nav2D-v0``, ``metastep/Minigolf-v0``, ``metastep/CartPole-v0``: the contextual
  tasks as ``gymnasium`` environments (``gymnasium.make`` works once ``metastep`` is imported);
  the context is ``reset(options={"context": c})`` or drawn from the context box.
- :class:`FqiModel`: double-clipped Fitted Q Iteration on ExtraTrees, fit on numpy arrays, or
  a job's model read with :func:`load_model`.
- :class:`StepSizeController`: the learned step size for your own training loop: given θ, ∇J
  and the context it returns h.
- :func:`learn_step_size`: the whole method on a gymnasium task of your own.
- :func:`run`: a multi-process job of the ``metastep`` binary, its folder read into tables.
"""

from ._native import (
    FqiModel,
    env_names,
    load_model,
    load_pretrained,
    meta_state,
    read_tuples,
    rollout,
)
from .controller import StepSizeController
from .envs import ContextualEnv, register_envs
from .jobs import Run, run
from .pipeline import learn_step_size
from .vector import ContextualVectorEnv

__all__ = [
    "ContextualEnv",
    "ContextualVectorEnv",
    "Run",
    "FqiModel",
    "StepSizeController",
    "env_names",
    "learn_step_size",
    "load_model",
    "load_pretrained",
    "meta_state",
    "read_tuples",
    "rollout",
    "run",
]

register_envs()
