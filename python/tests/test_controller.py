"""The controller against a job: the h the job's greedy samplers chose, from their meta states."""

import subprocess

import numpy as np

import metastep


def run_job(metastep_bin, tmp_path):
    config = tmp_path / "job.toml"
    config.write_text(
        'env = "nav2d"\n[npg]\nbatch_size = 5\n[data]\nmeta_horizon = 4\n'
        "[fqi]\niterations = 2\n[fqi.trees]\nn_trees = 5\n"
        "[eval]\ncontexts = 2\nmeta_horizon = 3\n"
        '[run]\nexplore = "epsilon-greedy:0"\nrounds = 2\n'
    )
    subprocess.run(
        [str(metastep_bin), "run", "--config", str(config), "--meta-episodes", "16",
         "--samplers", "2", "--out", str(tmp_path / "runs")],
        check=True, capture_output=True,
    )
    (run,) = (tmp_path / "runs").iterdir()
    return run


def test_the_controllers_h_is_the_greedy_h_the_job_stepped_with(metastep_bin, tmp_path):
    run = run_job(metastep_bin, tmp_path)
    t = metastep.read_tuples(run)
    greedy = t["model_version"] >= 0
    assert greedy.sum() > 0, "round 2 acts with round 1's model"
    n_params, context_dim = 6, 2  # nav2d: a 2x(2+1) linear policy, a 2-D goal
    for v in np.unique(t["model_version"][greedy]):
        controller = metastep.StepSizeController(metastep.load_model(run, int(v)))
        for i in np.flatnonzero(t["model_version"] == v):
            x = t["x"][i]
            theta, grad, context = x[:n_params], x[n_params : 2 * n_params], x[2 * n_params :]
            assert context.size == context_dim
            assert np.array_equal(controller.state(theta, grad, context), x)
            assert controller(theta, grad, context) == t["h"][i]
    newest = metastep.load_model(run)
    assert newest.version >= 1 and newest.meta_state_dim == 14
