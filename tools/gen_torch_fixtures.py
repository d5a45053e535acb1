#!/usr/bin/env python3
"""Reference outputs and gradients from PyTorch for the core ops, layers and optimizers, written
to tests/fixtures/torch_core.safetensors (with tools/st_writer.py, so no safetensors package is
needed). The test suite reads the file; it never runs Python. Run from the repository root:
    /usr/bin/python3 tools/gen_torch_fixtures.py"""
import os
import sys
import torch
import torch.nn.functional as F
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import st_writer

torch.manual_seed(1234)
out = {}


def put(name, t):
    t = t.detach().to(torch.float32).contiguous()
    out[name] = ("F32", tuple(t.shape), t.flatten().tolist())


def case(prefix, fn, inputs, dy_shape=None):
    """Stores inputs, y = fn(*inputs), a random upstream gradient dy and d(y.dy)/d(input)."""
    leaves = [x.clone().requires_grad_(True) for x in inputs]
    y = fn(*leaves)
    dy = torch.randn(y.shape)
    (y * dy).sum().backward()
    for i, x in enumerate(leaves):
        put("%s.x%d" % (prefix, i), x)
        put("%s.dx%d" % (prefix, i), x.grad)
    put(prefix + ".y", y)
    put(prefix + ".dy", dy)


case("linear", lambda x, w, b: F.linear(x, w, b), [torch.randn(5, 7), torch.randn(4, 7), torch.randn(4)])
case("matmul_tn", lambda a, b: a.t() @ b, [torch.randn(6, 4), torch.randn(6, 5)])
case("matmul_nt", lambda a, b: a @ b.t(), [torch.randn(4, 6), torch.randn(5, 6)])
case("softmax_ax1_t05", lambda x: F.softmax(x / 0.5, dim=1), [torch.randn(3, 5, 4)])
case("log_softmax_last_t2", lambda x: F.log_softmax(x / 2.0, dim=-1), [torch.randn(4, 6) * 3])
x = torch.randn(6, 5)
x[2] = 0.0  # a zero row takes the eps branch
case("l2norm", lambda x: F.normalize(x, p=2.0, dim=-1, eps=1e-12), [x])
case("elu", lambda x: F.elu(x, alpha=1.0), [torch.randn(40) * 2])
case("leaky", lambda x: F.leaky_relu(x, 0.2), [torch.randn(40) * 2])
case("sigmoid", torch.sigmoid, [torch.randn(40) * 4])
case("tanh", torch.tanh, [torch.randn(40) * 2])
case("bce", lambda x, z: F.binary_cross_entropy_with_logits(x, z), [torch.randn(4, 5) * 8, torch.rand(4, 5)])
case("mse", lambda a, b: F.mse_loss(a, b), [torch.randn(3, 7), torch.randn(3, 7)])

# Optimizers on f(p) = sum(c * (p - t)^2), 25 steps from p0; the C test recomputes the gradient.
p0, tgt, c = torch.randn(10), torch.randn(10), torch.rand(10) + 0.5
put("opt.p0", p0); put("opt.target", tgt); put("opt.c", c)
optimizers = {
    "adam": lambda p: torch.optim.Adam([p], lr=0.05, betas=(0.5, 0.999), eps=1e-8),
    "adam_wd": lambda p: torch.optim.Adam([p], lr=0.05, weight_decay=0.1),
    "adamw": lambda p: torch.optim.AdamW([p], lr=0.05, weight_decay=0.1),
    "sgd_mom": lambda p: torch.optim.SGD([p], lr=0.02, momentum=0.9, weight_decay=0.01),
    "sgd_nesterov": lambda p: torch.optim.SGD([p], lr=0.02, momentum=0.9, nesterov=True),
}
for name, make in optimizers.items():
    p = p0.clone().requires_grad_(True)
    opt = make(p)
    for _ in range(25):
        opt.zero_grad()
        (c * (p - tgt) ** 2).sum().backward()
        opt.step()
    put("opt.%s.p25" % name, p)

# Gradient clipping by global norm across two tensors.
g1, g2 = torch.randn(7) * 3, torch.randn(2, 3) * 3
a, b = torch.zeros(7, requires_grad=True), torch.zeros(2, 3, requires_grad=True)
a.grad, b.grad = g1.clone(), g2.clone()
norm = torch.nn.utils.clip_grad_norm_([a, b], max_norm=1.5)
put("clip.g1", g1); put("clip.g2", g2); put("clip.g1_clipped", a.grad); put("clip.g2_clipped", b.grad)
put("clip.norm", norm.reshape(1))

st_writer.write("tests/fixtures/torch_core.safetensors", out, {"torch": torch.__version__})
print("wrote tests/fixtures/torch_core.safetensors with %d tensors" % len(out))
