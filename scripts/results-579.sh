#!/usr/bin/env bash
# The README's imitation tables (579's reacher and mazes, pusher, the fork's policy
# families, umaze's): every config run for seeds 0-2, each final policy evaluated on 100
# episodes. Writes OUT_DIR/table.txt ("config seed success loose_success final_distance"
# per run) and prints the README's Markdown tables, stamped with the commit, the CPU, the
# date and this command. About 25 minutes on 2 cores.
#   scripts/results-579.sh [OUT_DIR]        (default runs/results-579)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/results-579}
cargo build --release --bin imitate
bin=target/release/imitate
mkdir -p "$out"
table="$out/table.txt"
: > "$table"
configs=(
  reacher-dagger reacher-bc-matched reacher-bc
  pointmaze-umaze-dagger pointmaze-umaze-bc-matched pointmaze-umaze-bc
  pointmaze-medium-dagger pointmaze-medium-bc-matched pointmaze-medium-bc
  pusher-dagger pusher-bc-matched pusher-bc pusher-bc-large
  pointmaze-fork-gaussian-bc pointmaze-fork-autoregressive-bc pointmaze-fork-diffusion-bc
  pointmaze-umaze-autoregressive-bc pointmaze-umaze-diffusion-bc
)
for c in "${configs[@]}"; do
  for s in 0 1 2; do
    "$bin" run "configs/$c.toml" --seed "$s" --out "$out" --name "$c-$s" > /dev/null
    "$bin" eval "$out/$c-$s/policy.safetensors" --episodes 100 | awk -v c="$c" -v s="$s" '
      /^  success rate  / {r = $3}
      /^  success rate \(loose\)/ {l = $4}
      /^  final distance to goal/ {d = $5}
      END {print c, s, r, l, d}' | tee -a "$table"
  done
done

# "seed-0 value (min-max over the seeds)" of column `col` for config `c`.
cell() {
  awk -v c="$1" -v col="$2" -v fmt="$3" '
    $1 == c {v[$2] = $col; if (n++ == 0 || $col < lo) lo = $col; if ($col > hi) hi = $col}
    END {
      if (lo == hi) printf fmt " (all)", v[0];
      else printf fmt " (" fmt "-" fmt ")", v[0], lo, hi
    }' "$table"
}
echo
scripts/stamp.sh "scripts/results-579.sh $out"
echo
echo "| run | success at 0.02 m | at 0.1 m |"
echo "|---|---|---|"
for c in reacher-dagger reacher-bc-matched reacher-bc; do
  echo "| \`$c.toml\` | $(cell "$c" 3 %.2f) | $(cell "$c" 4 %.2f) |"
done
echo
echo "| run | success (seed 0, range over seeds 0-2) | final distance |"
echo "|---|---|---|"
for c in pointmaze-umaze-dagger pointmaze-umaze-bc-matched pointmaze-umaze-bc \
  pointmaze-medium-dagger pointmaze-medium-bc-matched pointmaze-medium-bc \
  pusher-dagger pusher-bc-matched pusher-bc pusher-bc-large \
  pointmaze-fork-gaussian-bc pointmaze-fork-autoregressive-bc pointmaze-fork-diffusion-bc \
  pointmaze-umaze-autoregressive-bc pointmaze-umaze-diffusion-bc; do
  echo "| \`$c\` | $(cell "$c" 3 %.2f) | $(cell "$c" 5 %.3f) |"
done
