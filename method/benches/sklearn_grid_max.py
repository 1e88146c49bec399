#!/usr/bin/env python3
"""scikit-learn's side of the max-over-h benchmark (criterion group `max_over_h`).

usage: python3 method/benches/sklearn_grid_max.py [--states 2000] [--grid 30] [--repeats 3] [--jobs 1]

Fits two ExtraTreesRegressor ensembles (100 trees, min split 0.01) on the two
halves, by meta-episode, of 20 000 synthetic meta-tuples (the generator of the criterion
bench: 14-dimensional meta states, h in [0, 8]), then times what FQI with a grid needs per
next state: predict Q1 and Q2 on `--grid` values of h and take max_h of
0.75*min + 0.25*max. Prints microseconds per state (the best of `--repeats`), to set beside
criterion's `max_over_h/exact_*` per-state times. `--jobs N` gives scikit-learn N threads
(`n_jobs`, for fitting and for the timed predictions), to set beside the criterion bench's
`..._2_threads` variant at N = 2.

Uses the Python environment of the project's shared benchmark scripts (numpy,
scikit-learn), creating it on first use.
"""
import argparse, os, subprocess, sys, time, venv

VENV = os.path.expanduser("~/.cache/metastep-bench-venv")


def ensure_env():
    py = os.path.join(VENV, "bin", "python")
    if sys.executable != py:
        if not os.path.exists(py):
            venv.create(VENV, with_pip=True)
            subprocess.check_call([py, "-m", "pip", "install", "-q", "numpy", "scikit-learn"])
        os.execv(py, [py] + sys.argv)


def synthetic(rng, rows, d=14, T=10):
    import numpy as np
    ep, xs, hs, ls = [], [], [], []
    for e in range(rows // T):
        x = rng.normal(0, 1, d)
        for _ in range(T):
            h = rng.uniform(0, 8)
            gain = h * np.tanh(x[0]) - 0.08 * h * h * (1 + x[1] ** 2) + rng.normal(0, 0.3)
            ep.append(e); xs.append(x); hs.append(h); ls.append(gain)
            x = x + 0.1 * h * rng.normal(0, 1, d) - 0.05 * h * x
    return np.array(ep), np.array(xs), np.array(hs), np.array(ls)


def main():
    ensure_env()
    import numpy as np
    from sklearn.ensemble import ExtraTreesRegressor

    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--grid", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=1)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    ep, x, h, L = synthetic(rng, 20_000)
    eps = rng.permutation(np.unique(ep))
    half = np.isin(ep, eps[: len(eps) // 2])
    inp = np.column_stack([x, h])
    models = [ExtraTreesRegressor(n_estimators=100, min_samples_split=0.01, n_jobs=a.jobs, random_state=j)
              .fit(inp[p], L[p]) for j, p in enumerate([half, ~half])]
    grid = np.linspace(0, 8, a.grid)
    states = x[: a.states]
    best = float("inf")
    for _ in range(a.repeats):
        t = time.perf_counter()
        rows = np.column_stack([np.repeat(states, len(grid), axis=0),
                                np.tile(grid, len(states))]).astype(np.float32)
        q = np.stack([m.predict(rows).reshape(len(states), len(grid)) for m in models])
        v = (0.75 * q.min(0) + 0.25 * q.max(0)).max(1)
        best = min(best, time.perf_counter() - t)
    print(f"scikit-learn grid of {a.grid}, {a.states} states, 2 x 100 trees, {a.jobs} thread(s): "
          f"{best / a.states * 1e6:.1f} us per state (mean V {v.mean():.4f})")


if __name__ == "__main__":
    main()
