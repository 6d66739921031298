#!/usr/bin/env bash
# Prints the provenance line a results table carries: the commit (and whether the tree had
# changes), the CPU and whether it has AVX-512 (the kernels, and so the float rounding,
# differ), the date, and the command that made the table.
#   scripts/stamp.sh COMMAND...
cpu=$(awk -F': ' '/^model name/ {print $2; exit}' /proc/cpuinfo)
if grep -qw avx512f /proc/cpuinfo; then simd="AVX-512"; else simd="AVX2, no AVX-512"; fi
dirty=$(git diff --quiet HEAD -- . ':!runs' 2>/dev/null || echo "+uncommitted changes")
echo "<!-- made by \`$*\`: commit $(git rev-parse --short HEAD)$dirty, $cpu ($simd, $(nproc) cores), $(date -u +%Y-%m-%d) -->"
