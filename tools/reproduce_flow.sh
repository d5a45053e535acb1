#!/bin/sh
# The deformation-flow experiments of seed 001 (Tables 2-4, the kNN sweep, Fig. 5, Fig. 6 d, e, the
# Bernstein/B-spline comparison) on the procedural data, in one resumable run:
#     sh tools/reproduce_flow.sh quick|reduced|full OUT_DIR
# Every stage skips what is already there (a model file, a finished table), and a stage that was
# interrupted resumes from its checkpoint, so rerunning after a crash or Ctrl-C continues.
# OUT_DIR gets table_mesh.csv, table_points.csv, table_scan.csv (and .md), knn_sweep.csv, knn.json,
# robust_noise.csv/.svg, robust_missing.csv/.svg, fig5_chair.png, bernstein/ and models/ (with the
# training logs; the checkpoints are removed once a model is done).
#   quick     one category (chair), F1-16 and kNN, identity, fit floor: ~15 minutes on 2 cores
#   reduced   all four categories with F1-16, F2-16 and kNN; the chair with all eight networks
#             (F1/F2 at 16 and 32, S1-32, S2-32, three fine-tuned F2-32): ~2 hours on 2 cores
#   full      the paper's scale (400 shapes a category, 64 epochs a network): for bigger machines;
#             THREADS, and MPIRUN="mpirun -np N" with build/shapeflow-mpi for a cluster
# Environment: SHAPEFLOW (the binary, default build/shapeflow), THREADS (default 2), FLOW16, FLOW32
# (existing dataset dirs to reuse instead of generating: they must match the protocol's options,
# which flow data checks; DATA32_CATS=all when FLOW32 holds every category), HP (the training hyper-parameters, see below), MINUTES_SCALE (multiplies
# every training budget, e.g. 0.2 for a smoke run).
set -eu
PROTOCOL=${1:?usage: reproduce_flow.sh quick|reduced|full OUT_DIR}
OUT=${2:?usage: reproduce_flow.sh quick|reduced|full OUT_DIR}
SF=${SHAPEFLOW:-build/shapeflow}
T=${THREADS:-2}
SCALE=${MINUTES_SCALE:-1}
RUN=${MPIRUN:-}
# The paper's Adam (beta1 0.5) at lr 5e-4 with He weights, zero-initialized prediction layers, a
# 100-step warm-up and the gradient norm clipped at 10 (a few times its usual size; the flows are
# learned in voxels): measured better than the paper's N(0, 0.015) at 2e-4 for budgets of minutes,
# and without warm-up and clipping runs blew up (README, "Flow system"); HP="" gives the paper's.
HP=${HP---he-init --zero-output --lr 5e-4 --warmup 100 --clip-norm 10}
mkdir -p "$OUT/models"
log() { echo "[reproduce_flow $(date +%H:%M:%S)] $*" >&2; }
[ -x "$SF" ] || { echo "reproduce_flow: $SF is missing: run make first" >&2; exit 1; }

case $PROTOCOL in
quick)   SHAPES=40;  AUG=3; CATS16="chair"; CATS32=""; M16=8; M32=0; MFT=0; BERN=0; MAXPT=0; ROBUST=0 ;;
reduced) SHAPES=100; AUG=7; CATS16="chair car shoe airplane"; CATS32="chair"; M16=5; M32=6; MFT=2; BERN=4.5; MAXPT=300; ROBUST=60 ;;
full)    SHAPES=400; AUG=7; CATS16="chair car shoe airplane"; CATS32="chair car shoe airplane"; M16=600; M32=1500; MFT=120; BERN=600; MAXPT=0; ROBUST=200 ;;
*) echo "reproduce_flow: unknown protocol '$PROTOCOL' (quick, reduced, full)" >&2; exit 2 ;;
esac
mins() { awk -v m="$1" -v s="$SCALE" 'BEGIN { v = m * s; if (v < 0.05) v = 0.05; printf "%.3f", v }'; }

# --- data ---------------------------------------------------------------------------------------
D16=${FLOW16:-$OUT/data16}
D32=${FLOW32:-$OUT/data32}
cats_arg() { if [ "$(echo $1 | wc -w)" -gt 1 ]; then echo all; else echo $1; fi; }
log "data: $D16 (16^3)"
$SF flow data --category $(cats_arg "$CATS16") --res 16 --shapes $SHAPES --augment $AUG --seed 1 --threads $T -o "$D16"
if [ -n "$CATS32" ]; then
    log "data: $D32 (32^3)"
    $SF flow data --category ${DATA32_CATS:-$(cats_arg "$CATS32")} --res 32 --shapes $SHAPES --augment $AUG --seed 1 --threads $T -o "$D32"
fi
if [ "$BERN" != 0 ]; then
    log "data: $OUT/data16-bernstein"
    $SF flow data --category chair --res 16 --shapes $SHAPES --augment $AUG --seed 1 --basis bernstein --threads $T -o "$OUT/data16-bernstein"
fi

# --- training -----------------------------------------------------------------------------------
# train NAME ARCH DATA CATEGORY MINUTES [extra options]: skipped when models/NAME.safetensors exists
train() {
    name=$1; arch=$2; data=$3; cat=$4; m=$5; shift 5
    model="$OUT/models/$name.safetensors"
    if [ -f "$model" ]; then log "train $name: done"; return 0; fi
    resume=""
    [ -f "$OUT/models/$name.last.ckpt" ] && resume=--resume
    log "train $name: $arch on $cat, $(mins $m) minutes"
    $RUN $SF flow train --arch $arch --data "$data" --category $cat --minutes $(mins $m) --batch 8 --threads $T \
        --val-every ${VAL_EVERY:-100} --checkpoint-every 200 $resume "$@" -o "$model"
    rm -f "$OUT/models/$name.last.ckpt" "$OUT/models/$name.best.ckpt"
}
val_of() { $SF flow info "$OUT/models/$1.safetensors" | awk '$1 == "val_error" { print $2 }'; }

# the chair first, all of it, so that a run cut short still has one complete category
for cat in $CATS16; do
    train $cat-F1-16 F1-16 "$D16" $cat $M16 $HP
    case " $CATS32 " in *" $cat "*)
        train $cat-F2-16 F2-16 "$D16" $cat $M16 $HP
        train $cat-F1-32 F1-32 "$D32" $cat $M32 $HP
        train $cat-F2-32 F2-32 "$D32" $cat $(awk -v m=$M32 'BEGIN { print m * 1.3 }') $HP
        train $cat-S1-32 S1-32 "$D32" $cat $(awk -v m=$M32 'BEGIN { print m * 0.7 }') $HP
        train $cat-S2-32 S2-32 "$D32" $cat $(awk -v m=$M32 'BEGIN { print m * 0.7 }') $HP
        if [ "$MFT" != 0 ]; then
            # fine-tuning on one input type: the paper's lr 1e-6 against 1e-4, chosen on scans by validation
            train $cat-F2-32-fs-lr1e-6 F2-32 "$D32" $cat $MFT --finetune-from "$OUT/models/$cat-F2-32.safetensors" --types scan --lr 1e-6 --val-every 30
            train $cat-F2-32-fs-lr1e-4 F2-32 "$D32" $cat $MFT --finetune-from "$OUT/models/$cat-F2-32.safetensors" --types scan --lr 1e-4 --val-every 30
            a=$(val_of $cat-F2-32-fs-lr1e-6); b=$(val_of $cat-F2-32-fs-lr1e-4)
            FT_LR=$(awk -v a="$a" -v b="$b" 'BEGIN { print (b < a) ? "1e-4" : "1e-6" }')
            log "fine-tuning lr: $FT_LR (validation on scans: 1e-6 $a, 1e-4 $b)"
            echo "$FT_LR $a $b" > "$OUT/models/finetune_lr.txt"
            cp "$OUT/models/$cat-F2-32-fs-lr$FT_LR.safetensors" "$OUT/models/$cat-F2-32-fs.safetensors.tmp"
            mv "$OUT/models/$cat-F2-32-fs.safetensors.tmp" "$OUT/models/$cat-F2-32-fs.safetensors"
            train $cat-F2-32-fm F2-32 "$D32" $cat $MFT --finetune-from "$OUT/models/$cat-F2-32.safetensors" --types mesh --lr $FT_LR --val-every 30
            train $cat-F2-32-fp F2-32 "$D32" $cat $MFT --finetune-from "$OUT/models/$cat-F2-32.safetensors" --types points --lr $FT_LR --val-every 30
        fi ;;
    *)
        [ "$PROTOCOL" = quick ] || train $cat-F2-16 F2-16 "$D16" $cat $M16 $HP ;;
    esac
    if [ "$cat" = chair ] && [ "$BERN" != 0 ]; then
        train chair-F1-16-bernstein F1-16 "$OUT/data16-bernstein" chair $BERN $HP
    fi
done

# --- evaluation ---------------------------------------------------------------------------------
models=""
for f in "$OUT"/models/*.safetensors; do
    case $f in *-lr1e-*|*bernstein*) continue ;; esac
    models="$models${models:+,}$f"
done
data="$D16"
[ -n "$CATS32" ] && data="$D16,$D32"
extra=""
[ "$MAXPT" != 0 ] && extra="--max-per-type $MAXPT"
if [ ! -f "$OUT/table_scan.csv" ] || [ "$OUT/table_scan.csv" -ot "$(ls -t "$OUT"/models/*.safetensors | head -1)" ]; then
    log "eval: tables"
    $SF flow eval --data "$data" --models "$models" --knn $extra --threads $T --fig5 -o "$OUT"
fi
if [ "$ROBUST" != 0 ] && [ ! -f "$OUT/robust_missing.csv" ]; then
    log "eval: robustness (chair)"
    rm_models=$(echo "$models" | tr ',' '\n' | grep -E 'chair-(F2-32|S2-32)\.safetensors' | paste -sd, -)
    $SF flow eval --data "$D32,$D16" --models "$rm_models" --knn --category chair --types mesh --max-per-type 1 \
        --robustness --robust-samples $ROBUST --threads $T -o "$OUT/robustness"
    cp "$OUT"/robustness/robust_* "$OUT/"
fi
if [ "$BERN" != 0 ] && [ ! -f "$OUT/bernstein/table_mesh.csv" ]; then
    log "eval: Bernstein against B-spline (chair, F1-16)"
    $SF flow eval --data "$OUT/data16-bernstein" --models "$OUT/models/chair-F1-16-bernstein.safetensors" --category chair \
        $extra --threads $T -o "$OUT/bernstein"
    # a test chair (shape 3 of seed 1), subdivided to about 140k triangles so that a seam across a lattice plane shows
    $SF flow shape --category chair --id 3 --seed 1 --subdivide 2 -o "$OUT/bernstein/chair.obj"
    $SF deform "$OUT/models/chair-F1-16-bernstein.safetensors" "$OUT/bernstein/chair.obj" --attr comfortable+ --steps 3 \
        -o "$OUT/bernstein/chair-bernstein.obj" --png "$OUT/bernstein/seam-bernstein.png"
    $SF deform "$OUT/models/chair-F1-16.safetensors" "$OUT/bernstein/chair.obj" --attr comfortable+ --steps 3 \
        -o "$OUT/bernstein/chair-bspline.obj" --png "$OUT/bernstein/seam-bspline.png"
fi
log "done: $OUT/table_mesh.md, table_points.md, table_scan.md"
