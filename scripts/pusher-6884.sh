#!/usr/bin/env bash
# The 6.884 exercise's table on our pusher (README "PPO on pusher"): BC, then PPO from
# scratch, PPO fine-tuned from that BC policy and PPO fine-tuned with the joint BC loss,
# for seeds 0-2; prints "variant seed final-distance" over 100 evaluation episodes.
# About 3.5 minutes a seed on 2 cores.
#   scripts/pusher-6884.sh [OUT_DIR]        (default runs/pusher-6884)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/pusher-6884}
cargo build --release --bin imitate
bin=target/release/imitate
mkdir -p "$out"
for s in 0 1 2; do
  "$bin" run configs/pusher-bc-large.toml --seed "$s" --out "$out" --name "bc-$s" > /dev/null
  "$bin" run configs/pusher-ppo.toml --seed "$s" --out "$out" --name "scratch-$s" > /dev/null
  "$bin" run configs/pusher-ppo.toml --seed "$s" --init-from "$out/bc-$s/policy.safetensors" \
    --out "$out" --name "ft-$s" > /dev/null
  "$bin" run configs/pusher-ppo-joint.toml --seed "$s" --init-from "$out/bc-$s/policy.safetensors" \
    --bc-dataset "$out/bc-$s" --out "$out" --name "joint-$s" > /dev/null
  for v in bc scratch ft joint; do
    d=$("$bin" eval "$out/$v-$s/policy.safetensors" --episodes 100 | awk '/final distance to goal/ {print $5}')
    echo "$v $s $d"
  done
done
"$bin" plot "BC=$out/bc-0" "PPO scratch=$out/scratch-0" "PPO fine-tuned=$out/ft-0" \
  "PPO + 0.1 BC loss=$out/joint-0" --y final_distance_mean --out "$out/curves.svg" \
  --title "pusher, seed 0: final puck-goal distance (20 evaluation episodes per update)"
