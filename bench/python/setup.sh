#!/usr/bin/env bash
# Creates the Python venv that `imitate bench --python VENV` runs bench/python/peers.py in.
#   usage: bench/python/setup.sh VENV_DIR
# Pinned versions from PyPI. torch from PyPI is the CUDA build: it pulls several GB of
# nvidia-* wheels even though the benchmark only uses the CPU. Idempotent: when VENV_DIR
# already holds exactly these versions it does nothing.
set -euo pipefail

if [ $# -ne 1 ]; then
    echo "usage: $0 VENV_DIR" >&2
    exit 2
fi
venv=$1
pins=(
    "torch==2.15.0"
    "gymnasium[mujoco]==1.4.0"
    "mujoco==4.2.0"   # the version python/ci-requirements.txt pins: python/test.sh VENV runs here too
    "gymnasium-robotics==1.4.2"
    "numpy==2.4.6"
    "stable-baselines3==2.9.2"
    # LeRobot's dataset reader and writer without the rest of lerobot (whose 0.4 pins
    # torch below 2.11): python/tests/test_lerobot.py and `imitate export lerobot`.
    "lerobot-dataset==0.4.4"
    "torchvision==0.29.2"
)

# Prints nothing and exits 0 when every pin is installed at its version.
check='
import sys
from importlib.metadata import version, PackageNotFoundError
bad = []
for pin in sys.argv[1:]:
    name, want = pin.split("==")
    name = name.split("[")[0]
    try:
        have = version(name)
    except PackageNotFoundError:
        have = "missing"
    if have != want:
        bad.append(f"{name} {have} (want {want})")
print("; ".join(bad))
sys.exit(1 if bad else 0)
'

if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "$check" "${pins[@]}" >/dev/null 2>&1; then
    echo "setup.sh: $venv already has ${pins[*]}; nothing to do"
    exit 0
fi

need_gb=12
avail_gb=$(df -Pk "$(dirname "$(realpath -m "$venv")")" | awk 'NR==2 {print int($4 / 1048576)}')
if [ "$avail_gb" -lt "$need_gb" ]; then
    echo "setup.sh: only ${avail_gb} GiB free near $venv; torch with its CUDA wheels needs about ${need_gb} GiB" >&2
    exit 1
fi

if [ ! -x "$venv/bin/python" ]; then
    echo "setup.sh: creating venv at $venv with $(/usr/bin/env python3 --version)"
    /usr/bin/env python3 -m venv "$venv"
fi
echo "setup.sh: installing ${pins[*]} (torch brings large CUDA wheels; this takes minutes)"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${pins[@]}"

if ! "$venv/bin/python" -c "$check" "${pins[@]}"; then
    echo "setup.sh: versions above do not match the pins after install" >&2
    exit 1
fi
echo "setup.sh: done; run $venv/bin/python bench/python/peers.py"
