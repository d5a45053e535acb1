#!/bin/sh
# make bench: the library's benchmarks next to their peers, same machine, same run.
#   matmul:  shapeflow vs OpenBLAS cblas_sgemm (libopenblas-dev), 1 and 2 threads
#   patches: shapeflow vs SciPy's csgraph (python3-scipy) on a real ~13k-vertex mesh
#   feastconv: shapeflow vs plain PyTorch in PyG's two usual forms (python3-torch), the faster
#            of the two in the ratio column, 1 and 2 threads
#   conv3d:  shapeflow vs PyTorch's conv3d / conv_transpose3d (oneDNN) on the flow networks'
#            layers and whole training steps, each PyTorch form in its own column
#   voxel, ffd, scan: shapeflow, with voxelization and FFD checked against (and timed next to)
#            an independent NumPy implementation
#   trainer: sf_trainer's own cost on an F1-16 step; render: the rasterizer, and the PNG writer
#            next to Pillow's encoder (python3-pil)
#   dataset: the flow dataset's generation, shard size and read rate (no peer: nothing else makes it)
build=$1
out=$(mktemp); trap 'rm -f "$out"' EXIT
# the peers get the same malloc settings the shapeflow benchmarks set for themselves
export MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=1000000000000

peer=""
for inc in /usr/include/x86_64-linux-gnu /usr/include /usr/include/openblas; do
  if [ -f "$inc/cblas.h" ]; then
    cc -std=c99 -O2 -I"$inc" tools/bench_matmul_openblas.c -o "$build/bench_matmul_openblas" -lopenblas 2>/dev/null && peer="$build/bench_matmul_openblas"
    break
  fi
done
[ -n "$peer" ] || echo "(OpenBLAS not found: apt-get install libopenblas-dev for the peer column)"
for t in 1 2; do
  "$build/shapeflow" bench matmul --threads $t --json | tee -a "$out"
  [ -n "$peer" ] && OPENBLAS_NUM_THREADS=$t "$peer" --threads $t | tee -a "$out"
done

# the mesh: mannequin-devil.off (12,977 vertices) from Debian's libcgal-demo data, else a smaller one
mesh="$build/data/mannequin-devil.off"
if [ ! -f "$mesh" ] && [ -f /usr/share/doc/libcgal-demo/data.tar.gz ]; then
  mkdir -p "$build/data"
  tar -xzf /usr/share/doc/libcgal-demo/data.tar.gz -C "$build/data" --strip-components=2 data/meshes/mannequin-devil.off 2>/dev/null
fi
[ -f "$mesh" ] || { echo "(libcgal-demo not installed: using bull.off; apt-get install libcgal-demo for the 13k-vertex mesh)"; mesh=../shared/data/meshes/bull.off; }
if [ -f "$mesh" ]; then
  "$build/shapeflow" bench patches --mesh "$mesh" --json | tee -a "$out"
  if /usr/bin/python3 -c "import scipy" 2>/dev/null; then
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 /usr/bin/python3 tools/bench_patches_scipy.py "$mesh" | tee -a "$out"
  else
    echo "(SciPy not found: apt-get install python3-scipy for the peer column)"
  fi
fi

if [ -f "$mesh" ]; then
  for t in 1 2; do
    "$build/shapeflow" bench feastconv --mesh "$mesh" --threads $t --json | tee -a "$out"
    if /usr/bin/python3 -c "import torch" 2>/dev/null; then
      /usr/bin/python3 tools/bench_feastconv_torch.py "$mesh" --threads $t | tee -a "$out"
    else
      echo "(PyTorch not found: apt-get install python3-torch for the peer columns)"
    fi
  done
fi

# conv3d: shapeflow vs PyTorch 1.13 (oneDNN) in two forms, zero insertion + conv3d and
# conv_transpose3d; layers at batch 1, whole networks at batch 1 and 8
for t in 1 2; do
  "$build/shapeflow" bench conv3d --threads $t --json | tee -a "$out"
  if /usr/bin/python3 -c "import torch" 2>/dev/null; then
    OMP_NUM_THREADS=$t /usr/bin/python3 tools/bench_conv3d_torch.py --threads $t | tee -a "$out"
  fi
done

# voxel, ffd, scan: the geometric half of the flow system on a 100,352-triangle shape built by
# the benchmark; NumPy (an independent implementation) checks the voxels and FFD results and
# is timed on the same work, single-threaded
dump="$build/geometry_dump"; mkdir -p "$dump"
for t in 1 2; do
  d=""; [ $t = 1 ] && d="--dump $dump"
  "$build/shapeflow" bench voxel --threads $t --json $d | tee -a "$out"
  "$build/shapeflow" bench ffd --threads $t --json $d | tee -a "$out"
  "$build/shapeflow" bench scan --threads $t --json | tee -a "$out"
done
if /usr/bin/python3 -c "import numpy, scipy" 2>/dev/null; then
  OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 /usr/bin/python3 tools/check_geometry_numpy.py "$dump" | tee -a "$out" ||
    echo "FAIL: shapeflow's voxels or FFD differ from NumPy's (see the lines above)"
else
  echo "(NumPy/SciPy not found: apt-get install python3-scipy for the check and the peer column)"
fi

echo
awk -F'[:,"]+' '
  /"bench":"conv3d"/ { next }
  { peer = ($0 ~ /"peer"/); b = ""; c = ""; t = ""; g = ""; ms = "";
    for (i = 1; i <= NF; i++) { if ($i == "bench") b = $(i+1); if ($i == "case") c = $(i+1); if ($i == "threads") t = $(i+1);
                                if ($i == "gflops") g = $(i+1) + 0; if ($i == "median_ms") ms = $(i+1) + 0 }
    ps = ""; for (i = 1; i <= NF; i++) if ($i == "pass") ps = "/" $(i+1);
    k = b " " c ps " x" t;
    if (peer) { og[k] = g; if (!(k in oms) || ms < oms[k]) oms[k] = ms }
    else { sg[k] = g; sms[k] = ms; if (!(k in seen)) { seen[k] = 1; keys[++n] = k } } }
  END {
    printf "%-34s %12s %12s %8s\n", "benchmark", "shapeflow", "peer", "ratio";
    for (i = 1; i <= n; i++) { k = keys[i]; split(k, p, " ");
      name = p[1] " " p[2] ", " substr(p[3], 2) " thread(s)";
      if (p[1] == "matmul") {
        if (k in og) printf "%-34s %8.1f GF/s %8.1f GF/s %7.2fx\n", name, sg[k], og[k], sg[k] / og[k];
        else printf "%-34s %8.1f GF/s %12s\n", name, sg[k], "-" }
      else {
        if (k in oms) printf "%-34s %9.2f ms %9.2f ms %7.2fx\n", name, sms[k], oms[k], oms[k] / sms[k];
        else printf "%-34s %9.2f ms %12s\n", name, sms[k], "-" } } }' "$out"

# conv3d: one row per case, pass, batch and threads; PyTorch's two forms side by side
echo
awk -F'[:,"]+' '
  !/"bench":"conv3d"/ { next }
  { f = "shapeflow"; c = ""; ps = "step"; bt = ""; t = ""; ms = ""; g = "";
    for (i = 1; i <= NF; i++) { if ($i == "peer") f = $(i+1); if ($i == "case") c = $(i+1); if ($i == "pass") ps = $(i+1);
                                if ($i == "batch") bt = $(i+1); if ($i == "threads") t = $(i+1); if ($i == "median_ms") ms = $(i+1) + 0;
                                if ($i == "gflops") g = $(i+1) + 0 }
    if (c ~ /\/infer/) ps = "fwd";
    k = c " " ps " b" bt " x" t;
    if (f == "torch") { z[k] = ms; tr[k] = ms } else if (f == "torch-zero") z[k] = ms; else if (f == "torch-transpose") tr[k] = ms;
    else { s[k] = ms; sg[k] = g; if (!(k in seen)) { seen[k] = 1; keys[++n] = k } } }
  END {
    printf "%-32s %10s %8s %11s %11s %9s %9s\n", "conv3d case", "shapeflow", "GF/s", "torch-zero", "torch-trans", "vs zero", "vs trans";
    for (i = 1; i <= n; i++) { k = keys[i];
      printf "%-32s %8.2fms %8.1f", k, s[k], sg[k];
      if (k in z) printf " %9.2fms", z[k]; else printf " %11s", "-";
      if (k in tr) printf " %9.2fms", tr[k]; else printf " %11s", "-";
      if (k in z) printf " %8.2fx", z[k] / s[k]; else printf " %9s", "-";
      if (k in tr) printf " %8.2fx", tr[k] / s[k]; else printf " %9s", "-";
      printf "\n" } }' "$out"

# the training loop's own cost (an F1-16 step bare and in sf_trainer), and pictures: the
# rasterizer, and its PNG next to Pillow's (python3-pil) on the same pixels
echo
for t in 1 2; do "$build/shapeflow" bench trainer --threads $t --repeat 15 --json; done
"$build/shapeflow" bench render --repeat 9 --dump "$dump" --json
if /usr/bin/python3 -c "import PIL" 2>/dev/null; then
  /usr/bin/python3 tools/bench_png_pil.py "$dump/render.png"
else
  echo "(Pillow not found: apt-get install python3-pil for the PNG peer)"
fi

# the flow dataset: generation (fits included) at 16^3 and 32^3 on 2 threads, shard bytes, and
# the read rate next to the F1-16 training step at batch 8 it has to feed (20x its rate at least)
echo
"$build/shapeflow" bench dataset --res 16 --shapes 4 --threads 2
"$build/shapeflow" bench dataset --res 32 --shapes 4 --threads 2
"$build/shapeflow" bench conv3d --threads 2 --net F1-16/train --repeat 5

# the flow system: deform end to end (F2-32, a 100k-triangle chair, 2 threads; the goal is under
# 300 ms), and the training loop's step rate against the bare step of bench conv3d (goal >= 95%)
echo
"$build/shapeflow" bench deform --threads 2 --repeat 9

# matching: on a generated 5k-vertex human, the first 100 cotangent-Laplacian eigenpairs (shift-
# invert Lanczos) next to SciPy's eigsh (ARPACK + SuperLU) on the same matrices, medians of 5; and
# the rulers on 5k x 5k (goal: under 1 s) for the ground truth, the rigid baseline and a random map
echo
md="$build/bench_match"
[ -f "$md/pair_0000/x.ply" ] || "$build/shapeflow" match data --class human --pairs 1 --verts 5000 --seed 1 -o "$md" > /dev/null 2>&1
x="$md/pair_0000/x.ply"; y="$md/pair_0000/y.ply"; gt="$md/pair_0000/gt.txt"
ours=$(for i in 1 2 3 4 5; do "$build/shapeflow" match eigs "$x" --k 100 --json | sed 's/.*"seconds":\([0-9.]*\).*/\1/'; done | sort -n | sed -n 3p)
if /usr/bin/python3 -c "import scipy" 2>/dev/null; then
  theirs=$(OPENBLAS_NUM_THREADS=2 OMP_NUM_THREADS=2 /usr/bin/python3 tools/eigs_scipy.py "$x" 100 --time 5)
  echo "eigs k=100 on $(sed -n 's/^element vertex //p' "$x" | head -1) vertices: shapeflow ${ours} s, scipy eigsh ${theirs} s, ratio $(echo "$theirs $ours" | awk '{ printf "%.2f", $1 / $2 }')x"
else
  echo "eigs k=100: shapeflow ${ours} s (python3-scipy not found for the peer)"
fi
"$build/shapeflow" match "$x" "$y" --method rigid -o "$md/rigid.txt" 2>/dev/null
awk -v n="$(sed -n 's/^element vertex //p' "$y" | head -1)" 'BEGIN { srand(1) } { print int(rand() * n) }' "$gt" > "$md/random.txt"
for c in gt rigid random; do
  f="$md/$c.txt"; [ "$c" = gt ] && f="$gt"
  t=$(for i in 1 2 3 4 5; do "$build/shapeflow" match eval "$x" "$y" "$f" "$gt" --json | sed 's/.*"seconds":\([0-9.]*\).*/\1/'; done | sort -n | sed -n 3p)
  echo "match eval 5k x 5k, $c map: median ${t} s"
done

# the matching networks: a training step on the 5k/5k pair (forward, the five losses, backward,
# clipping, Adam) next to the PyTorch twin (tools/match_models.py, dense maps at the vertices) at
# the same thread counts, both in the shipped model's state (its sharp maps are where exp()
# would give subnormal floats); ours with the sparse level 0 (the default) and dense (the twin's
# math). Then the whole `shapeflow match` (pre-alignment, 50 fine-tuning epochs, read-out).
# Debian's torch calls the reference BLAS unless OpenBLAS is installed (libopenblas0-pthread).
echo
model=tools/models/match.safetensors
if [ -f "$model" ]; then
  "$build/shapeflow" match export "$x" "$y" --model "$model" -o "$md/pair_export.safetensors"
  for th in 1 2; do
    "$build/shapeflow" match bench "$x" "$y" --model "$model" --steps 6 --threads $th
    "$build/shapeflow" match bench "$x" "$y" --model "$model" --steps 6 --threads $th --dense
    if /usr/bin/python3 -c "import torch" 2>/dev/null; then
      MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=1000000000000 OPENBLAS_NUM_THREADS=$th OMP_NUM_THREADS=$th \
        /usr/bin/python3 tools/match_models.py bench "$md/pair_export.safetensors" --threads $th --steps 4 2>/dev/null
    fi
  done
  "$build/shapeflow" match "$x" "$y" --finetune 50 --threads 2 -o "$md/net.txt" --json 2>/dev/null
else
  echo "matching networks: no $model"
fi
