#!/usr/bin/env bash
# BAL problem-49-7776 at 1 thread, 20 fixed iterations: isopipe against Ceres' three Schur
# solvers through pycolmap, same run, 3 runs each (best and median ms per iteration), and the
# final costs on the exact BAL objective (bal_check.py) of every solution.
# COLMAP's cost zeroes the 31 observations behind a camera, so its own final_cost is not the
# BAL objective; PYCERES=1 adds Ceres on the exact BAL cost (pyceres, a Python cost function:
# only its cost trajectory is meaningful, ~45 s).
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/examples}
PEERS=../shared/peers
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
IN=${1:-../shared/data/bal/problem-49-7776-pre.txt}
IT=${IT:-20}
[ -x "$PY" ] || { echo "run $PEERS/setup.sh first (or set PEERS_PY)"; exit 2; }
echo "machine: $(nproc) cores"
for s in dense_schur sparse_schur iterative_schur; do
  echo "--- Ceres via pycolmap ($s, 1 thread, $IT fixed iterations; 3 runs) [load $(cut -d' ' -f1-3 /proc/loadavg)]"
  for r in 1 2 3; do
    $PY $PEERS/bal_ceres.py "$IN" --mode colmap --solver $s --threads 1 --iters "$IT" --fixed-iters \
      --write-solution /tmp/isopipe_bal49_ceres_$s.txt | grep -E "PER ITERATION|final_cost"
  done
  $PY $PEERS/bal_check.py "$IN" /tmp/isopipe_bal49_ceres_$s.txt | sed -n 2p | sed 's/^/  exact BAL cost of the solution: /'
done
for ls in direct iterative_schur; do
  echo "--- isopipe $ls (1 thread, $IT fixed iterations; 3 runs) [load $(cut -d' ' -f1-3 /proc/loadavg)]"
  for r in 1 2 3; do
    $BIN/bal --input "$IN" --output /tmp/isopipe_bal49_$ls.txt --iters "$IT" --threads 1 --linear-solver $ls \
      >/tmp/isopipe_bal49_$ls.log
    echo "  best iteration ms: $(grep -o 'iter_ms=[0-9.]*' /tmp/isopipe_bal49_$ls.log | head -n "$IT" | cut -d= -f2 | sort -n | head -1)"
    grep "^mean" /tmp/isopipe_bal49_$ls.log | sed 's/^/  /'
  done
  $PY $PEERS/bal_check.py "$IN" /tmp/isopipe_bal49_$ls.txt | sed -n 2p | sed 's/^/  exact BAL cost of the solution: /'
done
if [ "${PYCERES:-0}" = 1 ]; then
  echo "--- Ceres on the exact BAL cost (pyceres, sparse_schur, $IT fixed iterations)"
  $PY $PEERS/bal_ceres.py "$IN" --mode pyceres --solver sparse_schur --threads 1 --iters "$IT" --fixed-iters \
    --write-solution /tmp/isopipe_bal49_pyceres.txt | grep -E "final_cost|termination"
  $PY $PEERS/bal_check.py "$IN" /tmp/isopipe_bal49_pyceres.txt | sed -n 2p | sed 's/^/  exact BAL cost of the solution: /'
fi
