#!/usr/bin/env python3
"""One whole F1-16 training-mode forward and backward in PyTorch, on weights, inputs and a
target defined by an integer hash (so the C test rebuilds them bit for bit instead of loading
160 MB of weights): the output flow, the loss, every small gradient in full, and for the large
ones their sum, sum of squares and 64 sampled entries, plus the BatchNorm running statistics
after the step. The reference values come from a float64 run; a float32 run gives each one a
tolerance, "tol.KEY" = 4 x (PyTorch float32's own error) + 1e-5 x its largest magnitude (1e-4
for the sums over whole gradients, which add millions of terms in any order): a deep
chain of BatchNorms at a small batch loses digits (PyTorch float32 is ~1% off float64 on some
gradients), and the C float32 result must be about as close to the truth as PyTorch's.
Writes tests/fixtures/flownet_f1_16.safetensors. Run from the repository root:
    /usr/bin/python3 tools/gen_flownet_fixture.py"""
import os
import sys
import torch
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import st_writer
import flow_models

M32 = 0xFFFFFFFF
FULL_LIMIT = 40000   # gradients up to this size are stored whole


def fnv1a(s):
    h = 2166136261
    for ch in s.encode():
        h = ((h ^ ch) * 16777619) & M32
    return h


def hashed(seed, n):
    """the C test's sf_fixture_hash(seed, i) for i < n, as int64"""
    x = (torch.arange(n, dtype=torch.int64) * 0x9E3779B1 + ((seed * 0x85EBCA77) & M32)) & M32
    x ^= x >> 15
    x = (x * 0x2C1B3C6D) & M32
    x ^= x >> 12
    x = (x * 0x297A2D39) & M32
    x ^= x >> 15
    return x


def unit(seed, n):
    """exact multiples of 2^-10 in [-1, 1)"""
    return (((hashed(seed, n) >> 8) & 2047) - 1024).float() / 1024.0


def weight_scale(fan_in):
    e = 0
    while 4 ** e < fan_in:
        e += 1
    return 2.0 ** -e


def sample_index(j, size):
    step = size // 64
    return j * step + (j * 7919) % step


def run(dtype):
    net = flow_models.FlowNet("F1-16")
    with torch.no_grad():
        for name, p in net.named_parameters():
            v = unit(fnv1a(name), p.numel()).reshape(p.shape)
            if name.endswith("_bn.weight"):
                p.copy_(1.0 + v / 8)
            elif name.endswith("_bn.bias"):
                p.copy_(v / 8)
            elif name.endswith(".bias"):
                p.copy_(v / 16)
            else:
                p.copy_(v * weight_scale(p.numel() // p.shape[0]))
    net = net.to(dtype)
    n = 8
    vox = ((hashed(1, n * 16 ** 3) >> 8) & 1).to(dtype).reshape(n, 1, 16, 16, 16)
    intent = (((hashed(2, n * 5) >> 8) % 3).to(dtype) * 0.5).reshape(n, 5)
    target = (unit(3, n * 3 * 16 ** 3) / 4).to(dtype).reshape(n, 3, 16, 16, 16)
    net.train()
    outs = net(vox, intent)
    loss = flow_models.loss(net, outs, target)
    loss.backward()
    vals = {"y": outs["out"], "loss": loss.reshape(1)}
    for name, p in net.named_parameters():
        g = p.grad.detach().flatten()
        if g.numel() <= FULL_LIMIT:
            vals["grad." + name] = p.grad
        else:
            vals["gsum." + name] = torch.stack([g.double().sum(), (g.double() ** 2).sum()])
            vals["gpick." + name] = g[[sample_index(j, g.numel()) for j in range(64)]]
    for name, b in net.named_buffers():
        if "running" in name:
            vals["buf." + name] = b
    return net, {k: v.detach().double() for k, v in vals.items()}


def main():
    net, ref = run(torch.float64)
    _, f32 = run(torch.float32)
    out = {}

    def put(key, t):
        t = t.detach().contiguous().float()
        out[key] = ("F32", tuple(t.shape), t.flatten().tolist())

    for key, v in ref.items():
        put(key, v)
        err = (f32[key] - v).abs()
        mag = v.abs()
        if key.startswith("gsum."):   # sums over millions of terms: separate tolerances, 1e-4 relative floor
            tol = 4 * err + 1e-4 * mag
        else:
            tol = (4 * err.max() + 1e-5 * mag.max()).reshape(1)
        put("tol." + key, tol)
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.path.join(here, "..", "tests", "fixtures", "flownet_f1_16.safetensors")
    st_writer.write(path, out, metadata={"generator": "tools/gen_flownet_fixture.py", "torch": torch.__version__,
                                         "params": str(flow_models.num_params(net))})
    print("wrote", os.path.normpath(path), len(out), "tensors, loss", ref["loss"].item())


if __name__ == "__main__":
    torch.manual_seed(0)
    main()
