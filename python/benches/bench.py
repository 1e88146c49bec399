"""Side by side, one thread each: environment steps per second through gymnasium's API for
metastep's CartPole and gymnasium's own, and the FQI fit from Python against the Rust
`fqi_csv` example on the same tuples (the binding's overhead).

    python python/benches/bench.py --fqi-csv target/release/examples/fqi_csv
"""

import argparse
import json
import os
import subprocess
import tempfile
import time

import gymnasium as gym
import numpy as np

import metastep


def steps_per_second(env_id, steps, seed=0):
    env = gym.make(env_id)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 2, steps)
    t = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(int(a))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t)


def vector_steps_per_second(make, num_envs, steps, seed=0):
    vec = make(num_envs)
    vec.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 2, (steps // num_envs, num_envs))
    t = time.perf_counter()
    for a in actions:
        vec.step(a)
    return actions.size / (time.perf_counter() - t)


def fqi_side_by_side(fqi_csv, n=20000, dim=14, trees=50):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, dim))
    h = rng.uniform(0, 8, n)
    x_next = x + 0.1 * rng.normal(size=(n, dim))
    reward = -((h - 4 - x[:, 0]) ** 2) + rng.normal(size=n)
    episode = np.arange(n, dtype=np.uint64) // 10
    t = time.perf_counter()
    metastep.FqiModel.fit(x, h, x_next, reward, episode, iterations=5, n_trees=trees, h_max=8.0)
    python_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "t.csv")
        cols = np.column_stack([episode.astype(np.float64), x, h, reward, x_next])
        header = ["episode", *[f"x{i}" for i in range(dim)], "h", "L", *[f"xn{i}" for i in range(dim)]]
        np.savetxt(path, cols, delimiter=",", header=",".join(header), comments="", fmt="%.17g")
        out = subprocess.run(
            [fqi_csv, "--data", path, "--iterations", "5", "--trees", str(trees), "--h-max", "8",
             "--out", os.path.join(d, "v.csv"), "--threads", "1"],
            check=True, capture_output=True, text=True,
        )
        rust_s = json.loads(out.stdout)["seconds"]
    return python_s, rust_s


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--fqi-csv", required=True)
    args = p.parse_args()
    os.environ.setdefault("RAYON_NUM_THREADS", "1")
    ours = steps_per_second("metastep/CartPole-v0", args.steps)
    theirs = steps_per_second("CartPole-v1", args.steps)
    print(f"gymnasium.make('metastep/CartPole-v0'): {ours:,.0f} steps/s; gymnasium CartPole-v1: {theirs:,.0f} steps/s")
    for n in (16, 256):
        ours = vector_steps_per_second(lambda k: metastep.ContextualVectorEnv("cartpole", k), n, args.steps * 4)
        theirs = vector_steps_per_second(
            lambda k: gym.make_vec("CartPole-v1", k, vectorization_mode="vector_entry_point"), n, args.steps * 4
        )
        print(f"{n} environments: metastep.ContextualVectorEnv {ours:,.0f} steps/s; gymnasium make_vec(vector_entry_point) {theirs:,.0f} steps/s")
    python_s, rust_s = fqi_side_by_side(args.fqi_csv)
    print(f"FQI fit, 20 000 tuples, 5 iterations, 50 trees, 1 thread: from Python {python_s:.2f} s, Rust example {rust_s:.2f} s")


if __name__ == "__main__":
    main()
