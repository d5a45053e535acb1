#!/bin/sh
# make bench: the library's benchmarks next to their peers, for 1 and 2 threads.
build=$1
out=$(mktemp); trap 'rm -f "$out"' EXIT
peer=""
if [ -f /usr/include/x86_64-linux-gnu/cblas.h ] || [ -f /usr/include/cblas.h ] || [ -f /usr/include/openblas/cblas.h ]; then
  cc -std=c99 -O2 -I/usr/include/openblas tools/bench_matmul_openblas.c -o "$build/bench_matmul_openblas" -lopenblas 2>/dev/null && peer="$build/bench_matmul_openblas"
fi
[ -n "$peer" ] || echo "(OpenBLAS not found: apt-get install libopenblas-dev for the peer column)"
for t in 1 2; do
  "$build/shapeflow" bench matmul --threads $t --json | tee -a "$out"
  [ -n "$peer" ] && OPENBLAS_NUM_THREADS=$t "$peer" --threads $t | tee -a "$out"
done
echo
echo "matmul (median GFLOP/s)        shapeflow   openblas   ratio"
awk -F'[:,"]+' '
  { peer = ($0 ~ /"peer"/); c = ""; t = ""; g = "";
    for (i = 1; i <= NF; i++) { if ($i == "case") c = $(i+1); if ($i == "threads") t = $(i+1); if ($i == "gflops") g = $(i+1) + 0 }
    k = c " x" t; if (peer) o[k] = g; else { s[k] = g; keys[++n] = k } }
  END { for (i = 1; i <= n; i++) { k = keys[i]; split(k, p, " ");
          if (k in o) printf "  %5s^2, %s thread(s)      %8.1f   %8.1f   %5.2fx\n", p[1], substr(p[2], 2), s[k], o[k], s[k] / o[k];
          else printf "  %5s^2, %s thread(s)      %8.1f          -\n", p[1], substr(p[2], 2), s[k] } }' "$out"
