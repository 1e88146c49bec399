"""The learned step size on a gymnasium task defined here: a contextual point mass.

    python python/examples/point_mass.py [--out point_mass.png]

A point on a line is pushed toward a goal g (the context, in [-2, 2]); metastep runs its
NPG on it, learns a step-size rule with FQI, and scores it against fixed steps, the trust
region and HOOF on held-out goals. Prints the table; with matplotlib installed, plots the
curves.
"""

import argparse

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import metastep


class PointMass(gym.Env):
    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.goal, self.x = 0.0, np.zeros(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 1)
        return self.x.copy(), {}

    def step(self, action):
        self.x = np.clip(self.x + np.clip(action, -0.2, 0.2), -3, 3)
        return self.x.copy(), float(-((self.x[0] - self.goal) ** 2)), False, False, {}


def set_goal(env, context):
    env.goal = float(context[0])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="point_mass.png")
    parser.add_argument("--meta-episodes", type=int, default=200)
    args = parser.parse_args()
    out = metastep.learn_step_size(
        PointMass, set_goal, [-2.0], [2.0], horizon=10, discount=1.0, h_max=2.0,
        meta_episodes=args.meta_episodes, meta_horizon=10, batch_size=20, contexts=10,
        eval_meta_horizon=10, fixed_alphas=[0.1, 0.5, 1.0, 2.0],
    )
    print(out["table"])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: no plot)")
        return
    for method, curve in out["curves"].items():
        plt.plot(curve, label=method, linewidth=2.5 if method.startswith("fqi") else 1)
    plt.xlabel("meta-step t")
    plt.ylabel("mean J on held-out goals")
    plt.legend()
    plt.savefig(args.out, dpi=120)
    print(f"plot: {args.out}")


if __name__ == "__main__":
    main()
