"""FqiModel from numpy: the Rust fit to the bit, files round-trip, bad input refused."""

import subprocess

import numpy as np
import pytest

import metastep


def tuples(n=400, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dim))
    h = rng.uniform(0, 2, n)
    x_next = x + 0.1 * rng.normal(size=(n, dim))
    reward = -((h - 1.0 - 0.3 * x[:, 0]) ** 2) + 0.05 * rng.normal(size=n)
    episode = np.arange(n, dtype=np.uint64) // 10
    return x, h, x_next, reward, episode


def write_csv(path, x, h, x_next, reward, episode):
    d = x.shape[1]
    header = ["episode", *[f"x{i}" for i in range(d)], "h", "L", *[f"xn{i}" for i in range(d)]]
    rows = np.column_stack([episode.astype(np.float64), x, h, reward, x_next])
    with open(path, "w") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(",".join(repr(float(v)) for v in r) + "\n")


def test_a_fit_from_python_is_the_rust_fit_on_the_same_tuples_and_seed(tmp_path, fqi_csv_bin):
    x, h, x_next, reward, episode = tuples()
    model = metastep.FqiModel.fit(
        x, h, x_next, reward, episode, iterations=3, n_trees=20, min_samples_split=0.02,
        lam=0.75, gamma=0.9, h_max=2.0, seed=11,
    )
    write_csv(tmp_path / "t.csv", x, h, x_next, reward, episode)
    subprocess.run(
        [str(fqi_csv_bin), "--data", str(tmp_path / "t.csv"), "--iterations", "3", "--trees", "20",
         "--min-split", "0.02", "--lam", "0.75", "--gamma", "0.9", "--h-max", "2", "--seed", "11",
         "--out", str(tmp_path / "v.csv")],
        check=True, capture_output=True,
    )
    rust = np.array([float(v) for v in (tmp_path / "v.csv").read_text().split()])
    assert np.array_equal(model.values(x), rust)


def test_the_greedy_step_is_the_max_of_q_and_a_saved_model_loads_the_same(tmp_path):
    x, h, x_next, reward, episode = tuples(seed=1)
    model = metastep.FqiModel.fit(x, h, x_next, reward, episode, iterations=2, n_trees=10, h_max=2.0)
    g = model.greedy_h(x[:20])
    assert np.all((g >= 0) & (g <= 2.0))
    grid = np.linspace(0, 2, 201)
    for i in range(5):
        q = model.q(np.repeat(x[i : i + 1], grid.size, axis=0), grid)
        at_g = model.q(x[i : i + 1], g[i : i + 1])[0]
        assert at_g >= q.max() - 1e-12
    model.save(tmp_path / "m.bin")
    again = metastep.FqiModel.load(tmp_path / "m.bin")
    assert np.array_equal(again.greedy_h(x), model.greedy_h(x))
    assert again.feature_importances().shape == (x.shape[1] + 1,)


def test_bad_input_is_a_python_error_naming_it(tmp_path):
    x, h, x_next, reward, episode = tuples(n=50)
    with pytest.raises(ValueError, match="rows"):
        metastep.FqiModel.fit(x, h[:10], x_next, reward)
    bad = reward.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="meta reward"):
        metastep.FqiModel.fit(x, h, x_next, bad)
    with pytest.raises(ValueError, match="iterations"):
        metastep.FqiModel.fit(x, h, x_next, reward, iterations=0)
    with pytest.raises(ValueError, match="max_features"):
        metastep.FqiModel.fit(x, h, x_next, reward, max_features=0)
    with pytest.raises(ValueError, match="target"):
        metastep.FqiModel.fit(x, h, x_next, reward, target="sarsa")
    model = metastep.FqiModel.fit(x, h, x_next, reward, iterations=1, n_trees=3)
    with pytest.raises(ValueError, match="x has 2 columns, the model's meta state 3"):
        model.greedy_h(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"x\[1, 0\] is not finite"):
        model.greedy_h(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="iteration 5"):
        model.greedy_h(x, 5)
    with pytest.raises(ValueError, match=r"x must be 2-dimensional, got shape \(3,\)"):
        model.greedy_h(np.zeros(3))
    (tmp_path / "junk.bin").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.bin"):
        metastep.FqiModel.load(tmp_path / "junk.bin")


def test_fit_takes_numpys_default_dtypes_and_lists_as_the_same_tuples():
    x, h, x_next, reward, episode = tuples()
    settings = dict(iterations=2, n_trees=8, h_max=2.0, seed=3)
    want = metastep.FqiModel.fit(x, h, x_next, reward, episode, **settings)
    # Episodes as numpy's default int64 (`np.repeat(np.arange(40), 10)`), as int32, as
    # whole floats and as a list; every array as nested lists.
    for keys in [np.repeat(np.arange(40), 10), episode.astype(np.int32),
                 episode.astype(np.float64), episode.tolist()]:
        got = metastep.FqiModel.fit(x, h, x_next, reward, keys, **settings)
        assert np.array_equal(got.values(x), want.values(x))
    got = metastep.FqiModel.fit(x.tolist(), h.tolist(), x_next.tolist(), reward.tolist(),
                                episode.tolist(), **settings)
    assert np.array_equal(got.values(x.tolist()), want.values(x))
    assert np.array_equal(got.greedy_h(x[:5].tolist()), want.greedy_h(x[:5]))


def test_arrays_that_cannot_be_read_are_value_errors_naming_the_argument():
    x, h, x_next, reward, episode = tuples()
    fit = metastep.FqiModel.fit
    with pytest.raises(ValueError, match=r"episode\[0\] is 0.5, not a whole number"):
        fit(x, h, x_next, reward, episode + 0.5)
    with pytest.raises(ValueError, match=r"episode\[0\] is -1"):
        fit(x, h, x_next, reward, episode.astype(np.int64) - 1)
    with pytest.raises(ValueError, match="x: cannot be read as an array of numbers"):
        fit([["a", "b", "c"]] * len(h), h, x_next, reward, episode)
    with pytest.raises(ValueError, match="h must be 1-dimensional"):
        fit(x, h.reshape(-1, 1), x_next, reward, episode)
    with pytest.raises(ValueError, match="x_next must be 2-dimensional"):
        fit(x, h, x_next[:, 0], reward, episode)
