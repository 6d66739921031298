#!/usr/bin/env bash
# Soak (issue 14): a reacher DAgger run with 8 actors for MINUTES minutes, an actor killed
# (kill -9) every KILL_EVERY seconds so the launcher keeps replacing them, then Ctrl-C
# (SIGINT to the launcher). Every 60 s it prints the resident memory of the learner, the
# labeller and the actors (mean and max) beside the rounds done and the dataset's rows
# (the learner holds the prepared dataset, about 48 bytes a row here, so its RSS grows
# with it by design; everything else should stay flat). At the end: the exit status, the
# restarts, and whatever the run left in /dev/shm (nothing is the goal).
#   scripts/soak.sh [MINUTES] [OUT_DIR] [ACTORS] [KILL_EVERY]   (30, /tmp/imitate-soak, 8, 120)
# The body is one function, read whole before it runs: editing the file during a
# 30-minute soak must not change what the running script does.
main() {
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-30}
out=${2:-/tmp/imitate-soak}
actors=${3:-8}
kill_every=${4:-120}
cargo build --release --bin imitate
bin=$PWD/target/release/imitate
rm -rf "$out" && mkdir -p "$out"
sed -e 's/^rounds = 5 /rounds = 100000 /' -e 's/^steps_per_round = 1000 /steps_per_round = 5000 /' \
  -e 's/^episodes = 100 /episodes = 20 /' configs/reacher-dagger.toml > "$out/soak.toml"
sed -i 's/^restarts = 3 /restarts = 1000 /' "$out/soak.toml"
grep -q '^rounds = 100000' "$out/soak.toml" && grep -q '^restarts = 1000' "$out/soak.toml"
"$bin" run "$out/soak.toml" --out "$out" --name soak --actors "$actors" > "$out/soak.out" 2>&1 &
launcher=$!
dir=$out/soak
rss() { awk '/^VmRSS/{print $2}' "/proc/$1/status" 2>/dev/null || echo 0; }
pid_of() { pgrep -f -- "$1 --run $dir\$" | head -1; }
printf '%6s %7s %9s %11s %10s %12s %11s\n' min rounds rows learner_MB expert_MB actors_mean_MB actors_max_MB
start=$(date +%s)
next_kill=$(( start + kill_every ))
next_print=$start
RANDOM=5
while :; do
  now=$(date +%s)
  [ $(( now - start )) -ge $(( minutes * 60 )) ] && break
  kill -0 "$launcher" 2>/dev/null || { echo "the launcher ended early"; break; }
  if [ "$now" -ge "$next_kill" ]; then
    i=$(( RANDOM % actors ))
    p=$(pid_of "actor --index $i") && [ -n "$p" ] && kill -KILL "$p" && echo "  killed actor-$i"
    next_kill=$(( now + kill_every ))
  fi
  if [ "$now" -ge "$next_print" ]; then
    l=$(pid_of learner); e=$(pid_of "expert --index 0")
    sum=0; max=0; n=0
    for i in $(seq 0 $(( actors - 1 ))); do
      p=$(pid_of "actor --index $i") || continue
      [ -n "$p" ] || continue
      r=$(rss "$p"); sum=$(( sum + r )); n=$(( n + 1 )); [ "$r" -gt "$max" ] && max=$r
    done
    last=$(tail -1 "$dir/log.csv" 2>/dev/null || true)
    rounds=$(echo "$last" | cut -d, -f1); rows=$(echo "$last" | cut -d, -f3)
    [ "$rounds" = round ] && rounds=0 && rows=0
    printf '%6.1f %7s %9s %11.1f %10.1f %12.1f %11.1f\n' "$(echo "($now - $start) / 60" | bc -l)" \
      "${rounds:-0}" "${rows:-0}" "$(echo "$(rss "${l:-0}") / 1024" | bc -l)" \
      "$(echo "$(rss "${e:-0}") / 1024" | bc -l)" "$(echo "$sum / ${n:-1} / 1024" | bc -l)" \
      "$(echo "$max / 1024" | bc -l)"
    next_print=$(( now + 60 ))
  fi
  sleep 1
done
kill -INT "$launcher" 2>/dev/null || true
status=0
wait "$launcher" || status=$?
echo "launcher exit status $status (130: stopped by the SIGINT, as asked)"
grep -E "^restarts:|failed" "$out/soak.out" || true
ns=$(cat "$dir/namespace")
left=$(ls /dev/shm | grep -c "imx_$ns" || true)
echo "files of the run left in /dev/shm: $left"
}
main "$@"
