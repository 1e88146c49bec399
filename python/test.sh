#!/usr/bin/env bash
# Builds the Python package into a fresh virtual environment (maturin, numpy, gymnasium and
# pytest from pip) and runs its tests, on the newest gymnasium and then on the lowest the
# package declares (0.29, with the numpy 1.x it was made for). The build shares the
# workspace's target folder, so what `cargo test --workspace` compiled is not compiled
# again; the tests call the `metastep` binary and the `fqi_csv` example of that build (and
# build them if missing).
set -euo pipefail
cd "$(dirname "$0")"
venv=../target/python-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check maturin pytest numpy gymnasium
source "$venv/bin/activate"
CARGO_TARGET_DIR=../target maturin develop --quiet
echo "python/test.sh: gymnasium $(python -c 'import gymnasium; print(gymnasium.__version__)')"
python -m pytest -q -p no:cacheprovider tests
pip install --quiet --disable-pip-version-check "gymnasium==0.29.1" "numpy<2"
echo "python/test.sh: gymnasium $(python -c 'import gymnasium; print(gymnasium.__version__)')"
python -m pytest -q -p no:cacheprovider tests
