#!/bin/sh
# The matching test sets (never trained on) and the classical baselines' table:
#   sh tools/match_testsets.sh OUT [PAIRS]
# OUT/{human,animal}_{clean,topo,partial,rotated}/ (PAIRS pairs each, default 10, split test, seed 1)
# and OUT/real/ (the real meshes of ../shared/data/meshes that articulate, two bends each), then
# every baseline scored on every set: OUT/baselines.md and OUT/<set>/pck.svg. Finished sets are
# skipped, so an interrupted run resumes.
set -e
OUT=${1:?usage: match_testsets.sh OUT [PAIRS]}
PAIRS=${2:-10}
SF=${SHAPEFLOW:-build/shapeflow}
MESHES=${MESHES:-../shared/data/meshes}
THREADS=${THREADS:-2}
mkdir -p "$OUT"
for class in human animal; do
  for v in clean topo partial rotated; do
    d="$OUT/${class}_$v"
    [ -f "$d/manifest.json" ] && continue
    case $v in clean) f="";; topo) f="--topo";; partial) f="--partial";; rotated) f="--rotate";; esac
    $SF match data --class $class --pairs "$PAIRS" --split test --seed 1 $f --preview --threads "$THREADS" -o "$d"
  done
done
if [ ! -f "$OUT/real/manifest.json" ]; then
  real=""
  for m in bull.off cow.off dino.off elk.off hand.off hippo1.ply; do [ -f "$MESHES/$m" ] && real="$real $MESHES/$m"; done
  $SF match real $real --pairs-per-mesh 2 --seed 1 --preview --threads "$THREADS" -o "$OUT/real"
fi
echo "| test set | pairs | method | mean geodesic error | / diameter | AUC | s / pair |" > "$OUT/baselines.md"
echo "|---|---|---|---|---|---|---|" >> "$OUT/baselines.md"
for d in "$OUT"/*/; do
  d=${d%/}; name=$(basename "$d")
  [ -f "$d/manifest.json" ] || continue
  $SF match eval --dir "$d" --methods rigid,wks,zoomout --threads "$THREADS" --svg "$d/pck.svg" --json > "$d/eval.json"
  python3 - "$d/eval.json" "$name" >> "$OUT/baselines.md" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
for m in r["methods"]:
    print("| %s | %d | %s | %.4f | %.4f | %.3f | %.2f |" % (sys.argv[2], r["pairs"], m["method"], m["mean_geodesic_error"], m["mean_error_over_diameter"], m["auc"], m["seconds_per_pair"]))
PY
done
cat "$OUT/baselines.md"
