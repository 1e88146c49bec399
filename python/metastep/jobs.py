"""Multi-process jobs from Python: ``metastep.run`` starts the ``metastep`` binary and
returns the run (or experiment) folder, whose files it reads into tables."""

import csv
import json
import os
import pathlib
import re
import shutil
import subprocess

import numpy as np

from . import _native


def _table(path):
    """A CSV as a pandas DataFrame when pandas is installed, else a dict of numpy columns
    (numbers where a whole column is numeric)."""
    try:
        import pandas as pd

        return pd.read_csv(path)
    except ImportError:
        pass
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    table = {}
    for k, name in enumerate(header):
        column = [r[k] if k < len(r) else "" for r in body]
        try:
            table[name] = np.array([float(v) if v != "" else np.nan for v in column])
        except ValueError:
            table[name] = np.array(column, dtype=object)
    return table


class Run:
    """A run folder: its summary, scores, metrics, tuples and models."""

    def __init__(self, path):
        self.path = pathlib.Path(path)

    def __repr__(self):
        return f"Run({str(self.path)!r})"

    def summary(self):
        """``summary.json``: what the run counted (tuples sent, acknowledged, accepted, …)."""
        return json.loads((self.path / "summary.json").read_text())

    def scores(self):
        """``scores.csv``: mean and final J of every model version and baseline."""
        return _table(self.path / "scores.csv")

    def metrics(self):
        """``metrics.csv``: every process's scalars over time, in long form."""
        return _table(self.path / "metrics.csv")

    def tuples(self):
        """The tuples the learner logged, as numpy columns."""
        return _native.read_tuples(self.path)

    def model(self, version=None):
        """Model ``version`` (default the newest)."""
        return _native.load_model(self.path, version)


def _binary(binary):
    exe = binary or os.environ.get("METASTEP_BIN") or shutil.which("metastep")
    if not exe:
        raise FileNotFoundError(
            "no metastep binary: pass binary=..., set METASTEP_BIN, or put it on PATH "
            "(cargo install --path . in the project)"
        )
    return exe


def run(*, env=None, preset=None, config=None, samplers=None, seed=None, meta_episodes=None,
        seeds=None, rule=None, out="runs", binary=None, args=()):
    """Runs ``metastep run`` with these settings (``None``: the binary's default) and waits
    for it; returns the :class:`Run` of its folder (for an experiment, ``--seeds``, a
    preset or ``rule="pretrained"``, the experiment folder's path as a :class:`Run`).
    ``rule="pretrained"`` scores the rule shipped with metastep, meta-trained once on the
    cross-task suite, beside every baseline with no meta-training on the task. A failed
    job raises ``RuntimeError`` with what it printed."""
    cmd = [_binary(binary), "run", "--out", str(out)]
    for flag, value in [("--env", env), ("--preset", preset), ("--config", config),
                        ("--samplers", samplers), ("--seed", seed),
                        ("--meta-episodes", meta_episodes), ("--seeds", seeds),
                        ("--rule", rule)]:
        if value is not None:
            cmd += [flag, str(value)]
    cmd += [str(a) for a in args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-10:])
        raise RuntimeError(f"metastep run exited with {done.returncode}:\n{tail}")
    found = re.findall(r"^metastep: (?:run|experiment) folder (\S+)", done.stderr, re.M)
    if not found:
        raise RuntimeError(f"metastep run named no folder:\n{done.stderr}")
    return Run(found[0])
