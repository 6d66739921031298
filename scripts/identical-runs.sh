#!/usr/bin/env bash
# Same seed, same bytes: runs small versions of five experiments with BIN and prints the
# SHA-256 of every run's dataset shards and policy.safetensors, one line each.
#
#   scripts/identical-runs.sh BIN OUT > before.txt   # with the binary before a change
#   scripts/identical-runs.sh BIN OUT > after.txt    # and after it
#   diff before.txt after.txt                        # a refactor must print nothing
#   scripts/identical-runs.sh BIN OUT two-hosts      # only the runs named
#
# The runs: reacher-dagger, pointmaze-fork-diffusion-bc, pusher-ppo fine-tuned from a
# pusher-bc-large policy (the BC start), hopper-dagger (the policy expert), and a
# reacher-dagger run bridged across two "hosts" on loopback (`--listen` and `imitate
# join`). Budgets are cut (rounds, episodes, steps) so the whole set takes a few minutes
# on 2 cores; seeds and shapes are the configs' own. Run from the repository root
# (hopper's expert checkpoint path is relative to it). BIN needs the `hosts` feature for
# the two-hosts run (`cargo build --features hosts`; the test build's target/debug/imitate
# has it).
set -euo pipefail
BIN=${1:?usage: scripts/identical-runs.sh BIN OUT}
OUT=${2:?usage: scripts/identical-runs.sh BIN OUT}
shift 2
ONLY=("$@")
BIN=$(realpath "$BIN")
rm -rf "$OUT"
mkdir -p "$OUT"

# wanted NAME: whether NAME is among the runs asked for (all without a list).
wanted() { [ ${#ONLY[@]} -eq 0 ] || [[ " ${ONLY[*]} " == *" $1 "* ]]; }

# small NAME KEY=VALUE...: configs/NAME.toml with each `KEY = ...` line's value replaced.
small() {
    local name=$1
    shift
    local args=()
    for kv in "$@"; do
        args+=(-e "s|^${kv%%=*} = [^#]*|${kv%%=*} = ${kv#*=} |")
    done
    sed "${args[@]}" "configs/$name.toml" > "$OUT/$name.toml"
    echo "$OUT/$name.toml"
}

# hashes NAME: the SHA-256 of the run's dataset shards and policy (PPO stores no rows).
hashes() {
    (cd "$OUT/runs" && sha256sum $(ls "$1"/dataset/round-*.safetensors 2>/dev/null) \
        "$1"/policy.safetensors)
}

quiet() { "$@" > "$OUT/last.out" 2>&1 || { cat "$OUT/last.out" >&2; exit 1; }; }

if wanted reacher-dagger; then
    c=$(small reacher-dagger rounds=2 steps_per_round=200 episodes=10)
    quiet "$BIN" run "$c" --out "$OUT/runs"
    hashes reacher-dagger
fi

if wanted pointmaze-fork-diffusion-bc; then
    c=$(small pointmaze-fork-diffusion-bc expert_episodes=40 steps_per_round=300 episodes=4 \
        diffusion_steps=20)
    quiet "$BIN" run "$c" --out "$OUT/runs"
    hashes pointmaze-fork-diffusion-bc
fi

if wanted pusher-ppo; then
    c=$(small pusher-bc-large expert_episodes=20 steps_per_round=300 episodes=4)
    quiet "$BIN" run "$c" --out "$OUT/runs"
    c=$(small pusher-ppo rounds=3 episodes_per_round=10 episodes=4)
    quiet "$BIN" run "$c" --out "$OUT/runs" \
        --init-from "$OUT/runs/pusher-bc-large/policy.safetensors"
    hashes pusher-ppo
fi

if wanted hopper-dagger; then
    c=$(small hopper-dagger rounds=2 expert_episodes=4 episodes_per_round=4 \
        steps_per_round=300 episodes=4)
    quiet "$BIN" run "$c" --out "$OUT/runs"
    hashes hopper-dagger
fi

# Two hosts: the run with one actor and a bridge, a joined host with the other, joined as
# soon as the run listens. Rounds long enough (5000 steps each) for it to take part.
if wanted two-hosts; then
    c=$(small reacher-dagger rounds=8 steps_per_round=5000 episodes=10 name='"two-hosts"')
    port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
    rm -f "$OUT/key" && "$BIN" secret "$OUT/key" > /dev/null
    "$BIN" run "$c" --out "$OUT/runs" --actors 1 --listen "tcp/127.0.0.1:$port" \
        --secret-file "$OUT/key" > "$OUT/two-hosts.out" 2>&1 &
    run_pid=$!
    for _ in $(seq 100); do
        grep -q "listening for hosts" "$OUT/two-hosts.out" 2>/dev/null && break
        sleep 0.1
    done
    "$BIN" join "tcp/127.0.0.1:$port" --actors 1 --wait 60 --secret-file "$OUT/key" \
        --out "$OUT/joined" > "$OUT/joined.out" 2>&1 &
    join_pid=$!
    wait "$run_pid" || { cat "$OUT/two-hosts.out" >&2; exit 1; }
    wait "$join_pid" || { cat "$OUT/joined.out" >&2; exit 1; }
    grep -q "first rows sent" "$OUT/joined.out" ||
        { echo "the joined host sent no rows" >&2; cat "$OUT/joined.out" >&2; exit 1; }
    hashes two-hosts
fi
