#!/bin/sh
# make demo: both systems end to end, on embedded defaults, in about 10 minutes on 2 cores.
#     sh tools/demo.sh [BUILD [EXAMPLES [OUT]]]   (BUILD: where make put the binaries, default build;
#                                                EXAMPLES: the example programs to run, default
#                                                all of BUILD/examples; OUT: default BUILD/demo)
# 1. Deformation flows: a small chair dataset, F1-16 trained for a few minutes, its test error
#    beside the identity's and kNN's (it must beat both), then a held-out chair as a mesh, a point
#    set and a depth scan deformed by each of the five attributes, 3 steps, as files and pictures.
# 2. Matching: a pair of generated humans, Y with its hands glued to its hips (topological noise)
#    and turned at random, matched by the shipped network with per-pair fine-tuning; its geodesic
#    error beside the rigid and ZoomOut baselines' (it must beat rigid), the color transfer and the
#    PCK curves.
# 3. The example programs, one concept each.
# Every stage keeps what it made: run it again after Ctrl-C or a crash and it goes on where it
# stopped (training resumes from its checkpoint). It exits non-zero when something did not learn.
# Environment: THREADS (default: the core count), FLOW_STEPS (F1-16's training steps of 32 samples,
# default 700: about 6 minutes on 2 cores; steps, not minutes, so that every machine gets the same model),
# FINETUNE (matching epochs, default 50).
set -eu
B=${1:-build}
EXAMPLES=${2:-}
OUT=${3:-$B/demo}
SF=$B/shapeflow
T=${THREADS:-$(nproc 2>/dev/null || echo 2)}
FLOW_STEPS=${FLOW_STEPS:-700}
FINETUNE=${FINETUNE:-50}
[ -x "$SF" ] || { echo "demo: $SF is missing (make demo builds it)" >&2; exit 1; }
mkdir -p "$OUT/flow" "$OUT/match"
T0=$(date +%s)
TIMES="$OUT/times.txt"
: > "$TIMES"
stage_t=$T0
if [ -t 1 ]; then stage() { printf '\n\033[1m== %s\033[0m\n' "$*"; }; else stage() { printf '\n== %s\n' "$*"; }; fi
took() {   # took LABEL: the wall time since the last call, kept for the summary
    now=$(date +%s)
    printf '%-34s %4d s\n' "$1" $((now - stage_t)) >> "$TIMES"
    stage_t=$now
}
fail() { echo "demo: FAILED: $*" >&2; exit 1; }
# mean_of CSV COLUMN: the "mean" row's value of a column of a flow eval table
mean_of() { awk -F, -v col="$2" 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == col) c = i } $1 == "mean" { print $c }' "$1"; }

# --- 1. deformation flows ------------------------------------------------------------------------
F=$OUT/flow
stage "1/3 deformation flows: 40 procedural chairs (mesh, point set and depth scan inputs; 29 train, 3 val, 8 test)"
$SF flow data --category chair --res 16 --shapes 40 --augment 0 --seed 1 --threads "$T" -o "$F/data"
took "flow: dataset"

stage "1/3 training F1-16 for $FLOW_STEPS steps of 32 (the paper's network at 16^3, by where it moves the points; about 6 min; Ctrl-C keeps the last step)"
if [ ! -f "$F/chair-F1-16.safetensors" ]; then
    resume=""
    [ -f "$F/chair-F1-16.last.ckpt" ] && resume=--resume
    $SF flow train --arch F1-16 --data "$F/data" --category chair --steps "$FLOW_STEPS" --batch 32 --threads "$T" \
        --he-init --zero-output --lr 1e-3 --warmup 30 --clip-norm 10 --cosine --point-loss --val-every 100 $resume \
        -o "$F/chair-F1-16.safetensors"
    rm -f "$F/chair-F1-16.last.ckpt" "$F/chair-F1-16.best.ckpt"
else echo "flow train: $F/chair-F1-16.safetensors is there"; fi
took "flow: training F1-16"

stage "1/3 test error (shapes no model saw), cube edges x 10^-2: F1-16 against the identity and kNN"
[ -f "$F/eval/table_scan.csv" ] || $SF flow eval --data "$F/data" --models "$F/chair-F1-16.safetensors" --knn --category chair \
    --threads "$T" -o "$F/eval"
# every input type has the same test samples (400), so the pooled error is the mean of the three
{
    printf '%-8s %10s %10s %10s %10s\n' input identity kNN F1-16 "fit floor"
    for typ in mesh points scan; do
        csv=$F/eval/table_$typ.csv
        printf '%-8s %10s %10s %10s %10s\n' "$typ" "$(mean_of "$csv" identity)" "$(mean_of "$csv" kNN)" "$(mean_of "$csv" F1-16)" "$(mean_of "$csv" "fit floor")"
    done
} | awk '{ print } NR > 1 { n++; for (i = 2; i <= 5; i++) s[i] += $i }
    END { printf "%-8s %10.4f %10.4f %10.4f %10.4f\n", "all", s[2] / n, s[3] / n, s[4] / n, s[5] / n }' > "$F/errors.txt"
cat "$F/errors.txt"
took "flow: evaluation"
# it learned: below the identity on every input type, and below kNN over all the test samples
awk '$1 != "input" && $4 >= $2 { bad = 1 } $1 == "all" && $4 >= $3 { bad = 1 } END { exit bad }' "$F/errors.txt" ||
    fail "F1-16 did not beat the identity on every input type and kNN over all the test samples (see $F/errors.txt)"

stage "1/3 a test chair as a mesh, a point set and a depth scan, each attribute, 3 steps"
shape_id=""
for id in $(seq 0 39); do
    [ "$($SF flow shape --category chair --id $id --shapes 40 --split -o "$F/chair.ply")" = test ] && { shape_id=$id; break; }
done
[ -n "$shape_id" ] || fail "no test chair"
$SF flow shape --category chair --id "$shape_id" --shapes 40 --points 2048 -o "$F/chair-points.ply"
$SF scan "$F/chair.ply" --camera 1.3,0.8,1.1 --stride 4 -o "$F/chair-scan.ply"
mkdir -p "$F/deformed"
for typ in mesh points scan; do
    case $typ in mesh) in=$F/chair.ply;; points) in=$F/chair-points.ply;; scan) in=$F/chair-scan.ply;; esac
    $SF deform "$F/chair-F1-16.safetensors" "$in" --type $typ --attr all --steps 3 --every-step --threads "$T" \
        --grid "$F/deform_$typ.png" -o "$F/deformed/chair-$typ.ply"
done
took "flow: deforming"

# --- 2. matching -----------------------------------------------------------------------------------
M=$OUT/match
stage "2/3 matching: two generated humans, Y with hands glued to its hips and turned at random"
[ -f "$M/pairs/pair_0000/gt.txt" ] || $SF match data --class human --pairs 1 --verts 5000 --topo --rotate --split test --seed 1 -o "$M/pairs"
P=$M/pairs/pair_0000
took "match: the pair"

stage "2/3 the shipped network with $FINETUNE epochs of fine-tuning on the pair"
if [ ! -f "$P/corr_net.txt" ]; then
    t0=$(date +%s)
    $SF match "$P/x.ply" "$P/y.ply" --finetune "$FINETUNE" --threads "$T" --png "$M/transfer.png" \
        --reverse "$P/corr_net_yx.txt" -o "$P/corr_net.txt"
    echo $(( $(date +%s) - t0 )) > "$P/corr_net.seconds"   # for the table's time column
fi
took "match: network + fine-tuning"

stage "2/3 geodesic error (mean / sqrt(area)) and PCK against the rigid and ZoomOut baselines"
$SF match eval --dir "$M/pairs" --methods rigid,zoomout,net --md "$M/errors.md" --svg "$M/pck.svg" --json > "$M/errors.json"
cat "$M/errors.md"
# the mean geodesic errors of the pair by method, from the JSON
err_of() { tr '{' '\n' < "$M/errors.json" | awk -v m="\"method\":\"$1\"" 'index($0, m) { if (match($0, /"mean_geodesic_error":[0-9.eE+-]+/)) { print substr($0, RSTART + 22, RLENGTH - 22); exit } }'; }
net_err=$(err_of net); rigid_err=$(err_of rigid)
echo "network $net_err, rigid $rigid_err"
took "match: evaluation"
awk -v n="$net_err" -v r="$rigid_err" 'BEGIN { exit !(n != "" && r != "" && n + 0 < r + 0) }' || fail "the network did not beat the rigid baseline on the pair"

# --- 3. the example programs -----------------------------------------------------------------------
stage "3/3 the example programs (examples/, one concept each)"
[ -n "$EXAMPLES" ] || EXAMPLES=$(cd "$B/examples" && ls)
for e in $EXAMPLES; do
    echo "-- $e"
    case $e in
    09_deform) "$B/examples/$e" "$F/chair-F1-16.safetensors" || fail "example $e" ;;   # the model trained above
    *) "$B/examples/$e" || fail "example $e" ;;
    esac
done
took "examples"

# --- summary ---------------------------------------------------------------------------------------
total=$(( $(date +%s) - T0 ))
stage "done in $total s"
cat "$TIMES"
cat <<EOF

What was made (in $OUT):
  flow/chair-F1-16.safetensors   the trained network (shapeflow flow info shows its metadata)
  flow/errors.txt                its test error against the identity and kNN (flow/eval: per attribute)
  flow/deform_mesh.png           a test chair, each attribute, steps 0..3 (also deform_points, deform_scan)
  flow/deformed/                 every deformed shape (PLY)
  match/transfer.png             X colored by position, Y colored through the correspondence
  match/pck.svg, errors.md       PCK curves and the errors of the network, rigid and ZoomOut
  match/pairs/pair_0000/         the pair, its ground truth and each method's correspondence

Going further:
  all four categories, the paper's tables:  sh tools/reproduce_flow.sh reduced OUT   (about 2 hours)
  the matching tables:                      sh tools/match_testsets.sh SETS 10 && sh tools/match_results.sh SETS
  deform your own mesh:  $SF deform MODEL your.obj --attr comfortable+ --steps 2 -o out.obj
  match your own meshes: $SF match a.obj b.obj --png transfer.png -o corr.txt
  the API in an engine:  README.md, "Use it in your program"; examples/ are one-file programs
  the teaching page:     make wasm && python3 -m http.server, then open http://localhost:8000/examples/web/
EOF
