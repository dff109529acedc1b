#!/usr/bin/env bash
# Sharded features and matches of a rendered block as Slurm array jobs on the one-node local
# cluster (scripts/slurm-local.sh), against the same stages in one process: wall times, and
# whether the features, matches and tracks are byte-identical (not a test; figures in README,
# Scale: sharded stages).
#
#   benches/shard_slurm.sh BLOCK_DIR [FEATURE_SHARDS [MATCH_SHARDS]]
#
# BLOCK_DIR holds a rendered block's pipeline.toml (`isopipe simulate … --render`); without
# one, benches/rendered_322.toml is rendered into it at 1/25 scale with 1,500 keypoints per
# frame. Its workspace `work` is rebuilt. ISOPIPE selects the binary (default
# target/release/isopipe).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
blk="$1"
fshards="${2:-8}"
mshards="${3:-8}"
isopipe="${ISOPIPE:-$here/target/release/isopipe}"
eval "$("$here/scripts/slurm-local.sh" start)"
export SLURM_CONF
if [ ! -f "$blk/pipeline.toml" ]; then
  "$isopipe" -q simulate --block "$here/benches/rendered_322.toml" --render --scale 25 --out "$blk" >/dev/null
  sed -i 's/max_keypoints = 16000/max_keypoints = 1500/; s/min_keypoints = 2000/min_keypoints = 600/;
    s/coarse_keypoints = 1500/coarse_keypoints = 600/' "$blk/pipeline.toml"
fi
cd "$blk"
rm -rf work ref
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
echo "machine: $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg); $(ls frames | wc -l) frames"
"$isopipe" -q run -c pipeline.toml --until ingest >/dev/null
t=$(now); "$isopipe" -q run -c pipeline.toml --only features >/dev/null; echo "features, one process: $(since "$t") s"
"$isopipe" -q run -c pipeline.toml --only pairs >/dev/null
t=$(now); "$isopipe" -q run -c pipeline.toml --only matches >/dev/null; echo "matches, one process: $(since "$t") s"
"$isopipe" -q run -c pipeline.toml --only tracks >/dev/null
mkdir ref && cp -r work/features work/matches work/tracks ref/
for stage in features matches; do
  n=$fshards; [ "$stage" = matches ] && n=$mshards
  t=$(now)
  "$isopipe" shard plan -c pipeline.toml --stage "$stage" --shards "$n" >/dev/null
  job=$("$isopipe" -q shard run -c pipeline.toml --stage "$stage" --executor slurm --wait)
  "$isopipe" shard merge -c pipeline.toml --stage "$stage" >/dev/null
  echo "$stage, $n Slurm array tasks (job $job) and merge: $(since "$t") s"
done
"$isopipe" status -c pipeline.toml | head -5
"$isopipe" -q run -c pipeline.toml --only tracks >/dev/null
same=yes
for f in ref/features/*.feat ref/features/frames.json ref/matches/matches.json ref/matches/heading_flips.json \
  ref/tracks/observations.csv; do
  cmp -s "$f" "work/${f#ref/}" || { echo "DIFFERS: ${f#ref/}"; same=no; }
done
echo "byte-identical (feature files, frames.json, matches.json, heading_flips.json, tracks): $same"
echo "tracks: $(($(wc -l <work/tracks/observations.csv) - 1)) observations"
[ "$same" = yes ]
