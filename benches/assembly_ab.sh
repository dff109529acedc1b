#!/usr/bin/env bash
# Two builds of the solver side by side with Ceres in one run, 1 thread: BAL problem-49-7776
# (Ceres dense Schur, its best solver there; isopipe direct, 20 fixed iterations, 3 rounds)
# and the 10,000-image ISO block (isopipe iterative Schur with both forcing rules to
# convergence; Ceres iterative Schur on the block's BAL version, 5 fixed iterations; 2 rounds).
# Usage: BASE_BIN=dir NEW_BIN=dir benches/assembly_ab.sh   (each dir holds the release `bal`
# and `iso_scale` examples; /tmp/isopipe_scale10000.bal.txt written by
# `sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt`; ../shared/peers/setup.sh once).
set -u
cd "$(dirname "$0")/.."
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
: "${BASE_BIN:?set BASE_BIN}" "${NEW_BIN:?set NEW_BIN}"
load() { echo "[load $(cut -d' ' -f1-3 /proc/loadavg)]"; }
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
IN=../shared/data/bal/problem-49-7776-pre.txt
for round in 1 2 3; do
  load; echo "--- BAL49 round $round"
  $PY ../shared/peers/bal_ceres.py "$IN" --mode colmap --solver dense_schur --threads 1 --iters 20 --fixed-iters | grep -E "PER ITERATION" | sed 's/^/ceres dense_schur: /'
  for v in base new; do
    bin=$BASE_BIN; [ $v = new ] && bin=$NEW_BIN
    $bin/bal --input "$IN" --output /tmp/isopipe_bal49_$v.txt --iters 20 --threads 1 --linear-solver direct > /tmp/isopipe_bal49_$v.log
    echo "isopipe $v direct: $(grep '^mean' /tmp/isopipe_bal49_$v.log | cut -d'(' -f1)"
  done
done
for v in base new; do
  echo "exact BAL cost of isopipe $v after 20 iterations: $($PY ../shared/peers/bal_check.py "$IN" /tmp/isopipe_bal49_$v.txt | sed -n 2p)"
done
for round in 1 2; do
  load; echo "--- scale10000 round $round"
  echo "ceres iterative_schur scale10000 (5 fixed iterations)"
  $PY ../shared/peers/bal_ceres.py /tmp/isopipe_scale10000.bal.txt --mode colmap --solver iterative_schur --threads 1 --iters 5 --fixed-iters | grep -E "PER ITERATION"
  load
  for f in tightening constant; do
    echo "# new, FORCING=$f: THREADS=1 LINEAR_SOLVER=iterative_schur iso_scale scale10000"
    FORCING=$f THREADS=1 LINEAR_SOLVER=iterative_schur $NEW_BIN/iso_scale scale10000
    load
  done
done
