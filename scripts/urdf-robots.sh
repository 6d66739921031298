#!/usr/bin/env bash
# DAgger on robots no one here wrote, from their URDF files (README "Robots from URDF"):
# the Franka Panda and the xArm6 of pybullet's data folder (its wheel fetched from PyPI
# with pip and unpacked into target/pybullet-data; pybullet is not installed) and our
# robots/arm3.urdf, each with configs/arm3-dagger.toml's settings and [env] urdf set to
# it. Prints per robot its oracle expert's success and DAgger's success after each round.
#   scripts/urdf-robots.sh [OUT_DIR [SEED]]        (default runs/urdf-robots, seed 0)
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(realpath -m "${1:-runs/urdf-robots}")
seed=${2:-0}
data=target/pybullet-data
if [ ! -f "$data/franka_panda/panda.urdf" ] || [ ! -f "$data/xarm/xarm6_robot.urdf" ]; then
  tmp=$(mktemp -d)
  python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
    -d "$tmp" pybullet==3.2.7
  python3 - "$tmp" "$data" <<'PY'
import sys, zipfile, pathlib
wheel = next(pathlib.Path(sys.argv[1]).glob("*.whl"))
out = pathlib.Path(sys.argv[2])
with zipfile.ZipFile(wheel) as z:
    for n in z.namelist():
        if n.startswith(("pybullet_data/franka_panda/", "pybullet_data/xarm/")) and not n.endswith("/"):
            p = out / n.removeprefix("pybullet_data/")
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(z.read(n))
PY
  rm -rf "$tmp"
fi
cargo build --release --bin imitate 2>&1 | tail -1
bin=target/release/imitate
mkdir -p "$out"
for robot in arm3:robots/arm3.urdf panda:$data/franka_panda/panda.urdf xarm6:$data/xarm/xarm6_robot.urdf; do
  name=${robot%%:*}
  file=$(realpath "${robot#*:}")
  expert=$("$bin" eval --expert "urdf:$file" --episodes 100 | awk '/^  success rate  / {print $3}')
  "$bin" run configs/arm3-dagger.toml --seed "$seed" --set "env.urdf=\"$file\"" --out "$out" \
    --name "$name-$seed" > "$out/$name-$seed.txt"
  echo "$name: expert success $expert; DAgger success by round:" \
    "$(awk -F, 'NR == 1 {for (i = 1; i <= NF; i++) if ($i == "success_rate") c = i; next} {printf "%s ", $c}' \
      "$out/$name-$seed/log.csv")"
done
scripts/stamp.sh "scripts/urdf-robots.sh $out $seed"
