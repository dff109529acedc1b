#!/usr/bin/env bash
# Method 2's mounting folded into the exposures' rows of S (Problem::derived_links) against
# the build before it and Ceres, in one run, 1 thread unless THREADS is set:
#   the 10,000-image ISO block, isopipe iterative Schur to convergence (both builds, their
#   order alternating by round); Ceres iterative Schur, its best solver on the block's BAL
#   version, 5 fixed iterations; ROUNDS rounds (default 3);
#   then the growth curve of the new build (1k, 5k, 10k images, iterative Schur).
# Usage: BASE_BIN=dir NEW_BIN=dir benches/fold_mounting.sh   (each dir holds the release
# `iso_scale` example; /tmp/isopipe_scale10000.bal.txt written by
# `sim_to_bal scale10000 /tmp/isopipe_scale10000.bal.txt`; ../shared/peers/setup.sh once).
# The same as benches/iso_vs_ceres.sh, which it calls.
exec "$(dirname "$0")/iso_vs_ceres.sh" "$@"
