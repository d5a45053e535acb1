#!/bin/sh
# The embedded flow model of the teaching page (examples/web/) and of engines that cannot hold
# F1-16's 160 MB: E1-16 (the same encoder and decoder as F1-16, a 4.3M-parameter fully connected
# part) trained on make demo's chair data with its recipe, stored in float16 (8.6 MB):
#     sh tools/web_model.sh WORK [STEPS]      -> tools/models/chair-E1-16.safetensors
# STEPS of 32 samples, default 700: make demo's F1-16 budget, so that the two compare.
# WORK gets the dataset (reused when there), the float32 model, its log and its test table
# (WORK/eval, beside kNN and the identity). Resumable: rerun after a crash or Ctrl-C.
set -eu
W=${1:?usage: web_model.sh WORK [STEPS]}
STEPS=${2:-700}
SF=${SHAPEFLOW:-build/shapeflow}
T=${THREADS:-2}
mkdir -p "$W"
$SF flow data --category chair --res 16 --shapes 40 --augment 0 --seed 1 --threads "$T" -o "$W/data"
if [ ! -f "$W/chair-E1-16.safetensors" ]; then
    resume=""
    [ -f "$W/chair-E1-16.last.ckpt" ] && resume=--resume
    $SF flow train --arch E1-16 --data "$W/data" --category chair --steps "$STEPS" --batch 32 --threads "$T" \
        --he-init --zero-output --lr 1e-3 --warmup 30 --clip-norm 10 --cosine --point-loss --val-every 100 $resume \
        -o "$W/chair-E1-16.safetensors"
    rm -f "$W/chair-E1-16.last.ckpt" "$W/chair-E1-16.best.ckpt"
fi
[ -f "$W/eval/table_scan.csv" ] || $SF flow eval --data "$W/data" --models "$W/chair-E1-16.safetensors" --knn --category chair --threads "$T" -o "$W/eval"
cat "$W/eval/table_mesh.md" "$W/eval/table_points.md" "$W/eval/table_scan.md"
$SF ckpt half "$W/chair-E1-16.safetensors" -o tools/models/chair-E1-16.safetensors
ls -l tools/models/chair-E1-16.safetensors
