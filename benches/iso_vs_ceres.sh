#!/usr/bin/env bash
# ISO at 10,000 images against a base build and Ceres, in one run, 1 thread unless THREADS is set:
#   the 10,000-image ISO block, isopipe iterative Schur to convergence (both builds, their
#   order alternating by round); Ceres iterative Schur, its best solver on the block's BAL
#   version, 5 fixed iterations; ROUNDS rounds (default 3);
#   then (unless GROWTH=0) the growth curve of the new build (1k, 5k, 10k images, iterative
#   Schur).
# Usage: BASE_BIN=dir NEW_BIN=dir benches/iso_vs_ceres.sh   (each dir holds the release
# `iso_scale` example; /tmp/isopipe_scale10000.bal.txt written by
# `sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt`; ../shared/peers/setup.sh once).
set -u
cd "$(dirname "$0")/.."
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
T=${THREADS:-1}
: "${BASE_BIN:?set BASE_BIN}" "${NEW_BIN:?set NEW_BIN}"
load() { echo "[load $(cut -d' ' -f1-3 /proc/loadavg)]"; }
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), threads=$T"
iso() { THREADS=$T LINEAR_SOLVER=iterative_schur "$1"/iso_scale "$2" | grep -E "^$2:"; }
for round in $(seq 1 "${ROUNDS:-3}"); do
  load; echo "--- scale10000 round $round"
  $PY ../shared/peers/bal_ceres.py /tmp/isopipe_scale10000.bal.txt --mode colmap --solver iterative_schur \
    --threads "$T" --iters 5 --fixed-iters | grep -E "PER ITERATION" | sed 's/^/ceres iterative_schur: /'
  order="base new"; [ $((round % 2)) = 0 ] && order="new base"
  for v in $order; do
    bin=$BASE_BIN; [ "$v" = new ] && bin=$NEW_BIN
    load; echo "# isopipe $v"; iso "$bin" scale10000
  done
done
[ "${GROWTH:-1}" = 0 ] && exit 0
load; echo "--- growth, new build"
for s in scale1000 scale5000 scale10000; do iso "$NEW_BIN" $s; load; done
