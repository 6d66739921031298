#!/usr/bin/env bash
# Corruption trial (issue 14): makes a small BC run's dataset, then N mutated copies of it
# and gives each to `imitate run --dataset`: a third flip one random byte inside the shard's
# tensor data, a third truncate the shard at a random length, a third change one manifest
# field. Prints per kind how many were refused with an error and how many trained anyway.
#   scripts/mutate-datasets.sh [N] [OUT_DIR]      (default 60, /tmp/imitate-mutations)
# IMITATE=PATH tries another build of the binary (e.g. an older one, for comparison).
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-60}
out=${2:-/tmp/imitate-mutations}
cargo build --release --bin imitate
bin=${IMITATE:-target/release/imitate}
rm -rf "$out" && mkdir -p "$out"
"$bin" run tests/configs/e2e-bc.toml --out "$out" --name source > /dev/null
src="$out/source/dataset"
shard="$src/round-000.safetensors"
size=$(stat -c %s "$shard")
# The tensor data starts after the 8-byte header length and the JSON header.
header=$(od -An -t u8 -N 8 "$shard" | tr -d ' ')
data=$((8 + header))
RANDOM=7
declare -A refused accepted
for i in $(seq 1 "$n"); do
  kind=$(( i % 3 ))
  d="$out/m$i"
  cp -r "$src" "$d"
  case $kind in
    0) name=flip
       at=$(( data + (RANDOM * 32768 + RANDOM) % (size - data) ))
       byte=$(od -An -t u1 -j "$at" -N 1 "$d/round-000.safetensors" | tr -d ' ')
       printf "$(printf '\\%03o' $(( byte ^ (1 << (RANDOM % 8)) )))" |
         dd of="$d/round-000.safetensors" bs=1 seek="$at" conv=notrunc status=none ;;
    1) name=truncate
       truncate -s $(( (RANDOM * 32768 + RANDOM) % size )) "$d/round-000.safetensors" ;;
    2) name=manifest
       case $(( RANDOM % 5 )) in
         0) sed -i 's/"rows": 500/"rows": 499/' "$d/manifest.json" ;;
         1) sed -i 's/"obs_dim": 10/"obs_dim": 11/' "$d/manifest.json" ;;
         2) sed -i 's/"env_id": "reacher"/"env_id": "pusher"/' "$d/manifest.json" ;;
         3) sed -i 's/"round": 0/"round": 3/' "$d/manifest.json" ;;
         4) sed -i 's/"crc32": \([0-9]*\)/"crc32": 1\1/' "$d/manifest.json" ;;
       esac ;;
  esac
  if "$bin" run tests/configs/e2e-bc.toml --out "$out" --name "run$i" --dataset "$d" \
      > /dev/null 2> "$out/run$i.err"; then
    accepted[$name]=$(( ${accepted[$name]:-0} + 1 ))
  else
    refused[$name]=$(( ${refused[$name]:-0} + 1 ))
  fi
done
for k in flip truncate manifest; do
  echo "$k: refused ${refused[$k]:-0}, trained anyway ${accepted[$k]:-0}"
done
