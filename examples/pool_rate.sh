#!/bin/bash
# The pool-rate experiment (issue 28 item 4): does Ours' advantage over O-Risk grow as logged occluded
# interactions get rarer in the training pool? Resumable: a step whose output exists is skipped.
#   examples/pool_rate.sh OUT [TAG ...]     TAG: 0, 0.05 (the --interaction-share) or nat (as the traffic makes it)
# Per tag: a 60-scene view-uncertainty pool at seed 300 (the shipped pool's seed; no evaluation corpus uses it),
# O-Risk (raw) and Ours (augmented) trained by the shipped recipe (stride 6, default preset, one thread), w_risk
# chosen per method on 8 critical validation scenes of seed 200 by the recorded criterion (riskmap tune w-risk),
# and the frontier of examples/pool_rate.toml. Then examples/pool_rate_table.py OUT prints the table.
# Cost per rate on 2 cores shared at load 12-19: a pool 1 min, O-Risk 1.3 min, Ours 24 min (its labels), the
# tuning about 6 min, the frontier 10 min.
set -euo pipefail
out=$1; shift
tags=("${@:-0 0.05 nat}")
here=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
pool="--family all --n 60 --seed 300 --scenes-per-map 10 --max-attempts 12 --pool view_uncertainty"
[ -f "$out/val/manifest.json" ] || riskmap scenes build --family critical --n 8 --seed 200 --scenes-per-map 1 \
  --out "$out/val" --quiet
for tag in ${tags[@]}; do
  share=(); [ "$tag" = nat ] || share=(--interaction-share "$tag")
  [ -f "$out/pool_$tag/manifest.json" ] || riskmap scenes build $pool "${share[@]}" --out "$out/pool_$tag" --quiet
  models="$out/models/$tag"
  mkdir -p "$models/ckpt"
  for kind in raw augmented; do
    [ -f "$models/ckpt/learned-$kind.pt" ] && continue
    riskmap train risk --data $kind --scenes "$out/pool_$tag" --step-stride 6 --threads 1 --workers 2 --quiet \
      --dataset-dir "$out/datasets" --out "$models/$kind" --recipe-note "pool: riskmap scenes build $pool ${share[*]}"
    cp "$models/$kind/learned-$kind.pt" "$models/ckpt/"
  done
  [ -f "$out/tune_$tag/selection.json" ] || RISKMAP_RISK_CHECKPOINT_DIR="$models/ckpt" riskmap tune w-risk \
    --scenes "$out/val" --out "$out/tune_$tag" --grid 1 2 4 --method ours --also o-risk --quiet
  [ -f "$out/frontier_$tag/frontier.json" ] || RISKMAP_RISK_CHECKPOINT_DIR="$models/ckpt" riskmap frontier \
    "$here/examples/pool_rate.toml" --out "$out/frontier_$tag" --quiet
done
