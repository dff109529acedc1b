#!/usr/bin/env bash
# The three wall-time targets of the solver at scale, measured together, round by round, so that a
# slow spell of the machine hits both sides of each comparison alike; each target summarised by
# its median over the rounds with a distribution-free 95 % interval (order statistics, the sign
# test: ranks k and n+1-k, k the largest with P(Bin(n, 1/2) < k) <= 0.025).
#  1. ratio10k: ISO on the 10,000-image block, isopipe's iterative Schur to convergence, ms per
#     iteration, over Ceres' iterative Schur (its best solver there) on the block's BAL version,
#     5 fixed iterations; Ceres runs before and after isopipe and the ratio is to their mean.
#  2. growth: isopipe's ms per iteration per observation at 10k over that at 1k; the 1k block
#     runs twice right before and twice right after the 10k one, and the ratio is to their mean.
#  3. ratio49: BAL problem-49-7776, 20 fixed iterations, isopipe direct over Ceres' dense Schur
#     (its best there), mean ms per iteration; the two alternate which runs first.
# All at 1 thread unless THREADS is set. Usage:
#   BIN=dir ROUNDS=n benches/targets.sh > log   (BIN holds the release examples iso_scale and bal,
#   default target/release/examples; /tmp/isopipe_scale10000.bal.txt from
#   `sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt`; ../shared/peers/setup.sh once)
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/examples}
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
T=${THREADS:-1}
BAL49=../shared/data/bal/problem-49-7776-pre.txt
BAL10K=/tmp/isopipe_scale10000.bal.txt
[ -x "$PY" ] || { echo "run ../shared/peers/setup.sh first (or set PEERS_PY)"; exit 2; }
[ -f "$BAL10K" ] || { echo "write $BAL10K first: $BIN/sim_to_bal scale10000 $BAL10K"; exit 2; }
load() { echo "[load $(cut -d' ' -f1-3 /proc/loadavg)]"; }
field() { sed -n "s/.*$1=\([0-9.]*\).*/\1/p" | head -n 1; }
ceres() { # file solver iterations -> ms per iteration (the minimizer's)
  $PY ../shared/peers/bal_ceres.py "$1" --mode colmap --solver "$2" --threads "$T" --iters "$3" --fixed-iters |
    grep -E "PER ITERATION" | sed -n 's/.*minimizer \([0-9.]*\) ms.*/\1/p'
}
iso() { THREADS=$T LINEAR_SOLVER=iterative_schur "$BIN"/iso_scale "$1" | grep -E "^$1: images"; }
bal49() {
  "$BIN"/bal --input "$BAL49" --output /tmp/isopipe_targets_bal49.txt --iters 20 --threads "$T" \
    --linear-solver direct | sed -n 's/^mean per iteration: iter_ms=\([0-9.]*\).*/\1/p'
}
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), threads=$T, bin=$BIN"
for round in $(seq 1 "${ROUNDS:-10}"); do
  echo "--- round $round $(load)"
  c1=$(ceres "$BAL10K" iterative_schur 5)
  s1=$(iso scale1000); s2=$(iso scale1000); big=$(iso scale10000); s3=$(iso scale1000); s4=$(iso scale1000)
  c2=$(ceres "$BAL10K" iterative_schur 5)
  printf '%s\n' "$s1" "$s2" "$big" "$s3" "$s4"
  if [ $((round % 2)) = 1 ]; then b=$(bal49); d=$(ceres "$BAL49" dense_schur 20)
  else d=$(ceres "$BAL49" dense_schur 20); b=$(bal49); fi
  awk -v c1="$c1" -v c2="$c2" -v m="$(echo "$big" | field ms_per_iteration)" -v n="$(echo "$big" | field observations)" \
    -v a1="$(echo "$s1" | field ms_per_iteration)" -v a2="$(echo "$s2" | field ms_per_iteration)" \
    -v a3="$(echo "$s3" | field ms_per_iteration)" -v a4="$(echo "$s4" | field ms_per_iteration)" \
    -v n1="$(echo "$s1" | field observations)" -v b="$b" -v d="$d" 'BEGIN {
      printf "ceres10k %.1f %.1f iso10k %.1f iso1k %.2f %.2f %.2f %.2f ceres49 %.2f iso49 %.2f\n", c1, c2, m, a1, a2, a3, a4, d, b
      printf "round ratio10k %.4f growth %.4f ratio49 %.4f\n", m / ((c1 + c2) / 2), (m / n) / (((a1 + a2 + a3 + a4) / 4) / n1), b / d }'
done | tee /tmp/isopipe_targets_rounds.txt
echo "$(load)"
awk '
  /^round ratio10k/ { k++; v["ratio10k", k] = $3; v["growth", k] = $5; v["ratio49", k] = $7 }
  function summary(name, limit,   a, i, j, t, n, lo, p, cdf, met) {
    n = k; for (i = 1; i <= n; i++) a[i] = v[name, i]
    for (i = 1; i <= n; i++) for (j = i + 1; j <= n; j++) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
    # Largest rank lo with P(Bin(n, 1/2) <= lo - 1) <= 0.025.
    lo = 0; p = 0.5 ^ n; cdf = 0
    for (i = 0; i < n; i++) { cdf += p; if (cdf > 0.025) break; lo = i + 1; p = p * (n - i) / (i + 1) }
    for (i = 1; i <= n; i++) if (a[i] <= limit) met++
    printf "summary: %s median %.3f", name, (n % 2) ? a[(n + 1) / 2] : (a[n / 2] + a[n / 2 + 1]) / 2
    if (lo >= 1) printf ", 95%% interval [%.3f, %.3f]", a[lo], a[n + 1 - lo]; else printf ", too few rounds for a 95%% interval"
    printf ", range [%.3f, %.3f], <= %.2f in %d of %d rounds\n", a[1], a[n], limit, met, n }
  END { summary("ratio10k", 0.5); summary("growth", 1.2); summary("ratio49", 0.4) }' /tmp/isopipe_targets_rounds.txt
