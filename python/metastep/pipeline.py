"""The method on a gymnasium task of your own: meta-episodes of metastep's NPG, FQI on the
meta-tuples, and the learned rule against fixed α, α/t, the trust region, TRPO's line
search, the KL-adaptive step and HOOF."""

import numpy as np

from . import _native


def learn_step_size(
    make_env,
    configure,
    context_low,
    context_high,
    *,
    horizon,
    discount=0.99,
    h_max=1.0,
    sigma=1.0,
    meta_episodes=200,
    meta_horizon=10,
    batch_size=20,
    iterations=5,
    n_trees=50,
    contexts=10,
    eval_meta_horizon=10,
    score_batch=50,
    fixed_alphas=None,
    trust_region_deltas=(0.01, 0.1),
    line_search_deltas=(0.01, 0.1),
    kl_targets=(0.01, 0.1),
    hoof_kl_bounds=(0.1,),
    baseline_h_max=None,
    importance_steps=(),
    progress_features=False,
    meta_step_feature=False,
    seed=0,
    rule="learned",
):
    """Learns a step-size rule on your task and scores it on held-out contexts.

    ``make_env()`` returns a fresh ``gymnasium.Env`` with a 1-D ``Box`` observation space and
    a 1-D ``Box`` or a two-action ``Discrete`` action space (metastep's policy is linear on
    the observation plus a bias: Gaussian, or logistic). ``configure(env, context)`` sets the
    task parameters of one episode from ``context``, a point of the box
    ``[context_low, context_high]`` (contexts are drawn from it by metastep, so that every
    rule faces the same tasks). ``env.reset(seed=…)`` gets its seed from the episode's random
    stream: an environment that draws its randomness from ``self.np_random`` gives every
    rule the same trajectories. Episodes end at termination, truncation or ``horizon`` steps.

    Returns a dict: ``model`` (the :class:`~metastep.FqiModel`), ``table`` (one row a rule:
    ``method``, ``mean_j`` — mean J over meta-steps 1..T on the held-out contexts; a pandas
    DataFrame when pandas is installed), ``curves`` (mean J per meta-step, by method),
    ``tuples`` and ``failed_episodes``. An exception raised by ``make_env``, ``configure``,
    ``reset`` or ``step`` is raised here.

    The baselines are the method's: every fixed α of ``fixed_alphas`` (by default a grid up
    to ``h_max``), α/t with α = ``h_max``, the trust-region step ``kl(δ)`` for every δ of
    ``trust_region_deltas``, TRPO's line search ``ls(δ)`` for every δ of
    ``line_search_deltas``, the KL-adaptive step for every target of ``kl_targets`` (an
    empty sequence: none of that family) and HOOF for every bound of ``hoof_kl_bounds``
    (empty: the method's default bound). Those that set h themselves may step up to
    ``baseline_h_max`` (default ``h_max``). A bad setting is a ``ValueError`` naming it.

    The meta state is the thesis's ⟨θ, ∇J, c⟩, and, as the presets add: for every step size
    of ``importance_steps`` the importance-sampled gain and KL of that step on the current
    batch, and with ``progress_features`` Ĵ(θ) and the natural direction's slope ∇Jᵀd and
    curvature dᵀFd (no extra trajectories either); with ``meta_step_feature``, last, t, the
    index of the update about to be made (1 at the first), so that the rule can act on how
    far the meta-episode has come (a :class:`~metastep.StepSizeController` then takes ``t``).

    With ``rule="pretrained"`` nothing is meta-trained: the rule shipped with metastep
    (meta-trained once on the cross-task suite) is scored as ``pretrained`` beside the
    baselines, in its task-free meta-MDP with your ``h_max``; ``model`` is the shipped model
    and ``tuples`` is 0.
    """
    settings = dict(
        h_max=float(h_max),
        sigma=float(sigma),
        meta_episodes=int(meta_episodes),
        meta_horizon=int(meta_horizon),
        batch_size=int(batch_size),
        iterations=int(iterations),
        n_trees=int(n_trees),
        contexts=int(contexts),
        eval_meta_horizon=int(eval_meta_horizon),
        score_batch=int(score_batch),
        fixed_alphas=None if fixed_alphas is None else [float(a) for a in fixed_alphas],
        trust_region_deltas=[float(d) for d in trust_region_deltas],
        line_search_deltas=[float(d) for d in line_search_deltas],
        kl_targets=[float(k) for k in kl_targets],
        hoof_kl_bounds=[float(k) for k in hoof_kl_bounds],
        baseline_h_max=None if baseline_h_max is None else float(baseline_h_max),
        importance_steps=[float(h) for h in importance_steps],
        progress_features=bool(progress_features),
        meta_step_feature=bool(meta_step_feature),
        seed=int(seed),
        rule=str(rule),
    )
    low = np.asarray(context_low, dtype=np.float64).reshape(-1)
    high = np.asarray(context_high, dtype=np.float64).reshape(-1)
    out = _native.learn_step_size(make_env, configure, low, high, int(horizon), float(discount), settings)
    table = {"method": out.pop("method"), "mean_j": out.pop("mean_j")}
    try:
        import pandas as pd

        table = pd.DataFrame(table)
    except ImportError:
        pass
    out["table"] = table
    return out
