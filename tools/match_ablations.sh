#!/bin/sh
# The ablations of the supplementary's Tables 2 and 3 on our data, each variant trained with the
# same budget, data and seed, then scored by `match eval --dir` (the whole sf_match pipeline):
#   sh tools/match_ablations.sh WORK SETS [MINUTES] [VARIANTS]
# WORK holds the training data of tools/match_model.sh (made there if missing) and the models;
# SETS the test sets of tools/match_testsets.sh. VARIANTS (default all): full (4 levels), levels3,
# levels2, levels1 (the vertices alone, dense maps), nodeform (the association network alone),
# norecon (no self-reconstruction loss), axisangle (rotations as axis-angle instead of 6-D).
# Every variant is scored without fine-tuning; FT=N (default 0) also scores it after N epochs of
# per-pair fine-tuning (about 4x the time; the fine-tuning ablation itself is the results table's
# pair of columns). Writes SETS/ablations.md (a row a variant and set) and SETS/ablations_table.md (a
# row a variant, with its steps and its validation error at equal steps). Resumable: a variant whose training finished
# (WORK/ablations/VARIANT.done) is not trained again, answers already on disk are reused.
set -e
W=${1:?usage: match_ablations.sh WORK SETS [MINUTES] [VARIANTS]}
SETS=${2:?usage: match_ablations.sh WORK SETS [MINUTES] [VARIANTS]}
MIN=${3:-20}
VARIANTS=${4:-full levels3 levels2 levels1 nodeform norecon axisangle}
SF=${SHAPEFLOW:-build/shapeflow}
THREADS=${THREADS:-2}
EVAL_SETS=${EVAL_SETS:-human_clean human_topo animal_clean real}
FT=${FT:-0}
mkdir -p "$W/ablations"
DATA_ONLY=1 sh tools/match_model.sh "$W"
for v in $VARIANTS; do
  case $v in
    full) f="";; levels3) f="--levels 3";; levels2) f="--levels 2";; levels1) f="--levels 1";;
    nodeform) f="--no-deformation";; norecon) f="--no-reconstruction";; axisangle) f="--rotation axis-angle";;
    *) echo "unknown variant $v"; exit 2;;
  esac
  m="$W/ablations/$v.safetensors"
  if [ ! -f "$W/ablations/$v.done" ]; then
    R=""
    [ -f "$W/ablations/$v.last.safetensors" ] && R=--resume
    $SF match train --data "$W/human_train,$W/animal_train" --val "$W/human_val,$W/animal_val" --val-pairs 16 \
      --minutes "$MIN" --threads "$THREADS" --seed 1 $f $R -o "$m"
    touch "$W/ablations/$v.done"
  fi
  for s in $EVAL_SETS; do
    [ -f "$SETS/$s/manifest.json" ] || continue
    methods="abl_${v}_0"
    if [ "$FT" -gt 0 ]; then
      $SF match eval --dir "$SETS/$s" --methods "abl_${v}_0" --net-name "abl_${v}_0" --model "$m" --finetune 0 --threads "$THREADS" --json > /dev/null
      $SF match eval --dir "$SETS/$s" --methods "abl_${v}_0,abl_${v}" --net-name "abl_$v" --model "$m" --finetune "$FT" \
        --threads "$THREADS" --json > "$SETS/$s/ablation_$v.json"
    else
      $SF match eval --dir "$SETS/$s" --methods "abl_${v}_0" --net-name "abl_${v}_0" --model "$m" --finetune 0 \
        --threads "$THREADS" --json > "$SETS/$s/ablation_$v.json"
    fi
  done
done
md="$SETS/ablations.md"
echo "| variant | test set | error, no fine-tuning | AUC | cycle error | error, $FT epochs | AUC, $FT epochs |" > "$md"
echo "|---|---|---|---|---|---|---|" >> "$md"
for v in $VARIANTS; do
  for s in $EVAL_SETS; do
    [ -f "$SETS/$s/ablation_$v.json" ] || continue
    python3 - "$SETS/$s/ablation_$v.json" "$v" "$s" >> "$md" <<'PY'
import json, sys
r = {m["method"]: m for m in json.load(open(sys.argv[1]))["methods"]}
v = sys.argv[2]
a, b = r["abl_%s_0" % v], r.get("abl_%s" % v)
ft = "| %.4f | %.3f |" % (b["mean_geodesic_error"], b["auc"]) if b else "| - | - |"
print("| %s | %s | %.4f | %.3f | %.4f %s" % (v, sys.argv[3], a["mean_geodesic_error"], a["auc"], a["cycle_error"], ft))
PY
  done
done
# The same figures as one row a variant (the README's layout), with the steps each variant's
# training reached (the model file's metadata): SETS/ablations_table.md
python3 - "$W/ablations" "$SETS" "$FT" "$EVAL_SETS" $VARIANTS > "$SETS/ablations_table.md" <<'PY'
import json, os, struct, sys
models, sets, ft, eval_sets, variants = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4].split(), sys.argv[5:]
def steps(path):
    try:
        with open(path, "rb") as f:
            n = struct.unpack("<Q", f.read(8))[0]
            return json.loads(f.read(n)).get("__metadata__", {}).get("steps", "-")
    except (OSError, ValueError, struct.error):
        return "-"
def validations(v):   # (step, validation geodesic error) of each validation of the variant's training
    try:
        rows = [json.loads(l) for l in open(os.path.join(models, v + ".log.jsonl"))]
    except (OSError, ValueError):
        return []
    return [(r["step"], r["val_geodesic_error"]) for r in rows if r.get("event") == "validation" and "val_geodesic_error" in r]
# The validation error at the last step every variant reached: the variants compared at equal
# steps, where the test columns compare them at equal time (a cheaper step buys more steps).
logs = {v: validations(v) for v in variants}
common = min((max(s for s, _ in l) for l in logs.values() if l), default=0)
def val_at(v):
    e = [err for s, err in logs[v] if s <= common]
    return "%.4f" % e[-1] if e else "-"
def val_last(v):
    return "%.4f (%d)" % (logs[v][-1][1], logs[v][-1][0]) if logs[v] else "-"
print("| variant | " + " | ".join(s.replace("_", " ") for s in eval_sets) + " | steps | validation error at step %d | at the last validation (step) |" % common)
print("|---|" + "---|" * len(eval_sets) + "---|---|---|")
for v in variants:
    cells = []
    for s in eval_sets:
        p = os.path.join(sets, s, "ablation_%s.json" % v)
        if not os.path.isfile(p):
            cells.append("-")
            continue
        r = {m["method"]: m for m in json.load(open(p))["methods"]}
        m = r.get("abl_%s" % v) if ft > 0 else None
        m = m or r["abl_%s_0" % v]
        cells.append("%.4f / %.3f" % (m["mean_geodesic_error"], m["auc"]))
    print("| %s | %s | %s | %s | %s |" % (v, " | ".join(cells), steps(os.path.join(models, v + ".safetensors")), val_at(v), val_last(v)))
PY
cat "$md" "$SETS/ablations_table.md"
