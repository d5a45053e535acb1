#!/usr/bin/env python3
"""PyTorch peer of `shapeflow bench feastconv` (benchmarks only). FeaStConv with PyG's
semantics (heads 9, t_inv, mean aggregation, self-loops) in plain PyTorch, in two forms a PyG
user would run:
  per-edge: PyG's message order, lin(x_j) computed per edge, index_add aggregation;
  gather:   the linear maps once per vertex (x W^T, x u^T), then gathered per edge.
Same mesh, same threads. Each (form, case, pass) runs in its own process so its peak memory
(maximum resident set size above the inputs) can be read.
usage: bench_feastconv_torch.py MESH.off [--threads T] [--repeat N]   (JSON lines)"""
import json
import os
import resource
import subprocess
import sys
import time


def load_edges(path):
    words = []
    with open(path) as f:
        for line in f:
            words.extend(line.split("#")[0].split())
    nv, nf = int(words[1]), int(words[2])
    at = 4 + 3 * nv
    edges = set()
    for _ in range(nf):
        n = int(words[at])
        fc = [int(x) for x in words[at + 1:at + 1 + n]]
        at += 1 + n
        for k in range(n):
            a, b = fc[k], fc[(k + 1) % n]
            if a != b:
                edges.add((min(a, b), max(a, b)))
    return nv, edges


def run_one(path, form, cin, cout, pas, threads, repeat):
    import torch
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    heads = 9
    n, edges = load_edges(path)
    src = torch.tensor([a for a, b in edges] + [b for a, b in edges] + list(range(n)))
    dst = torch.tensor([b for a, b in edges] + [a for a, b in edges] + list(range(n)))
    deg = torch.zeros(n).index_add_(0, dst, torch.ones(dst.shape[0])).unsqueeze(1)
    x = torch.randn(n, cin, requires_grad=True)
    w = (torch.randn(heads * cout, cin) * 0.1).requires_grad_(True)
    u = (torch.randn(heads, cin) * 0.1).requires_grad_(True)
    c = torch.zeros(heads, requires_grad=True)
    b = torch.zeros(cout, requires_grad=True)
    dy = torch.randn(n, cout)

    def forward():
        if form == "per-edge":
            xj, xi = x[src], x[dst]
            q = torch.softmax((xj - xi) @ u.t() + c, dim=1)
            msg = ((xj @ w.t()).view(-1, heads, cout) * q.unsqueeze(-1)).sum(dim=1)
        else:
            z, a = x @ w.t(), x @ u.t()
            q = torch.softmax(a[src] - a[dst] + c, dim=1)
            msg = (z[src].view(-1, heads, cout) * q.unsqueeze(-1)).sum(dim=1)
        return torch.zeros(n, cout).index_add_(0, dst, msg) / deg + b

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for r in range(repeat + 1):
        t0 = time.perf_counter()
        if pas == "fwd":
            with torch.no_grad():
                forward()
        else:
            for p in (x, w, u, c, b):
                p.grad = None
            forward().backward(dy)
        if r:
            times.append(time.perf_counter() - t0)
    times.sort()
    med = times[len(times) // 2] if len(times) % 2 else 0.5 * (times[len(times) // 2 - 1] + times[len(times) // 2])
    peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024.0
    print(json.dumps({"bench": "feastconv", "peer": "torch-" + form, "case": "%d-%d" % (cin, cout), "pass": pas,
                      "mesh": os.path.basename(path), "vertices": n, "heads": heads, "threads": threads,
                      "median_ms": round(med * 1e3, 3), "peak_mb": round(peak, 1)}, separators=(",", ":")), flush=True)


def main():
    args = sys.argv[1:]
    if args and args[0] == "--one":
        _, path, form, cin, cout, pas, threads, repeat = args
        run_one(path, form, int(cin), int(cout), pas, int(threads), int(repeat))
        return
    path = args[0]
    threads = int(args[args.index("--threads") + 1]) if "--threads" in args else 1
    repeat = int(args[args.index("--repeat") + 1]) if "--repeat" in args else 5
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    for cin, cout in ((6, 32), (32, 64), (64, 64), (128, 128)):
        for pas in ("fwd", "fwd+bwd"):
            for form in ("per-edge", "gather"):
                subprocess.run([sys.executable, __file__, "--one", path, form, str(cin), str(cout), pas, str(threads), str(repeat)],
                               env=env, check=True)


if __name__ == "__main__":
    main()
