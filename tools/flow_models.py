#!/usr/bin/env python3
"""The six deformation-flow networks (F1-16, F2-16, F1-32, F2-32, S1-32, S2-32) of SPEC.md and the
embedded E1-16 (F1-16 with a narrow fully connected part) in
PyTorch, with the parameter names of shapeflow.h (state_dict keys "enc32.weight",
"enc32_bn.running_var", ...), so weights move between the two. Used by the fixture generator
and the benchmark peer. Run alone it prints the parameter count of every network:
    /usr/bin/python3 tools/flow_models.py [--json]"""
import json
import sys
import torch
import torch.nn as nn
import torch.nn.functional as F

ARCHS = ["F1-16", "F2-16", "F1-32", "F2-32", "S1-32", "S2-32", "E1-16"]


def unpool(x):
    """each value in the (0, 0, 0) corner of a 2x2x2 block of zeros (the paper's un-pooling)"""
    n, c, d, h, w = x.shape
    y = x.new_zeros(n, c, 2 * d, 2 * h, 2 * w)
    y[:, :, ::2, ::2, ::2] = x
    return y


def layer_list(arch):
    """(kind, name, inputs, channels, bn_act, role) in the order of shapeflow.h's builder;
    slot 0 is the voxel grid, slot 1 the intentions, layer i writes slot i + 2."""
    big, two = arch.endswith("32"), arch[1] == "2"
    out_ch = 1 if arch[0] == "S" else 3
    L = []

    def add(kind, name, ins, ch=0, bn=False, role=None):
        L.append((kind, name, ins, ch, bn, role))
        return len(L) + 1

    if big:
        e32 = add("conv", "enc32", [0], 32, True)
        x = add("pool", "pool32", [e32])
        e16 = add("conv", "enc16", [x], 64, True)
    else:
        e16 = add("conv", "enc16", [0], 64, True)
    x = add("pool", "pool16", [e16])
    e8 = add("conv", "enc8", [x], 128, True)
    x = add("pool", "pool8", [e8])
    small = arch == "E1-16"
    s = add("linear", "fc_shape", [x], 128 if small else 1536, True)
    i = add("linear", "fc_intent", [1], 32 if small else 512, True)
    x = add("concat", "fc_cat", [s, i])
    x = add("linear", "fc1", [x], 256 if small else 2048, True)
    x = add("linear", "fc2", [x], 128 if small else 2048, True)
    x = add("linear", "fc3", [x], 8192, True)
    x = add("reshape", "x4", [x])
    if not two:
        x = add("upconv", "dec8", [x], 64, True)
        if big:
            x = add("upconv", "dec16", [x], 32, True)
        add("upconv", "out", [x], out_ch, False, "out")
        return L
    x = add("upconv", "dec8", [x], 128, True)
    c = add("concat", "cat8", [x, e8])
    p8 = add("conv", "pred8", [c], 3, False, "p8")
    x = add("upconv", "dec16", [c], 64, True)
    p8 = add("unpool", "up_pred8", [p8])
    c = add("concat", "cat16", [x, e16, p8])
    if not big:
        add("conv", "out", [c], out_ch, False, "out")
        return L
    p16 = add("conv", "pred16", [c], 3, False, "p16")
    x = add("upconv", "dec32", [c], 32, True)
    p16 = add("unpool", "up_pred16", [p16])
    c = add("concat", "cat32", [x, e32, p16])
    add("conv", "out", [c], out_ch, False, "out")
    return L


class FlowNet(nn.Module):
    """upconv="zero": un-pooling by zero insertion then Conv3d (the paper's form, shapeflow's
    weight layout); upconv="transpose": ConvTranspose3d(stride 2), the same function with its
    own weight layout (the fastest form a PyTorch user would write)."""

    def __init__(self, arch, upconv="zero", n_intentions=5):
        super().__init__()
        self.arch, self.upconv = arch, upconv
        self.res = 32 if arch.endswith("32") else 16
        self.layers = layer_list(arch)
        ch = {0: 1, 1: n_intentions}
        res = {0: self.res, 1: 0}
        for idx, (kind, name, ins, c, bn, _) in enumerate(self.layers):
            slot, a = idx + 2, ins[0]
            r = res[a]
            if kind == "conv":
                setattr(self, name, nn.Conv3d(ch[a], c, 5, padding=2))
            elif kind == "upconv":
                r *= 2
                if upconv == "zero":
                    setattr(self, name, nn.Conv3d(ch[a], c, 5, padding=2))
                else:
                    setattr(self, name, nn.ConvTranspose3d(ch[a], c, 5, stride=2, padding=2, output_padding=1))
            elif kind == "linear":
                fin = ch[a] * (r ** 3 if r else 1)
                setattr(self, name, nn.Linear(fin, c))
                r = 0
            elif kind == "pool":
                c, r = ch[a], r // 2
            elif kind == "unpool":
                c, r = ch[a], r * 2
            elif kind == "concat":
                c = sum(ch[j] for j in ins)
            elif kind == "reshape":
                c, r = ch[a] // 64, 4
            if bn:
                setattr(self, name + "_bn", nn.BatchNorm3d(c) if r else nn.BatchNorm1d(c))
            ch[slot], res[slot] = c, r

    def forward(self, vox, intent):
        slot = {0: vox, 1: intent}
        outs = {}
        n = vox.shape[0]
        for idx, (kind, name, ins, c, bn, role) in enumerate(self.layers):
            x = slot[ins[0]]
            if kind in ("conv", "upconv"):
                m = getattr(self, name)
                y = m(unpool(x)) if kind == "upconv" and self.upconv == "zero" else m(x)
            elif kind == "pool":
                y = F.max_pool3d(x, 2)
            elif kind == "unpool":
                y = unpool(x)
            elif kind == "linear":
                y = getattr(self, name)(x.reshape(n, -1))
            elif kind == "concat":
                y = torch.cat([slot[j] for j in ins], dim=1)
            elif kind == "reshape":
                y = x.reshape(n, -1, 4, 4, 4)
            if bn:
                y = F.leaky_relu(getattr(self, name + "_bn")(y), 0.2)
            slot[idx + 2] = y
            if role:
                outs[role] = y
        return outs

    def fc_batchnorms(self):
        return [getattr(self, name + "_bn") for kind, name, _, _, bn, _ in self.layers if kind == "linear" and bn]


def loss(net, outs, target):
    """shapeflow's sf_flownet_loss: MSE of the flow (+ p16, p8 against block means), BCE for S"""
    if net.arch[0] == "S":
        return F.binary_cross_entropy_with_logits(outs["out"], target)
    total = F.mse_loss(outs["out"], target)
    if "p16" in outs:
        total = total + F.mse_loss(outs["p16"], F.avg_pool3d(target, net.res // 16))
    if "p8" in outs:
        total = total + F.mse_loss(outs["p8"], F.avg_pool3d(target, net.res // 8))
    return total


def num_params(net):
    return sum(p.numel() for p in net.parameters())


if __name__ == "__main__":
    for arch in ARCHS:
        count = num_params(FlowNet(arch))
        count_t = num_params(FlowNet(arch, upconv="transpose"))
        assert count == count_t
        if "--json" in sys.argv:
            print(json.dumps({"arch": arch, "params": count, "framework": "pytorch " + torch.__version__}))
        else:
            print("%-6s %12d parameters (PyTorch %s)" % (arch, count, torch.__version__))
