#!/usr/bin/env bash
# Solver at scale (benchmarks, not tests; these 2-core machines are shared and noisy: read the
# ratios measured in one run, next to the load printed before each line).
#  1. ISO (Method 2) on the simulated blocks scale1000/5000/10000: LM iterations, time per
#     iteration and per phase, time to convergence, peak RSS, the mounting's (estimate − truth)/σ,
#     at 1 and 2 threads; the direct solver (fill and factor time per ordering with FILL=1) and
#     the iterative Schur solver.
#  2. The same blocks written as BAL files by examples/sim_to_bal.rs: isopipe's bal example
#     (direct and iterative Schur) against Ceres SPARSE_SCHUR and ITERATIVE_SCHUR (SCHUR_JACOBI)
#     through pycolmap, same file, same run, 1 thread: time per iteration over ITERS fixed
#     iterations, then to convergence (Ceres' bundle_adjuster tolerances on both sides).
# Environment: SIZES (default "scale1000 scale5000 scale10000"), ITERS (default 5),
# BIN (default target/release/examples), PEERS_PY, CONVERGE=0 to skip the convergence runs.
set -u
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/examples}
PEERS=../shared/peers
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
SIZES=${SIZES:-"scale1000 scale5000 scale10000"}
ITERS=${ITERS:-5}
CONVERGE=${CONVERGE:-1}
load() { echo "[load $(cut -d' ' -f1-3 /proc/loadavg)]"; }
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
echo "== 1. ISO on the simulated blocks"
for p in $SIZES; do
  load; THREADS=1 FILL=1 $BIN/iso_scale "$p"
  load; THREADS=2 $BIN/iso_scale "$p"
  load; THREADS=1 LINEAR_SOLVER=iterative_schur $BIN/iso_scale "$p"
done
echo "== 2. The same blocks as BAL: isopipe vs Ceres, 1 thread"
for p in $SIZES; do
  f=/tmp/isopipe_$p.bal.txt
  [ -s "$f" ] || $BIN/sim_to_bal "$p" "$f"
  for ls in direct iterative_schur; do
    load; echo "isopipe $ls $p ($ITERS fixed iterations)"
    $BIN/bal --input "$f" --iters "$ITERS" --threads 1 --linear-solver $ls | grep -E "^(mean|cameras)"
  done
  if [ -x "$PY" ]; then
    for s in sparse_schur iterative_schur; do
      load; echo "ceres $s $p ($ITERS fixed iterations)"
      $PY $PEERS/bal_ceres.py "$f" --mode colmap --solver $s --threads 1 --iters "$ITERS" --fixed-iters \
        | grep -E "PER ITERATION|final_cost|iterations="
    done
  fi
  if [ "$CONVERGE" = 1 ]; then
    for ls in direct iterative_schur; do
      load; echo "isopipe $ls $p to convergence"
      /usr/bin/time -f "wall_s=%e peak_rss_kb=%M" $BIN/bal --input "$f" --iters 100 --threads 1 --converge \
        --linear-solver $ls 2>&1 | grep -E "^(mean|cameras|wall)"
    done
    if [ -x "$PY" ]; then
      # Ceres' iterative Schur did not converge in 100 iterations on scale1000 (70 s): capped.
      for s in sparse_schur:100 iterative_schur:${CERES_ITERATIVE_MAX:-30}; do
        load; echo "ceres ${s%:*} $p to convergence (at most ${s#*:} iterations)"
        /usr/bin/time -f "wall_s=%e peak_rss_kb=%M" $PY $PEERS/bal_ceres.py "$f" --mode colmap --solver ${s%:*} \
          --threads 1 --iters ${s#*:} 2>&1 | grep -E "PER ITERATION|final_cost|iterations=|minimizer|wall"
      done
    fi
  fi
done
