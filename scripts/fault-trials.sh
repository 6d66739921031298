#!/usr/bin/env bash
# Fault-injection trials (issue 14), the long version of the e2e fault tests: one clean
# reacher DAgger run, then N runs of the same config and seed, each hit once at a random
# moment by one fault: kill -9 of a random actor, of the labeller, or of the learner, or
# SIGSTOP of a random actor for 1-3 s. Every faulted run must finish on its own (exit 0)
# with exact row accounting (produced = stored, nothing unaccounted) and leave nothing in
# /dev/shm, and its dataset and final policy must be byte-identical to the clean run's (a
# killed learner is resumed from its last round's checkpoint and trainer state).
#   scripts/fault-trials.sh [N] [OUT_DIR] [ACTORS]   (default 40, /tmp/imitate-faults, 3)
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-40}
out=${2:-/tmp/imitate-faults}
actors=${3:-3}
cargo build --release --bin imitate
bin=$PWD/target/release/imitate
rm -rf "$out" && mkdir -p "$out"
sed -e 's/^rounds = 5 /rounds = 12 /' -e 's/^steps_per_round = 1000 /steps_per_round = 2000 /' \
  configs/reacher-dagger.toml > "$out/faults.toml"
grep -q '^rounds = 12' "$out/faults.toml"
"$bin" run "$out/faults.toml" --out "$out" --name clean --actors "$actors" > "$out/clean.out"

# A log.csv column of the last round, by name.
col() { awk -F, -v c="$2" 'NR==1{for(i=1;i<=NF;i++) if($i==c) k=i} END{print $k}' "$1/log.csv"; }

RANDOM=14
declare -A ok bad
for t in $(seq 1 "$n"); do
  name=t$t
  dir=$out/$name
  fault=$(( RANDOM % 4 ))
  delay=$(awk -v r=$RANDOM 'BEGIN{printf "%.2f", 0.3 + 3.0 * r / 32768}')
  i=$(( RANDOM % actors ))
  "$bin" run "$out/faults.toml" --out "$out" --name "$name" --actors "$actors" > "$out/$name.out" 2>&1 &
  launcher=$!
  sleep "$delay"
  case $fault in
    0) what="kill -9 actor-$i"; pkill -KILL -f "actor --index $i --run $dir\$" || what="$what (too late)";;
    1) what="kill -9 expert"; pkill -KILL -f "expert --index 0 --run $dir\$" || what="$what (too late)";;
    2) what="kill -9 learner"; pkill -KILL -f "learner --run $dir\$" || what="$what (too late)";;
    3) stop=$(( 1 + RANDOM % 3 )); what="SIGSTOP actor-$i ${stop}s"
       if pkill -STOP -f "actor --index $i --run $dir\$"; then
         sleep "$stop"; pkill -CONT -f "actor --index $i --run $dir\$" || true
       else what="$what (too late)"; fi;;
  esac
  status=0
  wait "$launcher" || status=$?
  verdict=pass
  why=""
  if [ "$status" != 0 ]; then verdict=FAIL; why="exit $status"; fi
  if [ "$verdict" = pass ]; then
    produced=$(col "$dir" rows_produced); stored=$(col "$dir" rows_stored)
    [ "$produced" = "$stored" ] && [ "$produced" = "$(col "$out/clean" rows_produced)" ] \
      || { verdict=FAIL; why="rows produced $produced stored $stored"; }
    [ "$(tail -n +2 "$dir/log.csv" | wc -l)" = 13 ] || { verdict=FAIL; why="$why rounds"; }
    if ! diff -rq "$out/clean/dataset" "$dir/dataset" > /dev/null; then
      verdict=FAIL; why="$why dataset differs"
    fi
    cmp -s "$out/clean/policy.safetensors" "$dir/policy.safetensors" \
      || { verdict=FAIL; why="$why policy differs"; }
    ns=$(cat "$dir/namespace")
    if ls /dev/shm | grep -q "imx_$ns"; then verdict=FAIL; why="$why shm residue"; fi
  fi
  printf '%-3s %-26s at %5ss  %s  peers_left %s resumes %s discarded %s %s\n' "$t" "$what" \
    "$delay" "$verdict" "$(col "$dir" peers_left)" "$(col "$dir" resumes)" \
    "$(col "$dir" rows_discarded)" "$why"
  kind=$(echo "kill-actor kill-expert kill-learner stop-actor" | cut -d' ' -f$(( fault + 1 )))
  if [ "$verdict" = pass ]; then ok[$kind]=$(( ${ok[$kind]:-0} + 1 )); else bad[$kind]=$(( ${bad[$kind]:-0} + 1 )); fi
done
echo
for k in "${!ok[@]}" "${!bad[@]}"; do echo "$k"; done | sort -u | while read -r k; do
  echo "$k: ${ok[$k]:-0} passed, ${bad[$k]:-0} failed"
done
