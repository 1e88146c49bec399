"""The method on a gymnasium task written here: a contextual point mass."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import metastep


class PointMass(gym.Env):
    """A point on a line pushed toward a goal g (the context); reward −(x − g)²."""

    def __init__(self, fail_at=None):
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.goal, self.x, self.fail_at, self.steps = 0.0, np.zeros(1), fail_at, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 1)
        return self.x.copy(), {}

    def step(self, action):
        self.steps += 1
        if self.fail_at is not None and self.steps >= self.fail_at:
            raise RuntimeError("the simulator fell over")
        self.x = np.clip(self.x + np.clip(action, -0.2, 0.2), -3, 3)
        return self.x.copy(), float(-((self.x[0] - self.goal) ** 2)), False, False, {}


def set_goal(env, context):
    env.goal = float(context[0])


def learn(**kw):
    return metastep.learn_step_size(
        PointMass, set_goal, [-2.0], [2.0], horizon=10, discount=1.0, h_max=2.0,
        meta_episodes=60, meta_horizon=6, batch_size=10, iterations=3, n_trees=20,
        contexts=6, eval_meta_horizon=6, score_batch=10, fixed_alphas=[0.01, 0.5, 2.0], **kw,
    )


def test_the_learned_rule_beats_the_worst_fixed_step_on_held_out_contexts():
    out = learn()
    table = out["table"]
    method = list(table["method"])
    mean_j = dict(zip(method, np.asarray(table["mean_j"])))
    assert out["tuples"] == 60 * 6 and out["failed_episodes"] == 0
    learned = [m for m in method if m.startswith("fqi")]
    assert len(learned) == 1
    fixed = [mean_j[m] for m in method if m.startswith("fixed")]
    assert mean_j[learned[0]] > min(fixed), mean_j
    assert set(out["curves"]) == set(method)
    # Every baseline family of the method, as the experiments score them.
    for family in ("fixed(", "2/t", "kl(", "ls(", "kl-adaptive(", "hoof("):
        assert any(m.startswith(family) for m in method), (family, method)
    assert out["model"].greedy_h(np.zeros((1, out["model"].meta_state_dim))).shape == (1,)
    # Common random numbers: the same seed is the same result.
    again = learn()
    assert np.array_equal(np.asarray(again["table"]["mean_j"]), np.asarray(table["mean_j"]))


def test_the_shipped_rule_is_scored_on_a_users_task_with_no_meta_training():
    out = learn(rule="pretrained")
    method = list(out["table"]["method"])
    assert method[-1] == "pretrained" and out["tuples"] == 0, method
    assert any(m.startswith("kl(") for m in method), method
    mean_j = np.asarray(out["table"]["mean_j"])
    assert np.all(np.isfinite(mean_j))
    curve = out["curves"]["pretrained"]
    assert curve.shape == (7,) and np.all(np.isfinite(curve))
    # The shipped model reads the task-free meta state, whatever the task's dimensions.
    assert out["model"].meta_state_dim == metastep.load_pretrained().meta_state_dim
    with pytest.raises(ValueError, match="rule"):
        learn(rule="tuned")


def test_an_environment_whose_step_raises_is_a_python_exception():
    with pytest.raises(RuntimeError, match="fell over"):
        metastep.learn_step_size(
            lambda: PointMass(fail_at=25), set_goal, [-2.0], [2.0], horizon=10,
            meta_episodes=4, meta_horizon=2, batch_size=3, iterations=1, n_trees=2, contexts=2,
            eval_meta_horizon=2, score_batch=3,
        )


def test_spaces_no_linear_policy_fits_are_refused():
    class Image(PointMass):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 1, (2, 2), np.float64)

    with pytest.raises(ValueError, match="1-D Box"):
        metastep.learn_step_size(Image, set_goal, [-1.0], [1.0], horizon=5)

    class ThreeActions(PointMass):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Discrete(3)

    with pytest.raises(ValueError, match="2 actions"):
        metastep.learn_step_size(ThreeActions, set_goal, [-1.0], [1.0], horizon=5)
    with pytest.raises(ValueError, match="not finite"):
        metastep.learn_step_size(PointMass, set_goal, [np.nan], [1.0], horizon=5)


def test_a_baseline_setting_out_of_range_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="eval.line_search_deltas"):
        learn(line_search_deltas=[-0.1])
    with pytest.raises(ValueError, match="eval.kl_targets"):
        learn(kl_targets=[float("nan")])


def test_the_meta_state_carries_what_is_asked_and_refuses_a_bad_step():
    plain = learn()["model"].meta_state_dim
    out = learn(importance_steps=[0.5, 2.0], progress_features=True)
    # Two features per importance step, three progress features.
    assert out["model"].meta_state_dim == plain + 2 * 2 + 3
    assert out["failed_episodes"] == 0
    with pytest.raises(ValueError, match="meta.importance_steps"):
        learn(importance_steps=[-1.0])


def test_a_model_that_reads_the_meta_step_steers_a_loop_that_says_its_update():
    plain = learn()["model"].meta_state_dim
    model = learn(meta_step_feature=True)["model"]
    assert model.meta_state_dim == plain + 1
    controller = metastep.StepSizeController(model)
    theta, grad, context = [0.1, -0.2], [0.5, 0.3], [1.0]
    x = controller.state(theta, grad, context, t=3)
    assert x.size == model.meta_state_dim and x[-1] == 3.0
    h = controller(theta, grad, context, t=3)
    assert h == float(model.greedy_h(x[None, :])[0])
    assert 0.0 <= h <= 2.0
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="t is the index"):
            controller(theta, grad, context, t=bad)
    # Without t the model's meta state is one feature short, and the call says so.
    with pytest.raises(ValueError, match="columns"):
        controller(theta, grad, context)
