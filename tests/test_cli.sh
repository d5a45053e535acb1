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
"$sf" ckpt info "$dir/f.safetensors" | grep -q 'basis = bspline'; check ffd_flow_metadata $? 0
