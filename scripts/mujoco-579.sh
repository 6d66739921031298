#!/usr/bin/env bash
# 579 on the env it was run on: MuJoCo's Reacher-v5 (Gymnasium, hosted in Python in the
# actors). Trains the expert with our PPO through the service (configs/mujoco/
# reacher-v5-ppo-expert.toml, seed 0, 500k env steps), then DAgger, budget-matched BC and
# BC with 579's protocol (configs/mujoco/reacher-v5-*.toml, the rapier reacher's configs
# on Reacher-v5) for seeds 0-2, each final policy evaluated on 100 episodes, and prints
# the README's table (success within 0.02 and 0.1 at the last step, return). About 5
# minutes on 2 cores, plus the package's release build the first time.
#   scripts/mujoco-579.sh [OUT_DIR]          (default runs/mujoco-579)
# The interpreter: $IMITATE_PYTHON if set (it must have the package and gymnasium[mujoco]),
# else target/mujoco-venv, made here with python/ci-requirements.txt and the package
# built by `maturin develop --release`.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/mujoco-579}
. scripts/mujoco-python.sh   # $py, imitate(), an empty $table

# "config seed success loose_success return final_distance" of a checkpoint's 100 episodes.
evaluate() {
    imitate eval "$3" --episodes 100 | awk -v c="$1" -v s="$2" '
      /^  success rate  / {r = $3}
      /^  success rate \(loose\)/ {l = $4}
      /^  return, all episodes/ {g = $4}
      /^  final distance to goal/ {d = $5}
      END {print c, s, r, l, g, d}' | tee -a "$table"
}

expert=$out/reacher-v5-ppo-expert/policy.safetensors
# An expert run that did not finish (its policy.safetensors is written every round) is
# trained again.
if ! grep -qs '^run finished' "$out/expert.txt"; then
    rm -rf "$out/reacher-v5-ppo-expert"
    imitate run configs/mujoco/reacher-v5-ppo-expert.toml --out "$out" > "$out/expert.txt"
fi
tail -4 "$out/expert.txt"
evaluate expert 0 "$expert"
for c in reacher-v5-dagger reacher-v5-bc-matched reacher-v5-bc; do
    for s in 0 1 2; do
        rm -rf "$out/$c-$s"
        imitate run "configs/mujoco/$c.toml" --seed "$s" --out "$out" --name "$c-$s" \
            --expert "$expert" > /dev/null
        evaluate "$c" "$s" "$out/$c-$s/policy.safetensors"
    done
done

# "seed-0 value (min-max over the seeds)" of column `col` for config `c`.
cell() {
    awk -v c="$1" -v col="$2" -v fmt="$3" '
      $1 == c {v[$2] = $col; if (n == 0 || $col < lo) lo = $col; if (n == 0 || $col > hi) hi = $col; n++}
      END {
        if (n == 1) printf fmt, v[0];
        else if (lo == hi) printf fmt " (all)", v[0];
        else printf fmt " (" fmt " to " fmt ")", v[0], lo, hi
      }' "$table"
}
echo
scripts/stamp.sh "scripts/mujoco-579.sh $out"
echo
echo "| Reacher-v5 (MuJoCo) | success at 0.02 m | at 0.1 m | return |"
echo "|---|---|---|---|"
echo "| PPO expert (\`reacher-v5-ppo-expert.toml\`, seed 0) | $(cell expert 3 %.2f) | $(cell expert 4 %.2f) | $(cell expert 5 %.2f) |"
for c in reacher-v5-dagger reacher-v5-bc-matched reacher-v5-bc; do
    echo "| \`$c.toml\` | $(cell "$c" 3 %.2f) | $(cell "$c" 4 %.2f) | $(cell "$c" 5 %.2f) |"
done
