#!/usr/bin/python3
"""Independent NumPy versions of shapeflow's voxelization and FFD, run on the inputs and outputs
that `shapeflow bench voxel|ffd --dump DIR` wrote: compares the results (voxel by voxel, point
by point) and times NumPy on the same work. One JSON line per case.

usage: tools/check_geometry_numpy.py DIR [--repeat N]
Needs numpy (and scipy for the solid fill); the test suite never runs this."""
import json, struct, sys, time
import numpy as np


def load_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    out = {}
    for name, e in header.items():
        assert e["dtype"] == "F32"
        a, b = e["data_offsets"]
        out[name] = np.frombuffer(data[8 + n + a:8 + n + b], dtype="<f4").reshape(e["shape"])
    return out, meta


def shape_cube(p, margin=0.05):
    lo, hi = p.min(0).astype(np.float64), p.max(0).astype(np.float64)
    c, half = (lo + hi) / 2, (hi - lo).max() * (1 + 2 * margin) / 2
    return (c - half).astype(np.float32), (c + half).astype(np.float32)


def voxelize_surface(pos, faces, lo, hi, R):
    """Every closed voxel box a triangle touches: separating axes (box normals, triangle normal,
    the 9 edge cross products), vectorized over (triangle, candidate voxel) pairs."""
    lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    h = (hi - lo) / R
    tri = pos[faces].astype(np.float64)                      # (T, 3 corners, 3)
    s = (tri - lo) / h
    b0 = np.clip(np.ceil(s.min(1)).astype(np.int64) - 1, 0, R - 1)
    b1 = np.clip(np.floor(s.max(1)).astype(np.int64), 0, R - 1)
    keep = (s.max(1) >= 0).all(1) & (s.min(1) <= R).all(1)
    tri, b0, b1 = tri[keep], b0[keep], b1[keep]
    ext = b1 - b0 + 1
    counts = ext.prod(1)
    t_idx = np.repeat(np.arange(len(tri)), counts)
    # the k-th candidate of each triangle, unravelled over its box
    start = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - np.repeat(start, counts)
    e = ext[t_idx]
    cz = k % e[:, 2]
    cy = (k // e[:, 2]) % e[:, 1]
    cx = k // (e[:, 2] * e[:, 1])
    vox = b0[t_idx] + np.stack([cx, cy, cz], 1)
    center = lo + (vox + 0.5) * h
    v = tri[t_idx] - center[:, None, :]                       # (P, 3, 3)
    hs = h / 2
    ok = np.ones(len(v), bool)
    # box face normals
    ok &= (v.min(1) <= hs).all(1) & (v.max(1) >= -hs).all(1)
    edges = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], 1)
    n = np.cross(edges[:, 0], edges[:, 1])
    d = (n * v[:, 0]).sum(1)
    r = (np.abs(n) * hs).sum(1)
    ok &= np.abs(d) <= r
    for i in range(3):
        for ax in range(3):
            unit = np.zeros(3)
            unit[ax] = 1
            a = np.cross(unit, edges[:, i])                     # (P, 3)
            proj = np.einsum("pk,pck->pc", a, v)
            rad = (np.abs(a) * hs).sum(1)
            ok &= (proj.min(1) <= rad) & (proj.max(1) >= -rad)
    grid = np.zeros((R, R, R), bool)
    hit = vox[ok]
    grid[hit[:, 0], hit[:, 1], hit[:, 2]] = True
    return grid


def fill_solid(surface):
    from scipy import ndimage
    return ndimage.binary_fill_holes(surface)                 # 6-connected background, as shapeflow


def basis(kind, u):
    if kind == "bernstein":
        t = (1 + u) / 3
        return np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t * t * (1 - t), t ** 3], -1)
    return np.stack([(1 - u) ** 3, 3 * u ** 3 - 6 * u ** 2 + 4, -3 * u ** 3 + 3 * u ** 2 + 3 * u + 1, u ** 3], -1) / 6


def ffd(points, flow, lo, hi, kind, chunk=1 << 17):
    R = flow.shape[0]
    pad = np.zeros((R + 10, R + 10, R + 10, 3))
    pad[5:R + 5, 5:R + 5, 5:R + 5] = flow                     # ghosts: zero
    lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    out = np.empty((len(points), 3))
    for c0 in range(0, len(points), chunk):
        p = points[c0:c0 + chunk].astype(np.float64)
        s = np.clip((p - lo) / (hi - lo) * R - 0.5, -4, R + 3)
        a0 = np.floor(s)
        w = basis(kind, s - a0)                               # (n, 3 axes, 4)
        i0 = a0.astype(np.int64) - 1 + 5
        disp = np.zeros((len(p), 3))
        for i in range(4):
            for j in range(4):
                for k in range(4):
                    wt = w[:, 0, i] * w[:, 1, j] * w[:, 2, k]
                    disp += wt[:, None] * pad[i0[:, 0] + i, i0[:, 1] + j, i0[:, 2] + k]
        out[c0:c0 + chunk] = p + disp
    return out


def timed(fn, repeat):
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return result, float(np.median(times)) * 1e3


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    d = sys.argv[1]
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 3
    failed = False
    vox, _ = load_safetensors(f"{d}/voxel.safetensors")
    pos, faces = vox["positions"], vox["faces"].astype(np.int64)
    lo, hi = shape_cube(pos)
    for R in (32, 64):
        surf, ms = timed(lambda: voxelize_surface(pos, faces, lo, hi, R), repeat)
        solid, ms_fill = timed(lambda: fill_solid(surf), repeat)
        for kind, ref, t in (("surface", surf, ms), ("solid", solid, ms + ms_fill)):
            ours = vox[f"{kind}{R}"] > 0.5
            diff = int((ours != ref).sum())
            failed |= diff > 0
            print(json.dumps({"bench": "voxel", "peer": "numpy", "case": f"{kind}@{R}", "threads": 1, "triangles": len(faces), "median_ms": round(t, 2),
                              "occupied": int(ref.sum()), "voxels_differing": diff}, separators=(",", ":")))
    for kind in ("bspline", "bernstein"):
        t, meta = load_safetensors(f"{d}/ffd_{kind}.safetensors")
        lo = np.array([float(x) for x in meta["lo"].split(",")], np.float32)
        hi = np.array([float(x) for x in meta["hi"].split(",")], np.float32)
        ref, ms = timed(lambda: ffd(t["points"], t["flow"], lo, hi, meta["basis"]), repeat)
        err = float(np.abs(ref - t["deformed"]).max())
        scale = float(np.abs(ref - t["points"]).max())
        failed |= not err <= 1e-5 * max(1.0, float(np.abs(t["points"]).max()))   # float32 sums of 64 terms
        print(json.dumps({"bench": "ffd", "peer": "numpy", "case": f"apply-{kind}@{t['flow'].shape[0]}", "threads": 1, "points": len(ref), "median_ms": round(ms, 2),
                          "mpoints_per_s": round(len(ref) / ms * 1e-3, 3), "max_abs_diff": err, "max_displacement": scale},
                         separators=(",", ":")))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
