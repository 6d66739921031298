# Sourced by scripts/mujoco-*.sh (from the repository root, after OUT_DIR is set as $out):
# the interpreter the seeds' MuJoCo experiments run in, `imitate` calling its package's
# command, and an empty $out/table.txt. The interpreter is $IMITATE_PYTHON if set (it must
# have the package and gymnasium[mujoco]), else target/mujoco-venv, made here with
# python/ci-requirements.txt and the package built by `maturin develop --release`.
if [ -n "${IMITATE_PYTHON:-}" ]; then
    py=$IMITATE_PYTHON
else
    venv=$(realpath -m target/mujoco-venv)
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r python/ci-requirements.txt
    (cd python && VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" maturin develop --release --quiet)
    py=$venv/bin/python
fi
imitate() { "$py" -m imitate "$@"; }
mkdir -p "$out"
table="$out/table.txt"
: > "$table"
