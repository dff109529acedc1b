#!/usr/bin/env bash
# Benchmarks (not tests; these machines are noisy: read ratios measured in one run).
#  1. BAL problem-49-7776 side by side with Ceres (needs ../shared/peers/setup.sh once).
#  2. ISO time per iteration from 32 to 1,000 to 5,000 simulated images.
#  3. The 1,000-image aerial block written as BAL: Ceres sparse Schur vs isopipe, same file.
#  4. The image front end on real frames vs pycolmap (below).
#  5. The solver at 1k/5k/10k images and BAL problem-49-7776 at 1 thread against Ceres'
#     Schur solvers (benches/scale.sh, benches/bal49.sh; SCALE=0 skips them, they take
#     about 25 minutes on 2 cores), then the 1k -> 10k growth round by round
#     (benches/growth.sh, 6 rounds, about 5 minutes).
#  6. TARGETS=1: the three wall-time targets together with median intervals (benches/targets.sh,
#     ROUNDS rounds, default 16, about a minute each).
set -u
cd "$(dirname "$0")/.."
PEERS=../shared/peers
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
echo "machine: $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg)"
if [ -x "$PY" ]; then
  OUR_BA="$PWD/target/release/examples/bal --input {in} --output {out} --iters {it} --threads {th}" \
    bash $PEERS/side_by_side.sh ../shared/data/bal/problem-49-7776-pre.txt 20
else
  echo "skipping Ceres side by side: run $PEERS/setup.sh first"
fi
THREADS=1 target/release/examples/iso_scale habib2010 scale1000 scale5000
target/release/examples/sim_to_bal scale1000 /tmp/isopipe_aerial1000.txt
if [ -x "$PY" ]; then
  $PY $PEERS/bal_ceres.py /tmp/isopipe_aerial1000.txt --mode colmap --solver sparse_schur --threads 1 --iters 5 --fixed-iters | grep -E "PER ITERATION"
fi
target/release/examples/bal --input /tmp/isopipe_aerial1000.txt --iters 5 --threads 1 | grep -o "iter_ms=[0-9.]*" | tr '\n' ' '
echo
# 4. The image front end on the 18 real brighton_beach frames, side by side with pycolmap
#    (CPU SIFT extraction, exhaustive and spatial matching with geometric verification).
BB=../shared/data/brighton_beach/images
if [ -d "$BB" ]; then
  echo "load: $(cut -d' ' -f1-3 /proc/loadavg)"
  target/release/examples/frontend_bench "$BB" --exhaustive-sample 0 --below 10 --above 10
  if [ -x "$PY" ]; then
    echo "load: $(cut -d' ' -f1-3 /proc/loadavg)"
    $PY $PEERS/colmap_pipeline_bench.py "$BB" /tmp/isopipe_colmap_bb --first-octave 0 2>/dev/null | grep -E "^(extract|match)"
    $PY benches/colmap_inliers.py /tmp/isopipe_colmap_bb/exhaustive.db
  fi
fi
if [ "${SCALE:-1}" = 1 ]; then
  BIN=target/release/examples bash benches/bal49.sh
  BIN=target/release/examples CERES_ITERATIVE_MAX=${CERES_ITERATIVE_MAX:-30} bash benches/scale.sh
  BIN=target/release/examples bash benches/growth.sh
fi
if [ "${TARGETS:-0}" = 1 ] && [ -x "$PY" ]; then
  [ -f /tmp/isopipe_scale10000.bal.txt ] || target/release/examples/sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt
  BIN=target/release/examples ROUNDS=${ROUNDS:-16} bash benches/targets.sh
fi
