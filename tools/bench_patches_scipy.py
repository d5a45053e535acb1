#!/usr/bin/env python3
"""SciPy peer of `shapeflow bench patches` (benchmarks only; the library never uses Python).
Written as a careful SciPy user would: FPS where each new center's Dijkstra is cut off with
`limit=` at the current largest distance, the Voronoi step as one multi-source call with
min_only=True, and the center distances as one dijkstra(indices=centers) call per level.
usage: bench_patches_scipy.py MESH.off [--repeat N]   (prints JSON lines like the C benchmark)"""
import json
import os
import sys
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra


def load_off(path):
    words = []
    with open(path) as f:
        for line in f:
            line = line.split("#")[0].split()
            words.extend(line)
    assert words[0].endswith("OFF")
    nv, nf = int(words[1]), int(words[2])
    at = 4
    v = np.array(words[at:at + 3 * nv], dtype=np.float64).reshape(nv, 3)
    at += 3 * nv
    faces = []
    for _ in range(nf):
        n = int(words[at])
        faces.append([int(x) for x in words[at + 1:at + 1 + n]])
        at += 1 + n
    return v, faces


def edge_graph(v, faces):
    rows, cols = [], []
    for f in faces:
        for i in range(len(f)):
            a, b = f[i], f[(i + 1) % len(f)]
            rows += [a, b]
            cols += [b, a]
    rows, cols = np.array(rows), np.array(cols)
    w = np.linalg.norm(v[rows] - v[cols], axis=1)
    g = sp.csr_matrix((w, (rows, cols)), shape=(len(v), len(v)))
    g.sum_duplicates()
    g.data = np.linalg.norm(v[g.indices] - v[np.repeat(np.arange(len(v)), np.diff(g.indptr))], axis=1)
    return g


def hierarchy(g, counts, start):
    n = g.shape[0]
    u = np.full(n, np.inf)
    centers = [start]
    d = dijkstra(g, indices=start)
    u = np.minimum(u, d)
    for _ in range(1, counts[0]):
        c = int(np.argmax(u))
        centers.append(c)
        d = dijkstra(g, indices=c, limit=u[c] if np.isfinite(u[c]) else np.inf)
        u = np.minimum(u, d)
    labels = []
    order = np.full(n, -1)
    order[centers] = np.arange(len(centers))
    for k in counts:
        _, _, src = dijkstra(g, indices=centers[:k], min_only=True, return_predecessors=True)
        labels.append(order[src])  # source vertex -> patch index (its FPS order)
    # patch graphs and overlap pairs
    coo = g.tocoo()
    out = []
    for li, lab in enumerate(labels):
        a, b = lab[coo.row], lab[coo.col]
        m = a != b
        pg = sp.csr_matrix((np.ones(m.sum()), (a[m], b[m])), shape=(counts[li], counts[li]))
        pg.sum_duplicates()
        fine = np.arange(n) if li == 0 else labels[li - 1]
        pairs = np.unique(lab.astype(np.int64) * n + fine)
        out.append((pg, pairs))
    return centers, labels, out


def center_distances(g, centers, counts):
    return [dijkstra(g, indices=centers[:k])[:, centers[:k]] for k in counts]


def main():
    path = sys.argv[1]
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 5
    v, faces = load_off(path)
    g = edge_graph(v, faces)
    counts = [800, 200, 50]
    times = []
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        centers, _, _ = hierarchy(g, counts, 0)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times[1:]))
    name = os.path.basename(path)
    print(json.dumps({"bench": "patches", "peer": "scipy", "case": "hierarchy", "mesh": name,
                      "vertices": len(v), "threads": 1, "median_ms": round(med * 1e3, 3)}, separators=(",", ":")))
    times = []
    for _ in range(max(3, repeat // 2) + 1):
        t0 = time.perf_counter()
        center_distances(g, centers, counts)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times[1:]))
    print(json.dumps({"bench": "patches", "peer": "scipy", "case": "center-distances", "mesh": name,
                      "vertices": len(v), "threads": 1, "median_ms": round(med * 1e3, 3)}, separators=(",", ":")))


if __name__ == "__main__":
    main()
