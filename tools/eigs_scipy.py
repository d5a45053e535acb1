#!/usr/bin/python3
"""The independent check of `shapeflow match eigs`: the same cotangent Laplacian and lumped mass
built with numpy, its smallest eigenpairs by SciPy's eigsh (ARPACK, shift-invert).

  /usr/bin/python3 tools/eigs_scipy.py MESH.off K            eigenvalues, one a line (the test fixture)
  /usr/bin/python3 tools/eigs_scipy.py MESH.off K --time N   the median seconds of N runs (the speed peer)

tests/fixtures/eigs_scipy.txt = tools/eigs_scipy.py tests/fixtures/eigs_mesh.off 24
"""
import sys, time
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla


def read_mesh(path):
    """OFF or PLY (ASCII or binary little-endian, float xyz + int32 faces as shapeflow writes)."""
    data = open(path, "rb").read()
    if data.startswith(b"ply"):
        head, body = data.split(b"end_header\n", 1)
        lines = head.decode().splitlines()
        nv = nf = 0
        vprops = []
        for l in lines:
            w = l.split()
            if w[:2] == ["element", "vertex"]: nv = int(w[2]); cur = "v"
            elif w[:2] == ["element", "face"]: nf = int(w[2]); cur = "f"
            elif w[0] == "property" and cur == "v": vprops.append(w[1])
        if "ascii" in head.decode():
            toks = body.decode().split()
            V = np.array(toks[:nv * len(vprops)], float).reshape(nv, len(vprops))[:, :3]
            rest = toks[nv * len(vprops):]
            F = np.array(rest, int).reshape(nf, 4)[:, 1:]
            return V, F
        sizes = {"float": 4, "uchar": 1, "double": 8, "int": 4}
        dt = np.dtype([("p%d" % i, {"float": "<f4", "uchar": "u1", "double": "<f8", "int": "<i4"}[t]) for i, t in enumerate(vprops)])
        v = np.frombuffer(body[:nv * dt.itemsize], dt)
        V = np.stack([v["p0"], v["p1"], v["p2"]], 1).astype(float)
        f = np.frombuffer(body[nv * dt.itemsize: nv * dt.itemsize + nf * 13], np.dtype([("n", "u1"), ("i", "<i4", 3)]))
        return V, f["i"].astype(int)
    toks = data.decode().split()
    assert toks[0] == "OFF"
    nv, nf = int(toks[1]), int(toks[2])
    V = np.array(toks[4:4 + 3 * nv], float).reshape(nv, 3)
    F = np.array(toks[4 + 3 * nv: 4 + 3 * nv + 4 * nf], int).reshape(nf, 4)[:, 1:]
    return V, F


def laplacian(V, F):
    n = len(V)
    I, J, W = [], [], []
    mass = np.zeros(n)
    for k in range(3):
        a, b, c = F[:, (k + 1) % 3], F[:, (k + 2) % 3], F[:, k]
        e1, e2 = V[a] - V[c], V[b] - V[c]
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        w = 0.5 * np.einsum("ij,ij->i", e1, e2) / cross
        I += [a, b, a, b]; J += [b, a, a, b]; W += [-w, -w, w, w]
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    for k in range(3): np.add.at(mass, F[:, k], area / 3)
    L = sp.csc_matrix((np.concatenate(W), (np.concatenate(I), np.concatenate(J))), shape=(n, n))
    return L, sp.diags(mass).tocsc()


def main():
    V, F = read_mesh(sys.argv[1])
    k = int(sys.argv[2])
    L, M = laplacian(V, F)
    sigma = -1e-5 * L.diagonal().sum() / M.diagonal().sum()   # the shift shapeflow uses
    if "--time" in sys.argv:
        runs = int(sys.argv[sys.argv.index("--time") + 1])
        ts = []
        for _ in range(runs):
            t0 = time.perf_counter()
            L, M = laplacian(V, F)
            sla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", tol=1e-10)
            ts.append(time.perf_counter() - t0)
        print("%.4f" % sorted(ts)[len(ts) // 2])
        return
    vals = np.sort(sla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", tol=1e-12)[0])
    for v in vals: print("%.15g" % v)


main()
