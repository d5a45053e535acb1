#!/bin/sh
# The matching network against the classical baselines on the test sets of tools/match_testsets.sh:
#   sh tools/match_results.sh SETS [MODEL] [NAME] [FINETUNE]
# For every set of SETS: the network (MODEL, default the shipped tools/models/match.safetensors,
# fine-tuned FINETUNE epochs on each pair, default 50) under the method name NAME (default net),
# and without fine-tuning as NAME0; then every method's row (rigid, wks, zoomout, the network) and
# one PCK plot with all of them. Writes SETS/results_NAME.md (a row a method), SETS/results_NAME_table.md
# (a row a set, the README's table) and SETS/<set>/pck_NAME.svg. Answers
# already in a pair's directory (corr_METHOD.txt) are reused, so an interrupted run resumes.
set -e
SETS=${1:?usage: match_results.sh SETS [MODEL] [NAME] [FINETUNE]}
MODEL=${2:-tools/models/match.safetensors}
NAME=${3:-net}
FT=${4:-50}
SF=${SHAPEFLOW:-build/shapeflow}
THREADS=${THREADS:-2}
md="$SETS/results_$NAME.md"
echo "| test set | pairs | method | mean geodesic error | / diameter | AUC | cycle error | s / pair |" > "$md"
echo "|---|---|---|---|---|---|---|---|" >> "$md"
for d in "$SETS"/*/; do
  d=${d%/}; set_name=$(basename "$d")
  [ -f "$d/manifest.json" ] || continue
  $SF match eval --dir "$d" --methods "${NAME}0" --net-name "${NAME}0" --model "$MODEL" --finetune 0 --threads "$THREADS" --json > /dev/null
  $SF match eval --dir "$d" --methods "rigid,wks,zoomout,${NAME}0,$NAME" --net-name "$NAME" --model "$MODEL" --finetune "$FT" \
    --threads "$THREADS" --svg "$d/pck_$NAME.svg" --json > "$d/eval_$NAME.json"
  python3 - "$d/eval_$NAME.json" "$set_name" >> "$md" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
for m in r["methods"]:
    cy = "%.4f" % m["cycle_error"] if m["cycle_error"] >= 0 else "-"
    print("| %s | %d | %s | %.4f | %.4f | %.3f | %s | %.2f |" % (sys.argv[2], r["pairs"], m["method"], m["mean_geodesic_error"],
          m["mean_error_over_diameter"], m["auc"], cy, m["seconds_per_pair"]))
PY
done
# The same figures as one row a set (the README's layout): SETS/results_NAME_table.md
python3 - "$SETS" "$NAME" > "$SETS/results_${NAME}_table.md" <<'PY'
import json, os, sys
sets, name = sys.argv[1], sys.argv[2]
order = ["human_clean", "human_topo", "human_rotated", "human_partial",
         "animal_clean", "animal_topo", "animal_rotated", "animal_partial", "real"]
found = [s for s in sorted(os.listdir(sets)) if os.path.isfile(os.path.join(sets, s, "eval_%s.json" % name))]
print("| test set | rigid | WKS | ZoomOut | net, no fine-tuning | **net, fine-tuned** | net cycle error | net s / pair |")
print("|---|---|---|---|---|---|---|---|")
for s in sorted(found, key=lambda s: order.index(s) if s in order else len(order)):
    m = {r["method"]: r for r in json.load(open(os.path.join(sets, s, "eval_%s.json" % name)))["methods"]}
    cell = lambda k: "%.4f / %.3f" % (m[k]["mean_geodesic_error"], m[k]["auc"]) if k in m else "-"
    net = m.get(name, {})
    print("| %s | %s | %s | %s | %s | **%s** | %s | %s |" % (s.replace("_", " "), cell("rigid"), cell("wks"), cell("zoomout"),
          cell(name + "0"), cell(name), "%.4f" % net["cycle_error"] if net else "-",
          "%.1f" % net["seconds_per_pair"] if net else "-"))
PY
cat "$md" "$SETS/results_${NAME}_table.md"
