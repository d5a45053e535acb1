#!/bin/sh
# The command-line tool end to end, on shapes written here: exit codes (0 ok, 1 failed, 2 bad
# usage), outputs, and that a failing command leaves an existing output file alone. Prints
# "PASS name" / "FAIL name" lines like the C tests. Usage: tests/test_cli.sh BUILD
sf=$1/shapeflow
dir=$(mktemp -d); trap 'rm -rf "$dir"' EXIT
check() { if [ "$2" = "$3" ]; then echo "PASS cli_$1"; else echo "FAIL cli_$1 (got '$2', want '$3')"; fi; }

# an octahedron, and the same one stretched along x
printf 'v 1 0 0\nv -1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nv 0 0 -1\nf 1 3 5\nf 3 2 5\nf 2 4 5\nf 4 1 5\nf 3 1 6\nf 2 3 6\nf 4 2 6\nf 1 4 6\n' > "$dir/a.obj"
sed 's/^v 1 0 0/v 1.2 0 0/; s/^v -1 0 0/v -1.2 0 0/' "$dir/a.obj" > "$dir/b.obj"
printf 'garbage\n' > "$dir/bad.obj"

"$sf" voxelize "$dir/a.obj" --res 16 --fill -o "$dir/a.binvox" --json > "$dir/v.json"; check voxelize_ok $? 0
grep -q '"res":16' "$dir/v.json" && ! grep -q '"occupied":0,' "$dir/v.json"; check voxelize_json $? 0
head -c 9 "$dir/a.binvox" | grep -q '#binvox 1'; check voxelize_binvox $? 0
"$sf" voxelize "$dir/a.obj" -o "$dir/x.binvox" 2>/dev/null; check voxelize_no_res $? 2
cp "$dir/a.binvox" "$dir/keep.binvox"
"$sf" voxelize "$dir/bad.obj" --res 8 -o "$dir/keep.binvox" 2>/dev/null; check voxelize_bad_mesh $? 1
cmp -s "$dir/a.binvox" "$dir/keep.binvox"; check voxelize_keeps_file $? 0

"$sf" scan "$dir/a.obj" --camera 0,0,4 --size 64x48 -o "$dir/s.ply" --json > "$dir/s.json"; check scan_ok $? 0
grep -q '"rays":3072' "$dir/s.json" && ! grep -q '"points":0,' "$dir/s.json"; check scan_json $? 0
"$sf" scan "$dir/a.obj" --seed 3 --stride 8 -o "$dir/s2.ply" > /dev/null; check scan_default_camera $? 0
"$sf" scan "$dir/a.obj" --fov 200 -o "$dir/s3.ply" 2>/dev/null; check scan_bad_fov $? 2

"$sf" ffd fit "$dir/a.obj" "$dir/b.obj" --res 8 -o "$dir/f.safetensors" --json > "$dir/f.json"; check ffd_fit_ok $? 0
grep -q '"converged":true' "$dir/f.json"; check ffd_fit_json $? 0
"$sf" ffd apply "$dir/a.obj" --flow "$dir/f.safetensors" -o "$dir/c.obj" > /dev/null; check ffd_apply_ok $? 0
# the fitted flow moves a's vertices (nearly) onto b's: compare the first coordinate
x=$(grep '^v ' "$dir/c.obj" | head -1 | awk '{ d = $2 - 1.2; if (d < 0) d = -d; print (d < 0.01) ? "close" : $2 }')
check ffd_roundtrip "$x" close
"$sf" ffd fit "$dir/a.obj" "$dir/bad.obj" --res 8 -o "$dir/g.safetensors" 2>/dev/null; check ffd_fit_bad $? 1
"$sf" ffd apply "$dir/a.obj" --flow "$dir/a.binvox" -o "$dir/d.obj" 2>/dev/null; check ffd_apply_not_a_flow $? 1
"$sf" ffd fit "$dir/a.obj" "$dir/b.obj" --res 8 --basis cubic -o "$dir/g.safetensors" 2>/dev/null; check ffd_bad_basis $? 2
"$sf" ffd fit "$dir/a.obj" "$dir/b.obj" --res 8 --smoothness 0.03 -o "$dir/h.safetensors" --json > "$dir/h.json"; check ffd_fit_smoothness $? 0
"$sf" ffd fit "$dir/a.obj" "$dir/b.obj" --res 8 --smoothness -1 -o "$dir/h.safetensors" 2>/dev/null; check ffd_fit_bad_smoothness $? 2
"$sf" ckpt info "$dir/f.safetensors" | grep -q 'basis = bspline'; check ffd_flow_metadata $? 0

# --- the flow dataset: generation, resume, other options refused, a broken shard made again,
# statistics, the attribute table, previews
fd="$dir/fd"
"$sf" flow data --category chair --res 16 --shapes 3 --types mesh --augment 1 --per-shard 2 -o "$fd" > "$dir/fd.out" 2>&1; check flow_data_ok $? 0
ls "$fd/chair" | tr '\n' ' ' | grep -qx 'test-0000.safetensors train-0000.safetensors '; check flow_data_shards $? 0
"$sf" ckpt info "$fd/chair/train-0000.safetensors" | grep -q 'format = shapeflow-flow-shard/1'; check flow_data_safetensors $? 0
"$sf" flow data --category chair --res 16 --shapes 3 --types mesh --augment 1 --per-shard 2 -o "$fd" > "$dir/fd2.out" 2>&1; check flow_data_rerun $? 0
grep -q '0 shards written, 2 already there' "$dir/fd2.out"; check flow_data_resume $? 0
cp "$fd/chair/test-0000.safetensors" "$dir/keep.st"
"$sf" flow data --category chair --res 16 --shapes 3 --types mesh --augment 2 --per-shard 2 -o "$fd" > /dev/null 2> "$dir/fd3.err"; check flow_data_other_options $? 1
grep -q 'made with other options' "$dir/fd3.err" && cmp -s "$dir/keep.st" "$fd/chair/test-0000.safetensors"; check flow_data_other_options_message $? 0
head -c 5000 "$dir/keep.st" > "$fd/chair/test-0000.safetensors"
"$sf" flow data --category chair --res 16 --shapes 3 --types mesh --augment 1 --per-shard 2 -o "$fd" > "$dir/fd4.out" 2> "$dir/fd4.err"; check flow_data_remake $? 0
grep -q 'unreadable' "$dir/fd4.err" && cmp -s "$dir/keep.st" "$fd/chair/test-0000.safetensors"; check flow_data_remake_same_bits $? 0
# Ctrl-C: flow data stops after the shard in hand, and the same command goes on from there
"$sf" flow data --category shoe --res 16 --shapes 12 --types mesh --augment 0 --per-shard 1 -o "$dir/fi" > "$dir/fi.out" 2> "$dir/fi.err" &
# wait for the first finished shard (however slow the build), then interrupt
pid=$!; t=0; while [ ! -f "$dir/fi/shoe/train-0000.safetensors" ] && [ $t -lt 600 ]; do sleep 0.1; t=$((t + 1)); done
kill -INT $pid; wait $pid; check flow_data_interrupt $? 1
grep -q 'stopped; rerun the same command' "$dir/fi.err"; check flow_data_interrupt_message $? 0
"$sf" flow data --category shoe --res 16 --shapes 12 --types mesh --augment 0 --per-shard 1 -o "$dir/fi" > "$dir/fi2.out" 2>&1; check flow_data_interrupt_resume $? 0
n=$(sed -n 's/.* shards written, \([0-9]*\) already there.*/\1/p' "$dir/fi2.out"); [ "${n:-0}" -ge 1 ] && [ "$n" -lt 12 ]; check flow_data_interrupt_kept $? 0
"$sf" flow stats "$fd" --category chair --json > "$dir/fs.json"; check flow_stats_ok $? 0
awk -F'[:,]' '/"attribute"/ { for (i = 1; i < NF; i++) { if ($i == "\"step\"") s = $(i + 1); if ($i == "\"floor\"") f = $(i + 1) }
  if (s > 1.5 && f < s / 4) ok++ } END { print ok + 0 }' "$dir/fs.json" | grep -qx 5; check flow_stats_step_above_floor $? 0
"$sf" flow stats "$dir/nothing" --category chair 2>/dev/null; check flow_stats_missing $? 1
"$sf" flow attributes --markdown | grep -c '^| airplane |' | grep -qx 5; check flow_attributes $? 0
"$sf" flow data --category car --preview-only -o "$dir/pv" > /dev/null; check flow_preview $? 0
if command -v pngcheck >/dev/null 2>&1; then
  pngcheck -q "$dir/pv/preview-car.png" "$dir/pv/attributes-car.png" "$dir/pv/pairs-car.png" > /dev/null; check flow_preview_png $? 0
else echo "FAIL cli_flow_preview_png (pngcheck is not installed: .ci/run installs it)"; fi
"$sf" flow data --res 20 -o "$dir/x" 2>/dev/null; check flow_data_bad_res $? 2
"$sf" flow data --types mesh,voxels -o "$dir/x" 2>/dev/null; check flow_data_bad_types $? 2
"$sf" flow data --category boat -o "$dir/x" 2>/dev/null; check flow_data_bad_category $? 2
"$sf" flow data --shapes 3 2>/dev/null; check flow_data_no_dir $? 2

# --- the flow system: train (refused without --resume, then resumed), model info, deform by
# named intentions (bad ones listed, a corrupt model refused, a failed run leaving the output
# alone), evaluation tables
ft="$dir/ft"
"$sf" flow data --category chair --res 16 --shapes 6 --augment 1 --per-shard 3 -o "$ft" > /dev/null 2>&1; check flow_sys_data $? 0
"$sf" flow train --arch F1-16 --data "$ft" --category chair --steps 3 --val-every 3 --val-samples 16 --he-init --zero-output --lr 1e-3 \
  -o "$dir/m.safetensors" > /dev/null 2> "$dir/tr.err"; check flow_train_ok $? 0
[ -f "$dir/m.safetensors" ] && [ -f "$dir/m.last.ckpt" ] && [ -f "$dir/m.log.jsonl" ] && [ ! -f "$dir/m.best.ckpt" ]; check flow_train_files $? 0
"$sf" flow train --arch F1-16 --data "$ft" --category chair --steps 5 --val-every 3 --val-samples 16 -o "$dir/m.safetensors" > /dev/null 2> "$dir/tr2.err"; check flow_train_needs_resume $? 1
grep -q 'pass --resume' "$dir/tr2.err"; check flow_train_needs_resume_message $? 0
"$sf" flow train --arch F1-16 --data "$ft" --category chair --steps 5 --val-every 3 --val-samples 16 --he-init --zero-output --lr 1e-3 --resume \
  -o "$dir/m.safetensors" > /dev/null 2> "$dir/tr3.err"; check flow_train_resume $? 0
grep -q '(resumed)' "$dir/tr3.err"; check flow_train_resumed $? 0
# Ctrl-C: the step in hand finishes, the state and the best model so far are saved, exit 1; --resume goes on
"$sf" flow train --arch F1-16 --data "$ft" --category chair --steps 400 --val-every 2 --val-samples 4 --he-init --zero-output \
  -o "$dir/mi.safetensors" > /dev/null 2> "$dir/ti.err" &
pid=$!; t=0; while [ ! -f "$dir/mi.best.ckpt" ] && [ $t -lt 1200 ]; do sleep 0.1; t=$((t + 1)); done
kill -INT $pid; wait $pid; check flow_train_interrupt $? 1
grep -q 'stopped; --resume continues' "$dir/ti.err" && [ -f "$dir/mi.safetensors" ] && [ -f "$dir/mi.last.ckpt" ]; check flow_train_interrupt_saved $? 0
"$sf" flow info "$dir/m.safetensors" > "$dir/info.txt"; check flow_info_model $? 0
grep -q '^steps  *5$' "$dir/info.txt" && grep -q '^attributes  *comfortable,ergonomic,elegant,antique,sturdy$' "$dir/info.txt" && grep -q '^types  *mesh,points,scan$' "$dir/info.txt"; check flow_info_metadata $? 0
"$sf" flow info "$dir/m.safetensors" --json | grep -q '"dataset":{"format":"shapeflow-flow-dataset/1"'; check flow_info_json $? 0
"$sf" flow train --arch F1-32 --data "$ft" --category chair --steps 2 -o "$dir/m32.safetensors" > /dev/null 2> "$dir/tr4.err"; check flow_train_wrong_res $? 1
grep -q 'works at 32^3' "$dir/tr4.err"; check flow_train_wrong_res_message $? 0
"$sf" flow train --arch F9-99 --data "$ft" --category chair -o "$dir/x.safetensors" 2>/dev/null; check flow_train_bad_arch $? 2
"$sf" flow shape --category chair --id 1 --seed 1 -o "$dir/chair.obj"; check flow_shape $? 0
"$sf" deform "$dir/m.safetensors" "$dir/chair.obj" --attr comfortable+,sturdy- --steps 2 -o "$dir/chair2.obj" --flow "$dir/f.safetensors" \
  --png "$dir/ba.png" --lattice --json > "$dir/deform.json" 2> "$dir/deform.err"; check deform_ok $? 0
[ -f "$dir/chair2.obj" ] && [ -f "$dir/f.safetensors" ] && [ -f "$dir/f-2.safetensors" ] && grep -q '"steps":2' "$dir/deform.json"; check deform_outputs $? 0
"$sf" ffd apply "$dir/chair.obj" --flow "$dir/f.safetensors" -o "$dir/chair1.obj" > /dev/null 2>&1; check deform_flow_file_applies $? 0
cp "$dir/chair2.obj" "$dir/keep.obj"
"$sf" deform "$dir/m.safetensors" "$dir/chair.obj" --attr sporty+ -o "$dir/chair2.obj" 2> "$dir/da.err"; check deform_bad_attr $? 2
grep -q 'comfortable,ergonomic,elegant,antique,sturdy' "$dir/da.err" && cmp -s "$dir/keep.obj" "$dir/chair2.obj"; check deform_bad_attr_lists $? 0
head -c 100000 "$dir/m.safetensors" > "$dir/broken.safetensors"
"$sf" deform "$dir/broken.safetensors" "$dir/chair.obj" --attr comfortable -o "$dir/chair2.obj" 2> "$dir/db.err"; check deform_corrupt_model $? 1
grep -q 'broken.safetensors' "$dir/db.err" && cmp -s "$dir/keep.obj" "$dir/chair2.obj"; check deform_corrupt_model_message $? 0
"$sf" flow shape --category car --id 0 -o "$dir/car.obj" && awk '/^v / { printf "v %f %f %f\n", $2 + 3, $3, $4; next } { print }' "$dir/car.obj" > "$dir/far.obj"
"$sf" deform "$dir/m.safetensors" "$dir/far.obj" --attr comfortable -o "$dir/far2.obj" 2> "$dir/dw.err"; check deform_far_ok $? 0
grep -q 'occupies no voxel' "$dir/dw.err" && grep -q 'outside the cube' "$dir/dw.err"; check deform_far_warns $? 0
"$sf" flow eval --data "$ft" --models "$dir/m.safetensors" --knn --k 3 -o "$dir/ev" > /dev/null 2>&1; check flow_eval_ok $? 0
head -1 "$dir/ev/table_scan.csv" | grep -qx 'row,identity,kNN,F1-16,fit floor,samples' && grep -q '^mean,' "$dir/ev/table_mesh.csv" && [ -f "$dir/ev/knn_sweep.csv" ]; check flow_eval_tables $? 0
awk -F, 'NR > 1 && $1 != "mean" && $3 > 0 && $3 < $2 { n++ } END { exit !(n == 5) }' "$dir/ev/table_mesh.csv"; check flow_eval_knn_beats_identity $? 0
if command -v pngcheck >/dev/null 2>&1; then pngcheck -q "$dir/ba.png" > /dev/null; check deform_png $? 0; fi
# each attribute in turn, every step kept, one grid; one step at a time equals --steps 2 to the byte
mkdir -p "$dir/all"
"$sf" deform "$dir/m.safetensors" "$dir/chair.obj" --attr all --steps 2 --every-step --grid "$dir/grid.png" -o "$dir/all/c.obj" 2> "$dir/dall.err"; check deform_all_ok $? 0
n=0; for a in comfortable ergonomic elegant antique sturdy; do for k in 1 2; do [ -f "$dir/all/c-$a-$k.obj" ] && n=$((n + 1)); done; done; [ $n -eq 10 ] && [ ! -f "$dir/all/c.obj" ]; check deform_all_every_step_files $? 0
"$sf" deform "$dir/m.safetensors" "$dir/chair.obj" --attr elegant+ --steps 2 -o "$dir/el2.obj" 2>/dev/null && cmp -s "$dir/el2.obj" "$dir/all/c-elegant-2.obj"; check deform_all_equals_single $? 0
if command -v pngcheck >/dev/null 2>&1; then pngcheck -q "$dir/grid.png" > /dev/null; check deform_grid_png $? 0; fi
"$sf" flow shape --category chair --id 1 --seed 1 --points 500 -o "$dir/pts.xyz" && [ "$(wc -l < "$dir/pts.xyz")" -eq 500 ]; check flow_shape_points $? 0
# float16 model: half the file, the same metadata, deforms within float16's rounding of float32
"$sf" ckpt half "$dir/m.safetensors" -o "$dir/mh.safetensors" 2>/dev/null; check ckpt_half_ok $? 0
[ $(wc -c < "$dir/mh.safetensors") -lt $(( $(wc -c < "$dir/m.safetensors") * 6 / 10 )) ] && "$sf" flow info "$dir/mh.safetensors" | grep -q '^arch  *F1-16$'; check ckpt_half_smaller_and_loads $? 0
"$sf" ckpt half "$dir/m.safetensors" -o "$dir/m.safetensors" 2>/dev/null; check ckpt_half_refuses_in_place $? 2

# --- pictures: PNG read back pixel-exactly by independent decoders, render, plot, progress
mkdir -p "$dir/png"
"$1/tests/test_pictures" --png-dir "$dir/png" > /dev/null; check png_cases_written $? 0
if command -v python3 >/dev/null 2>&1; then
  python3 tools/check_png.py "$dir/png"
else echo "FAIL cli_png_python (python3 is not installed: .ci/run installs it)"; fi
if command -v pngcheck >/dev/null 2>&1; then
  pngcheck -q "$dir"/png/*.png > "$dir/pngcheck.txt" 2>&1; check pngcheck $? 0
else echo "FAIL cli_pngcheck (pngcheck is not installed: .ci/run installs it)"; fi

"$sf" render "$dir/a.obj" --color-by xyz --size 160x120 -o "$dir/r.png" --json > "$dir/r.json"; check render_ok $? 0
grep -q '"width":160,"height":120,"panels":1' "$dir/r.json"; check render_json $? 0
"$sf" render "$dir/a.obj" --beside "$dir/b.obj" --grid 4 --size 100x80 -o "$dir/r2.png" --json | grep -q '"width":200'; check render_panels $? 0
"$sf" render "$dir/s.ply" --size 100x80 -o "$dir/r3.png" > /dev/null; check render_points $? 0
if command -v pngcheck >/dev/null 2>&1; then pngcheck -q "$dir/r.png" "$dir/r2.png" "$dir/r3.png" > /dev/null 2>&1; check render_pngcheck $? 0; fi
cp "$dir/r.png" "$dir/keep.png"
"$sf" render "$dir/bad.obj" -o "$dir/keep.png" 2>/dev/null; check render_bad_mesh $? 1
cmp -s "$dir/r.png" "$dir/keep.png"; check render_keeps_file $? 0
printf 'v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n' > "$dir/nan.obj"
"$sf" render "$dir/nan.obj" -o "$dir/n.png" 2>/dev/null; check render_nan $? 1
"$sf" render "$dir/a.obj" --size 0x10 -o "$dir/z.png" 2>/dev/null; check render_size_zero $? 2
"$sf" render "$dir/a.obj" --size 16385x10 -o "$dir/z.png" 2>/dev/null; check render_size_big $? 2
printf '1\n2\n3\n4\n5\n6\n' > "$dir/vals.txt"
"$sf" render "$dir/a.obj" --colors "$dir/vals.txt" --size 120x90 -o "$dir/heat.png"; check render_values $? 0
printf '1\n2\n' > "$dir/short.txt"
"$sf" render "$dir/a.obj" --colors "$dir/short.txt" -o "$dir/heat2.png" 2>/dev/null; check render_colors_short $? 1

printf '{"event":"step","step":1,"loss":2.5}\n{"event":"step","step":2,"loss":1.5}\n{"event":"validation","step":2,"val_loss":1.7}\n{"event":"step","step":3,"loss":0.9}\n' > "$dir/log.jsonl"
"$sf" plot "$dir/log.jsonl" --y loss,val_loss --logy -o "$dir/p.svg"; check plot_jsonl $? 0
grep -c '<polyline' "$dir/p.svg" | grep -qx 2; check plot_series $? 0
printf 'category,F1-16,kNN\ncar,1.5,2.5\nshoe,1.0,3.0\n' > "$dir/t.csv"
"$sf" plot "$dir/t.csv" --bars -o "$dir/b.svg"; check plot_bars $? 0
"$sf" plot "$dir/t.csv" --x category --y kNN -o "$dir/l.svg" 2>/dev/null; check plot_csv_lines $? 0
if command -v xmllint >/dev/null 2>&1; then
  xmllint --noout "$dir/p.svg" "$dir/b.svg" "$dir/l.svg"; check plot_xmllint $? 0
else echo "FAIL cli_plot_xmllint (xmllint is not installed: .ci/run installs libxml2-utils)"; fi
"$sf" plot "$dir/log.jsonl" --y accuracy -o "$dir/q.svg" 2> "$dir/err.txt"; check plot_no_column $? 1
grep -q "no line has both 'step' and 'accuracy'" "$dir/err.txt"; check plot_no_column_message $? 0
"$sf" plot "$dir/t.csv" --y nope -o "$dir/q.svg" 2>/dev/null; check plot_csv_no_column $? 1

# --- matching: generated pairs, the rulers, a classical method, bad input
"$sf" match data --class human --pairs 1 --verts 1000 --topo --seed 2 --preview -o "$dir/md" > "$dir/md.out" 2>&1; check match_data_ok $? 0
[ -f "$dir/md/pair_0000/x.ply" ] && [ -f "$dir/md/pair_0000/y_clean.ply" ] && [ -f "$dir/md/pair_0000/preview.png" ]; check match_data_files $? 0
grep -q '"shared_vertices":{"vertices":[0-9]*,"shared":0' "$dir/md/manifest.json" && grep -q '"bridges":[1-9]' "$dir/md/manifest.json"; check match_data_manifest $? 0
nx=$(grep -c . "$dir/md/pair_0000/gt.txt"); check match_data_gt_lines "$nx" "$(sed -n 's/^element vertex //p' "$dir/md/pair_0000/x.ply" | head -1)"
p="$dir/md/pair_0000"
"$sf" match eval "$p/x.ply" "$p/y.ply" "$p/gt.txt" "$p/gt.txt" --y-geodesic "$p/y_clean.ply" --json > "$dir/me.json"; check match_eval_gt $? 0
grep -q '"mean_geodesic_error":0.000000' "$dir/me.json" && grep -q '"auc":1.000000' "$dir/me.json"; check match_eval_gt_zero $? 0
"$sf" match "$p/x.ply" "$p/y_clean.ply" --method rigid -o "$dir/rigid.txt" 2>/dev/null; check match_rigid_ok $? 0
"$sf" match eval "$p/x.ply" "$p/y.ply" "$dir/rigid.txt" "$p/gt.txt" --y-geodesic "$p/y_clean.ply" --svg "$dir/pck.svg" > /dev/null; check match_eval_rigid $? 0
grep -q '<svg' "$dir/pck.svg"; check match_eval_svg $? 0
head -n 5 "$p/gt.txt" > "$dir/short.txt"
"$sf" match eval "$p/x.ply" "$p/y.ply" "$dir/short.txt" "$p/gt.txt" 2> "$dir/short.err"; check match_eval_short_file $? 1
grep -q 'short.txt: 5 lines for' "$dir/short.err"; check match_eval_short_message $? 0
cp "$dir/rigid.txt" "$dir/keep.txt"
"$sf" match "$dir/a.obj" "$dir/bad.obj" --method rigid -o "$dir/keep.txt" 2>/dev/null; check match_bad_mesh $? 1
cmp -s "$dir/rigid.txt" "$dir/keep.txt"; check match_keeps_file $? 0
"$sf" match "$p/x.ply" "$p/y.ply" --method magic -o "$dir/m.txt" 2>/dev/null; check match_bad_method $? 2
"$sf" match data --class robot --pairs 1 -o "$dir/mr" 2>/dev/null; check match_data_bad_class $? 2
"$sf" match eigs "$p/x.ply" --k 10 --json | grep -q '"converged":1'; check match_eigs $? 0
# two pieces and an unreferenced vertex: refused with the reason, then repaired by option, the
# answer in the file's own numbering (-1 for what the repairs dropped)
printf 'OFF\n9 5 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n5 5 5\n6 5 5\n5 6 5\n5 5 6\n9 9 9\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n3 4 5 6\n' > "$dir/two.off"
"$sf" match "$dir/two.off" "$dir/two.off" --method rigid -o "$dir/two.txt" 2> "$dir/two.err"; check match_unreferenced $? 1
grep -q 'vertex 7 is in no face (repair: --clean)' "$dir/two.err"; check match_unreferenced_message $? 0
"$sf" match "$dir/two.off" "$dir/two.off" --method rigid --clean -o "$dir/two.txt" 2> "$dir/two.err"; check match_two_pieces $? 1
grep -q '2 connected pieces (repair: --largest-component)' "$dir/two.err"; check match_two_pieces_message $? 0
"$sf" match "$dir/two.off" "$dir/two.off" --method rigid --clean --largest-component -o "$dir/two.txt" 2>/dev/null; check match_repaired $? 0
check match_repaired_map "$(tr '\n' ' ' < "$dir/two.txt")" "0 1 2 3 -1 -1 -1 -1 -1 "

# --- the matching networks: train (tiny widths, 2 steps), match with the model, the shipped model
"$sf" match train --data "$dir/md" --val "$dir/md" --val-pairs 1 --steps 2 --widths 8,8,8,8,8 -o "$dir/mm.safetensors" 2> "$dir/mt.err"; check match_train_ok $? 0
[ -f "$dir/mm.safetensors" ] && [ -f "$dir/mm.last.safetensors" ] && grep -q '"val_geodesic_error"' "$dir/mm.log.jsonl"; check match_train_files $? 0
"$sf" match train --data "$dir/md" --steps 2 --widths 8,8,8,8,8 -o "$dir/mm.safetensors" 2> "$dir/mt2.err"; check match_train_refuses_overwrite $? 1
grep -q 'pass --resume' "$dir/mt2.err"; check match_train_refuses_message $? 0
"$sf" match train --data "$dir/md" --steps 4 --widths 8,8,8,8,8 --resume -o "$dir/mm.safetensors" 2> "$dir/mt3.err"; check match_train_resume $? 0
grep -q '(resumed)' "$dir/mt3.err"; check match_train_resumed $? 0
"$sf" match "$p/x.ply" "$p/y.ply" --model "$dir/mm.safetensors" --finetune 2 -o "$dir/net.txt" --reverse "$dir/net_yx.txt" --png "$dir/net.png" --ply-colors "$dir/netc" --json > "$dir/net.json" 2> "$dir/net.err"; check match_net_ok $? 0
grep -q '"scale_x":' "$dir/net.json" && grep -q '"class":"human"' "$dir/net.json" && [ -f "$dir/net.png" ] && [ -f "$dir/netc_y.ply" ]; check match_net_outputs $? 0
check match_net_lines "$(grep -c . "$dir/net.txt")" "$nx"
"$sf" match eval "$p/x.ply" "$p/y.ply" "$dir/net.txt" "$p/gt.txt" --reverse "$dir/net_yx.txt" --json | grep -q '"cycle_error":'; check match_net_eval $? 0
"$sf" match "$p/x.ply" "$p/y.ply" --model "$dir/f.safetensors" -o "$dir/net2.txt" 2> "$dir/net2.err"; check match_net_wrong_model $? 1
grep -q 'not a matching model' "$dir/net2.err"; check match_net_wrong_model_message $? 0
"$sf" match eval --dir "$dir/md" --methods rigid,net --model "$dir/mm.safetensors" --finetune 0 --json > "$dir/mev.json"; check match_eval_dir_net $? 0
grep -q '"method":"net".*"cycle_error":0' "$dir/mev.json"; check match_eval_dir_cycle $? 0
if [ -f tools/models/match.safetensors ]; then
  "$sf" match "$p/x.ply" "$p/y.ply" --finetune 0 -o "$dir/ship.txt" 2> "$dir/ship.err"; check match_shipped_model $? 0
fi

# progress: a bar with ETA redrawn in place under a terminal, plain lines (or none) otherwise,
# never on stdout
if command -v script >/dev/null 2>&1; then
  script -qec "$sf bench matmul --sizes 64,96,128 --repeat 5 --json" /dev/null > "$dir/tty.txt" 2>&1
  grep -q 'ETA\|took' "$dir/tty.txt" && grep -q "$(printf '\r')" "$dir/tty.txt"; check progress_tty $? 0
  "$sf" bench matmul --sizes 64,96,128 --repeat 5 --json > "$dir/notty.out" 2> "$dir/notty.err"
  ! grep -q 'ETA\|\[#' "$dir/notty.out" && ! grep -q "$(printf '\r')" "$dir/notty.err"; check progress_not_on_stdout $? 0
else echo "FAIL cli_progress_tty (script is not installed: .ci/run installs bsdutils)"; fi

# Ctrl-C: a long command stops at its next boundary, reports what it did, exits 1
"$sf" bench conv3d --nets --repeat 5 > "$dir/int.out" 2> "$dir/int.err" &
pid=$!; sleep 1; kill -INT $pid; wait $pid; check interrupt_exit $? 1
grep -q "interrupted after" "$dir/int.err"; check interrupt_message $? 0
