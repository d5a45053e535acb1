#!/usr/bin/env python3
"""The matching networks of shapeflow.h (SPEC.md "Matching networks and losses") in plain PyTorch,
with the header's parameter names, so weights move between the two. Reads a pair exported by
sf_match_pair_export_to_func (`shapeflow match export`, or `test_matchnet --export`): the prepared
shapes, their patch hierarchies and the parameters. Level 0's maps are dense here (the header's
sparse candidates equal the dense map when they cover everything, tests/test_matchnet.c).

  match_models.py fixture PAIR.safetensors OUT.safetensors     the parity fixture: the losses, some
                                                                outputs and every parameter's gradient
  match_models.py bench PAIR.safetensors [--threads T] [--steps N]   a training step's time (JSON)

Used by tools/gen_matchnet_fixture.sh and tools/bench.sh; run with /usr/bin/python3 (Debian's torch)."""
import json
import struct
import sys
import time

import torch
import torch.nn.functional as F


def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    out = {}
    dt = {"F32": torch.float32, "I32": torch.int32, "F16": torch.float16, "I64": torch.int64}
    for name, h in header.items():
        a, b = h["data_offsets"]
        buf = bytearray(data[8 + n + a:8 + n + b])
        t = torch.frombuffer(buf, dtype=dt[h["dtype"]]) if b > a else torch.zeros(0, dtype=dt[h["dtype"]])
        out[name] = t.reshape(h["shape"]).clone()
    return out, meta


def write_safetensors(path, tensors, meta=None):
    """float32 tensors through tools/st_writer.py (the project's independent writer)"""
    import os
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import st_writer
    st_writer.write(path, {k: ("F32", list(t.shape), t.detach().reshape(-1).tolist()) for k, t in tensors.items()}, meta)


class Shape:
    """one side of an exported pair"""
    def __init__(self, T, tag, levels):
        self.pos = T[tag + ".pos"]
        self.normals = T[tag + ".normals"]
        self.V = self.pos.shape[0]
        self.graph = [self.edges(T[tag + ".graph.offsets"], T[tag + ".graph.adj"])]
        self.pov, self.centers, self.overlap, self.dist, self.n = [None], [None], [None], [None], [self.V]
        for l in range(1, levels):
            p = "%s.%d." % (tag, l)
            self.pov.append(T[p + "patch_of_vertex"].long())
            self.centers.append(T[p + "centers"].long())
            self.graph.append(self.edges(T[p + "graph.offsets"], T[p + "graph.adj"]))
            self.overlap.append((T[p + "overlap_fine"].long(), T[p + "overlap_coarse"].long()))
            self.dist.append(T[p + "center_dist"])
            self.n.append(self.centers[l].shape[0])

    @staticmethod
    def edges(off, adj):
        """(src, dst, degree): row i of the CSR lists the nodes sending to i, self-loops dropped and
        one added, as PyG's FeaStConv does"""
        off, adj = off.long(), adj.long()
        n = off.shape[0] - 1
        dst = torch.repeat_interleave(torch.arange(n), off[1:] - off[:-1])
        keep = adj != dst
        src = torch.cat([adj[keep], torch.arange(n)])
        dst = torch.cat([dst[keep], torch.arange(n)])
        deg = torch.zeros(n).index_add_(0, dst, torch.ones(dst.shape[0]))
        return src, dst, deg

    def center_pos(self, l):
        return self.pos if l == 0 else self.pos[self.centers[l]]


def feast(P, name, x, g, heads):
    """FeaStConv(t_inv=True): q_ij = softmax_m(u_m (x_j - x_i) + c_m), y_i = b + mean_j sum_m q W_m x_j"""
    src, dst, deg = g
    w, u, c, b = P[name + ".lin.weight"], P[name + ".u.weight"], P[name + ".c"], P[name + ".bias"]
    out = w.shape[0] // heads
    q = torch.softmax((x[src] - x[dst]) @ u.t() + c, dim=1)                 # (E, M)
    wx = (x @ w.t()).view(x.shape[0], heads, out)                           # (N, M, out)
    msg = (q.unsqueeze(2) * wx[src]).sum(1)                                  # (E, out)
    return torch.zeros(x.shape[0], out).index_add(0, dst, msg) / deg.unsqueeze(1) + b


def pair_max(x, src, dst, n_out):
    """out[d] = max over pairs (s, d) of x[s]; 0 where a destination has none"""
    idx = dst.unsqueeze(1).expand(-1, x.shape[1])
    return torch.zeros(n_out, x.shape[1]).scatter_reduce(0, idx, x[src], "amax", include_self=False)


def pool_to(x, s, l):
    if l == 1:
        return pair_max(x, torch.arange(s.V), s.pov[1], s.n[1])
    fine, coarse = s.overlap[l]
    return pair_max(x, fine, coarse, s.n[l])


def unpool_to(x, s, l):
    if l == 0:
        return x[s.pov[1]]
    fine, coarse = s.overlap[l + 1]
    return pair_max(x, coarse, fine, s.n[l])


class Net:
    def __init__(self, params, meta):
        self.P = params
        self.L = int(meta["levels"])
        self.heads = int(meta["heads"])
        self.tau = float(meta["temperature"])
        self.rot6d = meta.get("rotation", "6d") == "6d"
        self.deform = "deform.enc.conv0a.lin.weight" in params

    def extract(self, prefix, s, in0, extra):
        h = F.elu(feast(self.P, prefix + ".conv0a", in0, s.graph[0], self.heads))
        h = F.elu(feast(self.P, prefix + ".conv0b", h, s.graph[0], self.heads))
        e = [h]
        for l in range(1, self.L):
            p = pool_to(h, s, l)
            if extra is not None:
                p = torch.cat([p, extra[l]], 1)
            h = F.elu(feast(self.P, "%s.conv%d" % (prefix, l), p, s.graph[l], self.heads))
            e.append(h)
        return e

    def features(self, s):
        e = self.extract("assoc.enc", s, torch.cat([s.pos, s.normals], 1), None)
        f, Fl = [None] * self.L, None
        for l in range(self.L - 1, -1, -1):
            x = e[l] if l == self.L - 1 else torch.cat([unpool_to(F.elu(Fl), s, l), e[l]], 1)
            Fl = feast(self.P, "assoc.dec%d" % l, x, s.graph[l], self.heads)
            f[l] = F.normalize(Fl, dim=1, eps=1e-12)
        return f

    def rotation(self, a):
        if self.rot6d:
            b1 = F.normalize(a[:, 0:3], dim=1)
            u = a[:, 3:6] - (b1 * a[:, 3:6]).sum(1, keepdim=True) * b1
            b2 = F.normalize(u, dim=1)
            b3 = torch.cross(b1, b2, dim=1)
            return torch.stack([b1, b2, b3], 2)                              # columns b1 b2 b3 -> (N, 3, 3)
        th = a.norm(dim=1, keepdim=True).clamp_min(1e-12)
        k = a / th
        K = torch.zeros(a.shape[0], 3, 3)
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
        K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
        st, ct = torch.sin(th).unsqueeze(2), torch.cos(th).unsqueeze(2)
        return torch.eye(3) + st * K + (1 - ct) * (K @ K)

    def deform_one(self, s, o, maps):
        L = self.L
        target = [maps[l] @ o.center_pos(l) for l in range(L)]
        extra = [None] + [torch.cat([s.center_pos(l), target[l]], 1) for l in range(1, L)]
        g = self.extract("deform.enc", s, torch.cat([s.pos, s.normals, target[0]], 1), extra)
        P, hid, out = s.pos, None, [None] * L
        rd = 6 if self.rot6d else 3
        for l in range(L - 1, -1, -1):
            start = P if l == 0 else P[s.centers[l]]
            parts = [g[l]] + ([unpool_to(hid, s, l)] if hid is not None else []) + [start, target[l] - start]
            hid = F.elu(feast(self.P, "deform.dec%d" % l, torch.cat(parts, 1), s.graph[l], self.heads))
            y = F.linear(F.elu(F.linear(hid, self.P["deform.mlp%d.0.weight" % l], self.P["deform.mlp%d.0.bias" % l])),
                         self.P["deform.mlp%d.2.weight" % l], self.P["deform.mlp%d.2.bias" % l])
            if l == 0:
                P, R, t = P + y, None, y
            else:
                R, t = self.rotation(y[:, :rd]), y[:, rd:rd + 3]
                pov = s.pov[l]
                cg = start[pov]
                P = (R[pov] @ (P - cg).unsqueeze(2)).squeeze(2) + cg + t[pov]
            out[l] = (start, R, t, P)
        return out

    def forward(self, x, y, with_self=True):
        fx, fy = self.features(x), self.features(y)
        o = {"xy": [], "yx": [], "xx": [], "yy": []}
        for l in range(self.L):
            S = fx[l] @ fy[l].t()
            o["xy"].append(torch.softmax(S / self.tau, 1))
            o["yx"].append(torch.softmax(S.t() / self.tau, 1))
            if with_self:
                o["xx"].append(torch.softmax(fx[l] @ fx[l].t() / self.tau, 1))
                o["yy"].append(torch.softmax(fy[l] @ fy[l].t() / self.tau, 1))
        if self.deform:
            o["dx"] = self.deform_one(x, y, o["xy"])
            o["dy"] = self.deform_one(y, x, o["yx"])
        return o


def rigidity(g, start, R, t):
    src, dst, _ = g
    keep = src != dst                       # the directed edges of the graph (no self-loops)
    p, q = dst[keep], src[keep]             # row p lists its neighbors q
    e = start[q] - start[p]
    if R is not None:
        e = (R[p] @ e.unsqueeze(2)).squeeze(2)
    e = e + start[p] + t[p] - (start[q] + t[q])
    return (e * e).sum(1).mean()


def sqd(a, b):
    return ((a - b) ** 2).sum(1).mean()


def losses(net, x, y, o):
    """the five terms per level (both directions summed) and the Table 1 total"""
    wg, wri = [0, 1, 1, 1], [200, 100, 50, 10]
    terms = {k: [0.0] * net.L for k in ["geodesic", "cycle", "reconstruction", "matching", "rigidity"]}
    total = 0
    for l in range(net.L):
        cx, cy = x.center_pos(l), y.center_pos(l)
        pxy, pyx = o["xy"][l], o["yx"][l]
        T = {}
        if l > 0:
            T["geodesic"] = F.mse_loss(pxy @ y.dist[l] @ pxy.t(), x.dist[l]) + F.mse_loss(pyx @ x.dist[l] @ pyx.t(), y.dist[l])
        T["cycle"] = sqd(pxy @ (pyx @ cx), cx) + sqd(pyx @ (pxy @ cy), cy)
        T["reconstruction"] = sqd(o["xx"][l] @ cx, cx) + sqd(o["yy"][l] @ cy, cy)
        if net.deform:
            sx, Rx, tx, _ = o["dx"][l]
            sy, Ry, ty, _ = o["dy"][l]
            T["matching"] = sqd(sx + tx, pxy @ cy) + sqd(sy + ty, pyx @ cx)
            T["rigidity"] = rigidity(x.graph[l], sx, Rx, tx) + rigidity(y.graph[l], sy, Ry, ty)
        weights = {"geodesic": wg[l], "cycle": 10, "reconstruction": 10, "matching": 2, "rigidity": wri[l]}
        for k, v in T.items():
            terms[k][l] = float(v)
            if weights[k] > 0:
                total = total + weights[k] * v
    return total, terms


def load(path):
    T, meta = read_safetensors(path)
    L = int(meta["levels"])
    x, y = Shape(T, "x", L), Shape(T, "y", L)
    params = {k: v.float().requires_grad_(True) for k, v in T.items() if not (k.startswith("x.") or k.startswith("y."))}
    return Net(params, meta), x, y


def fixture(src, dst):
    torch.manual_seed(0)
    net, x, y = load(src)
    o = net.forward(x, y)
    total, terms = losses(net, x, y, o)
    total.backward()
    out = {"loss": total.reshape(1), "xy1": o["xy"][1], "yx0": o["yx"][0], "dx0.moved": o["dx"][0][3], "dy1.moved": o["dy"][1][3],
           "dx2.rotation": o["dx"][2][1].reshape(-1, 9)}
    for k, v in terms.items():
        out["terms." + k] = torch.tensor(v)
    for k, p in net.P.items():
        out["grad." + k] = p.grad
    write_safetensors(dst, out, {"torch": torch.__version__})
    print("fixture: loss %.6f, %d gradients -> %s" % (float(total), len(net.P), dst))


def bench(src, threads, steps):
    torch.set_num_threads(threads)
    net, x, y = load(src)
    opt = torch.optim.Adam(list(net.P.values()), lr=1e-4)
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        o = net.forward(x, y)
        total, _ = losses(net, x, y, o)
        total.backward()
        torch.nn.utils.clip_grad_norm_(list(net.P.values()), 1.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    import resource
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    times_sorted = sorted(times[1:]) if len(times) > 1 else times
    print(json.dumps({"peer": "pytorch", "torch": torch.__version__, "threads": threads, "vertices": [x.V, y.V],
                      "params": sum(p.numel() for p in net.P.values()), "step_seconds_median": times_sorted[len(times_sorted) // 2],
                      "step_seconds": times, "max_rss_mb": rss, "loss": float(total)}))


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "fixture":
        fixture(sys.argv[2], sys.argv[3])
    elif len(sys.argv) >= 3 and sys.argv[1] == "bench":
        th = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1
        st = int(sys.argv[sys.argv.index("--steps") + 1]) if "--steps" in sys.argv else 5
        bench(sys.argv[2], th, st)
    else:
        sys.stderr.write(__doc__)
        sys.exit(2)
