#!/usr/bin/env python3
"""Reference FeaStConv outputs and gradients, in plain PyTorch with the semantics of PyTorch
Geometric's FeaStConv(in, out, heads, t_inv=True) (self-loops removed then added, softmax over
heads of u.(x_j - x_i) + c, mean aggregation, bias), on a random graph with isolated vertices
and on the edge graph of the Stanford bunny (../shared/data/meshes/bunny.obj). Writes
tests/fixtures/feastconv.safetensors. Run from the repository root:
    /usr/bin/python3 tools/gen_feastconv_fixtures.py"""
import os
import sys
import torch
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import st_writer

torch.manual_seed(7)
out = {}


def put(name, t, dtype="F32"):
    t = t.detach().contiguous()
    vals = t.flatten().tolist()
    out[name] = (dtype, tuple(t.shape), [int(v) for v in vals] if dtype == "I32" else vals)


def feastconv(x, src, dst, w, u, c, b, heads):
    """src -> dst messages (no self-loops in src/dst); returns (N, out)."""
    n = x.shape[0]
    loops = torch.arange(n)
    src = torch.cat([src, loops])
    dst = torch.cat([dst, loops])
    q = torch.softmax((x[src] - x[dst]) @ u.t() + c, dim=1)             # (E, M)
    xj = (x[src] @ w.t()).view(-1, heads, w.shape[0] // heads)          # (E, M, out)
    msg = (xj * q.unsqueeze(-1)).sum(dim=1)                              # (E, out)
    deg = torch.zeros(n).index_add_(0, dst, torch.ones(dst.shape[0]))
    y = torch.zeros(n, msg.shape[1]).index_add_(0, dst, msg) / deg.unsqueeze(1)
    return y + b


def case(prefix, n, edges, c_in, c_out, heads):
    """edges: set of undirected pairs; stores the CSR graph, inputs, y and all gradients."""
    nbr = [[] for _ in range(n)]
    for a, b in edges:
        nbr[a].append(b)
        nbr[b].append(a)
    offsets, adj = [0], []
    for i in range(n):
        adj += sorted(nbr[i])
        offsets.append(len(adj))
    src = torch.tensor([j for i in range(n) for j in sorted(nbr[i])], dtype=torch.long)
    dst = torch.tensor([i for i in range(n) for _ in nbr[i]], dtype=torch.long)
    x = torch.randn(n, c_in, requires_grad=True)
    w = (torch.randn(heads * c_out, c_in) * 0.5).requires_grad_(True)
    u = (torch.randn(heads, c_in) * 0.7).requires_grad_(True)
    c = (torch.randn(heads) * 0.3).requires_grad_(True)
    b = (torch.randn(c_out) * 0.1).requires_grad_(True)
    y = feastconv(x, src, dst, w, u, c, b, heads)
    dy = torch.randn(y.shape)
    (y * dy).sum().backward()
    put(prefix + ".offsets", torch.tensor(offsets, dtype=torch.int32), "I32")
    put(prefix + ".adj", torch.tensor(adj, dtype=torch.int32), "I32")
    for name, t in (("x", x), ("w", w), ("u", u), ("c", c), ("b", b)):
        put(prefix + "." + name, t)
        put(prefix + ".d" + name, t.grad)
    put(prefix + ".y", y)
    put(prefix + ".dy", dy)


# a random graph: nodes 0..2 isolated, the rest with random neighbors
g = torch.Generator().manual_seed(3)
edges = set()
for _ in range(90):
    a, b = torch.randint(3, 40, (2,), generator=g).tolist()
    if a != b:
        edges.add((min(a, b), max(a, b)))
case("random", 40, edges, 5, 7, 3)
case("random9", 40, edges, 4, 6, 9)
case("wide", 40, edges, 20, 5, 9)        # more than 16 input channels: the general code path
case("heads20", 40, edges, 3, 4, 20)     # more than 16 heads: the scalar attention

# the bunny's edge graph
verts, faces = 0, []
with open("../shared/data/meshes/bunny.obj") as f:
    for line in f:
        p = line.split()
        if p and p[0] == "v":
            verts += 1
        elif p and p[0] == "f":
            faces.append([int(t.split("/")[0]) - 1 for t in p[1:]])
medges = set()
for fc in faces:
    for k in range(len(fc)):
        a, b = fc[k], fc[(k + 1) % len(fc)]
        if a != b:
            medges.add((min(a, b), max(a, b)))
case("bunny", verts, medges, 6, 8, 9)
case("bunnywide", verts, medges, 20, 4, 9)   # the wide kernels over more than one block of ds

st_writer.write("tests/fixtures/feastconv.safetensors", out, {"torch": torch.__version__})
print("wrote tests/fixtures/feastconv.safetensors with %d tensors" % len(out))
