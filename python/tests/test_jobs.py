"""metastep.run: a multi-process job from Python, its folder read back."""

import json

import numpy as np
import pytest

import metastep


def test_a_job_from_python_returns_its_folder_and_its_tables(metastep_bin, tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(
        'env = "minigolf"\n[npg]\nbatch_size = 5\n[data]\nmeta_horizon = 3\n'
        "[fqi]\niterations = 2\n[fqi.trees]\nn_trees = 5\n[eval]\ncontexts = 2\nmeta_horizon = 3\n"
    )
    run = metastep.run(config=config, samplers=2, meta_episodes=10, out=tmp_path / "runs",
                       binary=metastep_bin)
    assert run.path.parent == tmp_path / "runs"
    s = run.summary()
    assert s["tuples_sent"] == s["tuples_acked"] == s["learner"]["tuples_accepted"] == 30
    scores = run.scores()
    methods = list(scores["method"])
    assert "fixed(1)" in methods and "fqi" in methods, methods
    assert np.all(np.isfinite(np.asarray(scores["mean_j"], dtype=float)))
    metrics = run.metrics()
    assert len(metrics["value"]) > 0
    assert run.tuples()["x"].shape == (30, run.model().meta_state_dim)


def test_the_shipped_rule_is_scored_with_no_meta_training(metastep_bin, tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(
        'env = "nav2d"\n[npg]\nbatch_size = 5\n[eval]\ncontexts = 2\nvalidation_contexts = 2\n'
        "meta_horizon = 3\nfixed_alphas = [2.0]\ntrust_region_deltas = [0.01]\n"
        "hoof_kl_bounds = [1.0]\nline_search_deltas = [0.01]\nkl_targets = [0.01]\n"
    )
    run = metastep.run(config=config, rule="pretrained", seeds=2, out=tmp_path / "runs",
                       binary=metastep_bin)
    info = json.loads((run.path / "experiment.json").read_text())
    assert info["pretrained"]["name"] == "suite" and info["runs"] == []
    rows = (run.path / "summary.csv").read_text().splitlines()
    methods = [r.split(",")[0] for r in rows[1:]]
    assert methods[0] == "pretrained" and "default:kl(0.01)" in methods, methods
    with pytest.raises(RuntimeError, match="possible values"):
        metastep.run(env="nav2d", rule="meta", out=tmp_path, binary=metastep_bin)


def test_a_job_that_fails_says_why(metastep_bin, tmp_path, monkeypatch):
    with pytest.raises(RuntimeError, match="possible values"):
        metastep.run(env="pong", out=tmp_path, binary=metastep_bin)
    monkeypatch.delenv("METASTEP_BIN", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="METASTEP_BIN"):
        metastep.run(env="nav2d")
