#!/usr/bin/env bash
# ISO at 10,000 images against a base build and Ceres, in one run, 1 thread unless THREADS is set:
#   the 10,000-image ISO block, isopipe iterative Schur to convergence (both builds, their
#   order alternating by round); Ceres iterative Schur, its best solver on the block's BAL
#   version, 5 fixed iterations, before and after the two builds (CERES_RUNS=1: before only);
#   ROUNDS rounds (default 3). A round's ratio is a build's ms per iteration over the mean of
#   the round's Ceres runs, so that a slow spell during one Ceres run counts half;
#   then (unless GROWTH=0) the growth curve of the new build (1k, 5k, 10k images, iterative
#   Schur).
# Usage: BASE_BIN=dir NEW_BIN=dir benches/iso_vs_ceres.sh   (each dir holds the release
# `iso_scale` example; /tmp/isopipe_scale10000.bal.txt written by
# `sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt`; ../shared/peers/setup.sh once).
# The rounds' lines go to stderr as they come; stdout ends with the per-round ratios and medians.
set -u
cd "$(dirname "$0")/.."
PY=${PEERS_PY:-/tmp/isopipe-peers/bin/python}
T=${THREADS:-1}
: "${BASE_BIN:?set BASE_BIN}" "${NEW_BIN:?set NEW_BIN}"
load() { echo "[load $(cut -d' ' -f1-3 /proc/loadavg)]"; }
rounds=$(mktemp)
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
  if [ "${CERES_RUNS:-2}" != 1 ]; then
    load; $PY ../shared/peers/bal_ceres.py /tmp/isopipe_scale10000.bal.txt --mode colmap --solver iterative_schur \
      --threads "$T" --iters 5 --fixed-iters | grep -E "PER ITERATION" | sed 's/^/ceres iterative_schur: /'
  fi
done | tee "$rounds" >&2
# (Not `tee /dev/stderr`: opening /dev/stderr on a redirected file starts a second offset at 0, and the
# rounds' lines and this summary then overwrite each other in the file.)
awk '
  # Per round: each build ms per iteration over the mean of the round Ceres minimizer ms per
  # iteration, and which build ran first after Ceres; then the medians over the rounds.
  /^--- scale10000 round/ { r = $4; pos = 0; cs[r] = 0; cn[r] = 0 }
  /ceres iterative_schur:/ { for (i = 1; i <= NF; i++) if ($i == "minimizer") { cn[r]++; cs[r] += $(i + 1)
    cl[r] = cl[r] (cn[r] > 1 ? ", " : "") $(i + 1) } }
  /^# isopipe/ { v = $3; pos++ }
  /^scale10000: images/ { match($0, /ms_per_iteration=[0-9.]+/); ms[v, r] = substr($0, RSTART + 17, RLENGTH - 17)
    first[r] = (pos == 1) ? v : first[r]; n = r }
  function median(v,   a, i, j, k, t) { k = 0; for (i = 1; i <= n; i++) a[++k] = ratio[v, i]
    for (i = 1; i <= k; i++) for (j = i + 1; j <= k; j++) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
    return (k % 2) ? a[(k + 1) / 2] : (a[k / 2] + a[k / 2 + 1]) / 2 }
  END { for (i = 1; i <= n; i++) { c = cs[i] / cn[i]; ratio["base", i] = ms["base", i] / c; ratio["new", i] = ms["new", i] / c }
    printf "summary: ratio to Ceres per round (base, new; first after Ceres; Ceres ms per iteration):\n"
    for (i = 1; i <= n; i++) printf "  round %d: base %.3f new %.3f (%s first; Ceres %s)\n", i, ratio["base", i], ratio["new", i], first[i], cl[i]
    for (i = 1; i <= n; i++) { if (ratio["base", i] <= 0.5) nb++; if (ratio["new", i] <= 0.5) nn++ }
    printf "summary: median base %.3f (<= 0.5 in %d of %d), new %.3f (<= 0.5 in %d of %d)\n", median("base"), nb, n, median("new"), nn, n }' "$rounds"
rm -f "$rounds"
[ "${GROWTH:-1}" = 0 ] && exit 0
load; echo "--- growth, new build"
for s in scale1000 scale5000 scale10000; do iso "$NEW_BIN" $s; load; done
