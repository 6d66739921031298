#!/usr/bin/env bash
# The 6.884 exercise's table on our pusher (README "PPO on pusher"): BC, then PPO from
# scratch, PPO fine-tuned from that BC policy and PPO fine-tuned with the joint BC loss,
# for seeds 0-2 (or the SEEDS given); prints "variant seed final-distance" over 100
# evaluation episodes, then per variant the mean ± std over the seeds and, for the two
# fine-tuned variants, the per-seed difference. About 2.5 minutes a seed on 2 cores.
#   scripts/pusher-6884.sh [OUT_DIR [SEED...]]        (default runs/pusher-6884, seeds 0 1 2)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/pusher-6884}
shift || true
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(0 1 2)
cargo build --release --bin imitate
bin=target/release/imitate
mkdir -p "$out"
table="$out/table.txt"
for s in "${seeds[@]}"; do
  "$bin" run configs/pusher-bc-large.toml --seed "$s" --out "$out" --name "bc-$s" > /dev/null
  "$bin" run configs/pusher-ppo.toml --seed "$s" --out "$out" --name "scratch-$s" > /dev/null
  "$bin" run configs/pusher-ppo.toml --seed "$s" --init-from "$out/bc-$s/policy.safetensors" \
    --out "$out" --name "ft-$s" > /dev/null
  "$bin" run configs/pusher-ppo-joint.toml --seed "$s" --init-from "$out/bc-$s/policy.safetensors" \
    --bc-dataset "$out/bc-$s" --out "$out" --name "joint-$s" > /dev/null
  for v in bc scratch ft joint; do
    d=$("$bin" eval "$out/$v-$s/policy.safetensors" --episodes 100 | awk '/final distance to goal/ {print $5}')
    echo "$v $s $d" | tee -a "$table"
  done
done
echo
scripts/stamp.sh "scripts/pusher-6884.sh $out ${seeds[*]}"
awk '{n[$1]++; s[$1] += $3; q[$1] += $3 * $3; v[$1, $2] = $3; seen[$2] = 1}
     END {
       for (k in n) {m = s[k] / n[k]; printf "%s: %.3f ± %.3f over %d seeds\n", k, m, sqrt(q[k] / n[k] - m * m), n[k]}
       for (x in seen) if ((("joint", x) in v) && (("ft", x) in v)) {d = v["joint", x] - v["ft", x]; c++; if (d < 0) w++; t += d}
       if (c) printf "joint - ft per seed: mean %.3f, joint lower on %d of %d seeds\n", t / c, w, c
     }' "$table" | sort
"$bin" plot "BC=$out/bc-0" "PPO scratch=$out/scratch-0" "PPO fine-tuned=$out/ft-0" \
  "PPO + 0.1 BC loss=$out/joint-0" --y final_distance_mean --out "$out/curves.svg" \
  --title "pusher, seed 0: final puck-goal distance (20 evaluation episodes per update)"
