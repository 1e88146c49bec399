"""The thesis's next step, at a budget two cores afford: Meta-World ML1 `reach-v3`, goal
positions as contexts, metastep's linear-Gaussian NPG with the learned step size against
fixed steps, the trust region and HOOF.

    pip install metaworld matplotlib packaging   # MuJoCo comes with metaworld
    MUJOCO_GL=egl python python/examples/metaworld_reach.py --out docs/results/metaworld

(metaworld needs `packaging` too, which it does not declare.)

Writes `table.csv`, `curves.csv` and `curves.png` to `--out`. A linear policy on the 39-D
observation (160 parameters) with episodes cut to 50 of the task's 500 steps: it says how far
this step-size method gets where the thesis proposed to take it next, not what Meta-World
policies reach.
"""

import argparse
import csv
import os
import time

import metaworld
import numpy as np

import metastep

TASK = "reach-v3"
# Where the object sits: away from every goal, as reach-v3's reset needs 0.15 between them.
OBJECT = np.array([0.0, 0.6, 0.02])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="metaworld")
    p.add_argument("--meta-episodes", type=int, default=80)
    p.add_argument("--h-max", type=float, default=16.0)
    p.add_argument("--horizon", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    ml1 = metaworld.ML1(TASK, seed=args.seed)
    env_class = ml1.train_classes[TASK]

    def make_env():
        env = env_class()
        env.set_task(ml1.train_tasks[0])
        return env

    def set_goal(env, goal):
        env._last_rand_vec = np.concatenate([OBJECT, goal])
        env._freeze_rand_vec = True

    goals = make_env().goal_space
    started = time.time()
    out = metastep.learn_step_size(
        make_env, set_goal, goals.low, goals.high, horizon=args.horizon, discount=0.99,
        h_max=args.h_max, sigma=0.3, meta_episodes=args.meta_episodes, meta_horizon=5, batch_size=5,
        iterations=5, n_trees=50, contexts=4, eval_meta_horizon=5, score_batch=5,
        fixed_alphas=[args.h_max / 8, args.h_max / 4, args.h_max / 2, args.h_max], trust_region_deltas=(0.01,), hoof_kl_bounds=(0.1,),
        seed=args.seed,
    )
    seconds = time.time() - started
    os.makedirs(args.out, exist_ok=True)
    table = out["table"]
    methods, mean_j = list(table["method"]), list(np.asarray(table["mean_j"]))
    with open(os.path.join(args.out, "table.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "mean_j"])
        w.writerows(zip(methods, [repr(float(j)) for j in mean_j]))
    with open(os.path.join(args.out, "curves.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", *[f"j{t}" for t in range(len(next(iter(out["curves"].values()))))]])
        for m, c in out["curves"].items():
            w.writerow([m, *[repr(float(v)) for v in c]])
    for m, j in zip(methods, mean_j):
        print(f"{m:>12}  {j:10.3f}")
    print(f"{out['tuples']} tuples, {out['failed_episodes']} failed meta-episodes, {seconds:.0f} s")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    for m, c in out["curves"].items():
        plt.plot(c, label=m, linewidth=2.5 if m.startswith("fqi") else 1)
    plt.xlabel("meta-step t")
    plt.ylabel(f"mean J (first {args.horizon} steps) on held-out goals")
    plt.title(f"Meta-World {TASK}, linear policy")
    plt.legend()
    plt.savefig(os.path.join(args.out, "curves.png"), dpi=110)


if __name__ == "__main__":
    main()
