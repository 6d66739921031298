#!/usr/bin/env bash
# The a1 / 003 experiments on the legged robots (README "Legged robots"): for hopper,
# walker and cheetah and seeds 0-2, BC on 20 expert episodes (up to 20,000 samples) and
# DAgger (the same demonstrations, then 5 rounds of 20 labelled rollouts), both labelled
# by the shipped network expert; each final policy and the expert evaluated on 100
# episodes; also BC on 2 expert episodes (the small-data end of a1's curve). Prints
# "env variant seed return_mean return_std no_fall_rate" per run, then per env and variant
# the mean over seeds ± their std and the fraction of the expert's return, and writes per
# env the 003 figure (DAgger's return per round, mean ± std over the seeds, the expert's
# and BC's levels as lines) and the a1 curve (the same against samples). About 4 minutes
# on 2 cores.
#   scripts/locomotion-003.sh [OUT_DIR]        (default runs/locomotion-003)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/locomotion-003}
cargo build --release --bin imitate
bin=target/release/imitate
mkdir -p "$out"
table="$out/table.txt"
: > "$table"
# "mean std no-fall" of a checkpoint over 100 evaluation episodes.
figures() {
  "$bin" eval "$1" --episodes 100 | awk '
    /return, all episodes/ {m = $4; s = $6}
    /^  success rate  / {r = $3}
    END {print m, s, r}'
}
for env in hopper walker cheetah; do
  read -r em es er < <(figures "assets/experts/$env.safetensors")
  echo "$env expert - $em $es $er" | tee -a "$table"
  bc_sum=0
  for s in 0 1 2; do
    "$bin" run "configs/$env-bc.toml" --seed "$s" --out "$out" --name "$env-bc-$s" > /dev/null
    "$bin" run "configs/$env-dagger.toml" --seed "$s" --out "$out" --name "$env-dagger-$s" > /dev/null
    sed 's/^expert_episodes = 20 .*/expert_episodes = 2/' "configs/$env-bc.toml" > "$out/$env-bc2.toml"
    "$bin" run "$out/$env-bc2.toml" --seed "$s" --out "$out" --name "$env-bc2-$s" > /dev/null
    for v in bc dagger bc2; do
      read -r m sd r < <(figures "$out/$env-$v-$s/policy.safetensors")
      echo "$env $v $s $m $sd $r" | tee -a "$table"
      if [ "$v" = bc ]; then bc_sum=$(awk -v a="$bc_sum" -v b="$m" 'BEGIN {print a + b}'); fi
    done
  done
  bc_mean=$(awk -v a="$bc_sum" 'BEGIN {print a / 3}')
  runs="$out/$env-dagger-0,$out/$env-dagger-1,$out/$env-dagger-2"
  "$bin" plot "DAgger (3 seeds)=$runs" --y test_return_mean --x round \
    --level "expert=$em" --level "BC (3 seeds)=$bc_mean" --out "$out/$env-003.svg" \
    --title "$env: DAgger return per iteration (20 evaluation episodes a round)" > /dev/null
  "$bin" plot "DAgger (3 seeds)=$runs" --y test_return_mean --x samples \
    --level "expert=$em" --level "BC (3 seeds)=$bc_mean" --out "$out/$env-a1.svg" \
    --title "$env: return vs samples" > /dev/null
done
echo
echo "env variant: return mean over seeds ± std over seeds, fraction of the expert's, mean no-fall rate"
awk '$2 == "expert" {e[$1] = $4; next}
     {k = $1 " " $2; n[k]++; s[k] += $4; q[k] += $4 * $4; f[k] += $6; env[k] = $1}
     END {for (k in n) {m = s[k] / n[k]; sd = sqrt(q[k] / n[k] - m * m)
          printf "%s: %.0f ± %.0f, %.2f of the expert, no fall %.2f\n", k, m, sd, m / e[env[k]], f[k] / n[k]}}' \
  "$table" | sort
