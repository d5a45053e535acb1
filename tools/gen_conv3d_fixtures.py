#!/usr/bin/env python3
"""Reference outputs and gradients of the volumetric layers from PyTorch: conv3d (several
kernels, channel counts and odd grids), the upconvolution as the paper writes it (corner
un-pooling by zero insertion, then conv3d; checked here against the equivalent
conv_transpose3d), 2x2x2 max pooling, corner un-pooling, and BatchNorm3d / BatchNorm1d in
training and inference with running statistics. Writes tests/fixtures/conv3d.safetensors.
Run from the repository root:
    /usr/bin/python3 tools/gen_conv3d_fixtures.py"""
import os
import sys
import torch
import torch.nn.functional as F
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import st_writer

torch.manual_seed(11)
out = {}


def put(name, t):
    t = t.detach().contiguous().float()
    out[name] = ("F32", tuple(t.shape), t.flatten().tolist())


def unpool(x):
    """each value in the (0, 0, 0) corner of a 2x2x2 block of zeros"""
    n, c, d, h, w = x.shape
    y = x.new_zeros(n, c, 2 * d, 2 * h, 2 * w)
    y[:, :, ::2, ::2, ::2] = x
    return y


def grads(prefix, y, leaves):
    dy = torch.randn_like(y)
    y.backward(dy)
    put(prefix + ".y", y)
    put(prefix + ".dy", dy)
    for name, t in leaves.items():
        put(prefix + "." + name, t)
        put(prefix + ".d" + name, t.grad)


def conv_case(prefix, n, cin, cout, dims, k, up=False):
    x = torch.randn(n, cin, *dims, requires_grad=True)
    w = (torch.randn(cout, cin, k, k, k) / (cin * k ** 3) ** 0.5).requires_grad_()
    b = torch.randn(cout, requires_grad=True)
    y = F.conv3d(unpool(x) if up else x, w, b, padding=k // 2)
    if up:
        # the same layer as a transposed convolution: flipped, transposed kernel, stride 2
        wt = w.detach().flip(2, 3, 4).transpose(0, 1)
        y2 = F.conv_transpose3d(x.detach(), wt, b.detach(), stride=2, padding=k // 2, output_padding=1)
        assert torch.allclose(y.detach(), y2, atol=1e-5), "un-pool + conv differs from conv_transpose3d"
    grads(prefix, y, {"x": x, "w": w, "b": b})


conv_case("conv_k1", 2, 6, 5, (3, 5, 4), 1)
conv_case("conv_k3", 2, 3, 4, (5, 6, 7), 3)
conv_case("conv_k5", 1, 8, 40, (7, 5, 6), 5)       # two panels of 32 output channels
conv_case("conv_k5_small", 2, 9, 3, (9, 7, 5), 5)  # <= 4 output channels
conv_case("conv_k5_first", 1, 1, 16, (11, 11, 11), 5)
conv_case("upconv_k5", 2, 4, 6, (3, 3, 3), 5, up=True)
conv_case("upconv_k5_small", 1, 7, 3, (4, 3, 5), 5, up=True)
conv_case("upconv_k3", 1, 5, 34, (3, 4, 3), 3, up=True)

x = torch.randn(2, 3, 5, 6, 7, requires_grad=True)
grads("maxpool", F.max_pool3d(x, 2), {"x": x})
x = torch.randn(2, 3, 2, 3, 4, requires_grad=True)
grads("unpool", unpool(x), {"x": x})


def bn_case(prefix, shape, training):
    c = shape[1]
    x = (torch.randn(*shape) * 2 + 0.5).requires_grad_()
    bn = torch.nn.BatchNorm3d(c) if len(shape) == 5 else torch.nn.BatchNorm1d(c)
    with torch.no_grad():
        bn.weight.copy_(torch.randn(c))
        bn.bias.copy_(torch.randn(c))
        bn.running_mean.copy_(torch.randn(c) * 0.1)
        bn.running_var.copy_(torch.rand(c) + 0.5)
    put(prefix + ".running_mean_before", bn.running_mean)
    put(prefix + ".running_var_before", bn.running_var)
    bn.train(training)
    y = bn(x)
    grads(prefix, y, {"x": x, "gamma": bn.weight, "beta": bn.bias})
    put(prefix + ".running_mean", bn.running_mean)
    put(prefix + ".running_var", bn.running_var)


bn_case("bn3d_train", (3, 4, 3, 5, 2), True)
bn_case("bn3d_eval", (2, 4, 3, 2, 3), False)
bn_case("bn1d_train", (6, 5), True)

here = os.path.dirname(os.path.abspath(__file__))
path = os.path.join(here, "..", "tests", "fixtures", "conv3d.safetensors")
st_writer.write(path, out, metadata={"generator": "tools/gen_conv3d_fixtures.py", "torch": torch.__version__})
print("wrote", os.path.normpath(path), len(out), "tensors")
