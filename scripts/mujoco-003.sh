#!/usr/bin/env bash
# 003 on MuJoCo's own envs (Gymnasium, hosted in Python in the actors): HalfCheetah-v5,
# the env 003 ran, and Hopper-v5, where falls make the difference. For each env, trains
# the expert with our PPO through the service (configs/mujoco/<env>-v5-ppo-expert.toml,
# seed 0), then BC and DAgger with 003's protocol (configs/mujoco/<env>-v5-{bc,dagger}.toml:
# its 3 x 50 ReLU MSE network, 100 expert rollouts, 500,000 training steps) for seeds
# 0-2, each final policy and the expert evaluated on 100 episodes, and prints the README's
# table (return mean ± std over the 100 episodes per seed; the mean over seeds ± their
# std). HalfCheetah: about 14 minutes for the expert and 19 for the rest, on 2 cores.
#   scripts/mujoco-003.sh [OUT_DIR [ENV...]]   (default runs/mujoco-003 halfcheetah; ENV:
#                                              halfcheetah, hopper, walker2d)
# The interpreter: $IMITATE_PYTHON if set (it must have the package and gymnasium[mujoco]),
# else target/mujoco-venv, made here as scripts/mujoco-579.sh makes it.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/mujoco-003}
shift || true
envs=("${@:-halfcheetah}")
. scripts/mujoco-python.sh   # $py, imitate(), an empty $table

# "config seed return_mean return_std" of a checkpoint's 100 episodes.
evaluate() {
    imitate eval "$3" --episodes 100 | awk -v c="$1" -v s="$2" '
      /^  return, all episodes/ {m = $4; d = $6}
      END {print c, s, m, d}' | tee -a "$table"
}

for env in "${envs[@]}"; do
    expert=$out/$env-v5-ppo-expert/policy.safetensors
    # An expert run that did not finish (its policy.safetensors is written every round)
    # is trained again.
    if ! grep -qs '^run finished' "$out/$env-expert.txt"; then
        rm -rf "$out/$env-v5-ppo-expert"
        imitate run "configs/mujoco/$env-v5-ppo-expert.toml" --out "$out" > "$out/$env-expert.txt"
    fi
    evaluate "$env-expert" 0 "$expert"
    for c in "$env-v5-bc" "$env-v5-dagger"; do
        for s in 0 1 2; do
            rm -rf "$out/$c-$s"
            imitate run "configs/mujoco/$c.toml" --seed "$s" --out "$out" --name "$c-$s" \
                --expert "$expert" > /dev/null
            evaluate "$c" "$s" "$out/$c-$s/policy.safetensors"
        done
    done
done

# "seed 0: mean ± std; seeds 0-2: mean of the means ± their std" for config `c`.
cell() {
    awk -v c="$1" '
      $1 == c {m[$2] = $3; s[$2] = $4; sum += $3; sq += $3 * $3; n++}
      END {
        if (n == 1) { printf "%.0f ± %.0f", m[0], s[0]; exit }
        mean = sum / n; var = sq / n - mean * mean; if (var < 0) var = 0
        printf "%.0f ± %.0f; %.0f ± %.0f", m[0], s[0], mean, sqrt(var)
      }' "$table"
}
echo
scripts/stamp.sh "scripts/mujoco-003.sh $out ${envs[*]}"
echo
echo "| env (MuJoCo) | run | return: seed 0 (100 episodes, mean ± std); seeds 0-2 (mean ± std of their means) |"
echo "|---|---|---|"
for env in "${envs[@]}"; do
    echo "| $env-v5 | PPO expert (\`$env-v5-ppo-expert.toml\`, seed 0) | $(cell "$env-expert") |"
    echo "| $env-v5 | BC (\`$env-v5-bc.toml\`) | $(cell "$env-v5-bc") |"
    echo "| $env-v5 | DAgger (\`$env-v5-dagger.toml\`) | $(cell "$env-v5-dagger") |"
done
