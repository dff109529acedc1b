#!/usr/bin/env bash
# The growth of ISO's time per iteration from 1k to 10k images (iterative Schur, 1 thread unless
# THREADS is set), measured so that the machine's slow spells hit both sizes alike: each round
# runs scale1000 three times and scale10000 once, back to back, and prints the round's ratio
#   (10k ms per iteration / 10k observations) / (median 1k ms per iteration / 1k observations).
# ROUNDS rounds (default 6); BIN (default target/release/examples) holds the release iso_scale.
# The observations of the two blocks are read from iso_scale's own line (obs=).
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/examples}
T=${THREADS:-1}
load() { cut -d' ' -f1-3 /proc/loadavg; }
iso() { THREADS=$T LINEAR_SOLVER=iterative_schur "$BIN"/iso_scale "$1"; }
field() { sed -n "s/.*$1=\([0-9.]*\).*/\1/p" | head -n 1; }
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), threads=$T"
for round in $(seq 1 "${ROUNDS:-6}"); do
  echo "--- round $round [load $(load)]"
  small=()
  for _ in 1 2 3; do
    out=$(iso scale1000); echo "$out" | grep -E "^scale1000:"
    small+=("$(echo "$out" | field ms_per_iteration) $(echo "$out" | field observations)")
  done
  out=$(iso scale10000); echo "$out" | grep -E "^scale10000:"
  big="$(echo "$out" | field ms_per_iteration) $(echo "$out" | field observations)"
  printf '%s\n' "${small[@]}" | sort -n | sed -n 2p | { read -r ms1 n1; read -r ms10 n10 <<<"$big"
    awk -v a="$ms1" -v n="$n1" -v b="$ms10" -v m="$n10" 'BEGIN {
      printf "round ratio: 1k %.2f ms (%.3f us/obs), 10k %.2f ms (%.3f us/obs): growth %.3fx\n",
        a, 1e3 * a / n, b, 1e3 * b / m, (b / m) / (a / n) }'; }
done
