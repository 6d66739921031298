#!/usr/bin/env bash
# Builds the Python package (python/) into a venv and runs its tests.
#   usage: python/test.sh [VENV_DIR]      (default: target/python-venv; the benchmark venv of
#   bench/python/setup.sh also runs test_sb3.py, which needs its torch and stable-baselines3)
# The venv gets python/ci-requirements.txt from PyPI (numpy, gymnasium with MuJoCo, pytest, maturin);
# `maturin develop` builds the native module in cargo's dev profile, reusing what `cargo
# test --workspace` built; test_urdf_robots.py fetches pybullet's wheel (about 100 MB, for
# its robots' URDF files only) into target/pybullet-data once. Needs python3 with venv
# and pip. Without it, or without PyPI, it says so and exits 0, unless
# IMITATE_PYTHON_TESTS=require (then 1): the Rust build and tests never need Python.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=$(realpath -m "${1:-target/python-venv}")
require=${IMITATE_PYTHON_TESTS:-auto}

skip() {
    echo "python/test.sh: SKIPPED the Python package's tests: $1" >&2
    if [ "$require" = require ]; then
        exit 1
    fi
    exit 0
}

command -v python3 >/dev/null || skip "no python3 on PATH"
python3 -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || skip "python3 is older than 3.11 or lacks venv/ensurepip ($(python3 --version 2>&1))"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv" || skip "python3 -m venv $venv failed"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r python/ci-requirements.txt \
    || skip "pip could not install python/ci-requirements.txt (no PyPI?)"
echo "python/test.sh: building the package into $venv ($("$venv/bin/python" --version))"
(cd python && VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" maturin develop --quiet)
"$venv/bin/python" -m pytest -q -n auto --dist loadfile python/tests \
    -W ignore::UserWarning:gymnasium.utils.env_checker
