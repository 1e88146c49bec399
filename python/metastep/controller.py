"""The learned step size as a controller for a training loop of your own."""

import numpy as np

from . import _native


class StepSizeController:
    """h = argmax_h Q(x, h) for the meta state x = ⟨θ, ∇J, c⟩ (or the model's subset),
    exactly as the evaluator's greedy rule steps: keep your NPG loop and ask this for h.

    ``model`` is an :class:`~metastep.FqiModel` (fitted, or read with
    :func:`~metastep.load_model`); ``meta_state`` names the features the model was fit on
    (``theta-grad-context``, the presets' and the default; ``theta-grad``, ``theta-context``,
    …). A model fit with importance-sampling features needs the batch, which a controller
    does not see: its meta-state dimension does not match, and the first call says so. A
    model fit with ``meta_step_feature`` also reads t, the index of the update about to be
    made (1 at the first): pass it as ``t``.
    """

    def __init__(self, model, meta_state="theta-grad-context", iteration=None):
        self.model = model
        self.meta_state = meta_state
        self.iteration = iteration

    def state(self, theta, grad, context, t=None):
        """The meta state x the model sees; with ``t``, the meta-step t last."""
        f = lambda v: np.asarray(v, dtype=np.float64).reshape(-1)  # noqa: E731
        if t is not None and (
            isinstance(t, bool) or not isinstance(t, (int, np.integer)) or t < 1
        ):
            raise ValueError(f"t is the index of the update about to be made (1, 2, …), got {t!r}")
        t = None if t is None else int(t)
        return _native.meta_state(self.meta_state, f(theta), f(grad), f(context), t)

    def __call__(self, theta, grad, context, t=None):
        x = self.state(theta, grad, context, t)
        return float(self.model.greedy_h(x[None, :], self.iteration)[0])
