#!/usr/bin/env bash
# A deterministic view of memory traffic on a machine without hardware counters: callgrind's cache
# simulation of one ISO preset (iterative Schur, 1 thread), the block simulated first without
# instrumentation (iso_scale's PAUSE_S prints a line and sleeps; the instrumentation is switched on
# then). Usage:
#   benches/cache_sim.sh PRESET OUT [LL_BYTES]     e.g. benches/cache_sim.sh scale10000 /tmp/s10k
# LL_BYTES (default 1048576, a core's L2 here; 33554432 for the L3) sizes the last level, 16-way, 64-B
# lines; D1 is 32 KB 8-way. ASSEMBLY=n in the environment simulates n assemblies and costs at the DG
# start instead of the whole solve. Writes OUT.out (callgrind_annotate OUT.out), OUT.txt, OUT.err.
# At 10k the whole solve takes about 20 minutes, ASSEMBLY=2 about 4.
set -eu
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/examples}
preset=${1:?preset}; out=${2:?output prefix}; ll=${3:-1048576}
rm -f "$out.err"
PAUSE_S=10 THREADS=1 LINEAR_SOLVER=iterative_schur valgrind --tool=callgrind --instr-atstart=no \
  --cache-sim=yes --D1=32768,8,64 --LL="$ll",16,64 --callgrind-out-file="$out.out" \
  "$BIN"/iso_scale "$preset" >"$out.txt" 2>"$out.err" &
pid=$!
until grep -q "block ready" "$out.err" 2>/dev/null; do
  kill -0 $pid 2>/dev/null || { cat "$out.err"; exit 1; }
  sleep 1
done
callgrind_control -i on $pid >/dev/null
wait $pid
cat "$out.txt"
callgrind_annotate --auto=no "$out.out" | sed -n '/PROGRAM TOTALS/,+25p'
