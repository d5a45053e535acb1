#!/bin/sh
# Rebuilds the shipped matching model, tools/models/match.safetensors:
#   sh tools/match_model.sh [WORK_DIR] [MINUTES]
# 1. the training data: `match data`, 160 pairs of each class from the training split (640
#    shapes) and 8 validation pairs of each class, 5,000 vertices (about 10 minutes on 2 cores);
# 2. `match train`, seed 1, MINUTES of training (default 45, as the shipped model) on THREADS threads
#    (default 2; the shipped model used 1, beside the ablation runs on the other core), float16 weights.
# DATA_ONLY=1 stops after step 1. Everything is resumable: finished data sets are skipped, and an interrupted training continues
# from WORK_DIR/match.last.safetensors. The model file records the command, the seed and the data.
set -e
W=${1:-build/match-model}
MIN=${2:-45}
SF=${SHAPEFLOW:-build/shapeflow}
THREADS=${THREADS:-2}
mkdir -p "$W"
for spec in "human train 160 11" "animal train 160 12" "human val 8 13" "animal val 8 14"; do
  set -- $spec
  d="$W/$1_$2"
  [ -f "$d/manifest.json" ] && continue
  rm -rf "$d"
  $SF match data --class "$1" --pairs "$3" --split "$2" --seed "$4" --threads "$THREADS" -o "$d"
done
[ -n "$DATA_ONLY" ] && exit 0   # DATA_ONLY=1: the training data alone (tools/match_ablations.sh)
R=""
[ -f "$W/match.last.safetensors" ] && R=--resume
if [ ! -f "$W/match.safetensors" ] || [ -n "$R" ]; then
  $SF match train --data "$W/human_train,$W/animal_train" --val "$W/human_val,$W/animal_val" --val-pairs 16 \
    --minutes "$MIN" --threads "$THREADS" --seed 1 --float16 $R -o "$W/match.safetensors"
fi
mkdir -p tools/models
cp "$W/match.safetensors" tools/models/match.safetensors
echo "tools/models/match.safetensors: $(wc -c < tools/models/match.safetensors) bytes"
