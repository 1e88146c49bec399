"""Where the project's Rust binaries are: the tests compare the package with them."""

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _binary(path, build):
    exe = ROOT / "target" / "debug" / path
    if not exe.exists():
        subprocess.run(["cargo", "build", "-q", *build], cwd=ROOT, check=True)
    return exe


@pytest.fixture(scope="session")
def metastep_bin():
    """The `metastep` launcher (built in the dev profile if it is not there)."""
    return os.environ.get("METASTEP_BIN") or _binary("metastep", ["--bin", "metastep"])


@pytest.fixture(scope="session")
def fqi_csv_bin():
    """The method's `fqi_csv` example: a Rust fit on a tuples CSV."""
    return _binary("examples/fqi_csv", ["-p", "metastep-method", "--example", "fqi_csv"])
