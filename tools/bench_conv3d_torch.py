#!/usr/bin/env python3
"""PyTorch peer of `shapeflow bench conv3d` (benchmarks only): the same layers and networks
(tools/flow_models.py), same threads, in two forms:
  zero:      un-pooling by zero insertion, then conv3d (the paper's formulation);
  transpose: ConvTranspose3d with stride 2 for each un-pooling + convolution (the fastest form
             a PyTorch user would write; the same function, see gen_conv3d_fixtures.py).
Plain convolutions are the same in both forms. Networks run each in their own process so the
peak memory (the process's resident-set high-water mark, VmHWM, above its size once torch is loaded)
can be read; getrusage's maximum would carry over the parent's across exec.
usage: bench_conv3d_torch.py [--threads T] [--batch B] [--layers | --nets] [--repeat N]   (JSON lines)"""
import json
import os
import subprocess
import sys
import time

LAYERS = [(0, 1, 32, 32), (0, 32, 64, 16), (0, 64, 128, 8), (1, 128, 128, 8), (0, 256, 3, 8), (1, 256, 64, 16),
          (0, 131, 3, 16), (1, 131, 32, 32), (0, 67, 3, 32), (0, 1, 64, 16), (1, 128, 64, 8), (1, 64, 3, 16)]
NETS = [("F1-16", 1, 1), ("F1-16", 1, 8), ("F2-16", 1, 1), ("F2-16", 1, 8), ("F2-32", 1, 1), ("F2-32", 1, 8), ("F1-16", 0, 1),
        ("F2-32", 0, 1)]


def median(ts):
    ts = sorted(ts)
    n = len(ts)
    return ts[n // 2] if n % 2 else 0.5 * (ts[n // 2 - 1] + ts[n // 2])


def bench_layers(threads, batch, repeat):
    import torch
    import torch.nn.functional as F
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import flow_models
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    for up, cin, cout, res in LAYERS:
        rin = res // 2 if up else res
        macs = batch * cout * cin * 125.0 * res ** 3 / (8.0 if up else 1.0)
        for form in (("zero", "transpose") if up else ("zero",)):
            x = torch.randn(batch, cin, rin, rin, rin, requires_grad=cin > 1)
            if form == "transpose":
                w = (torch.randn(cin, cout, 5, 5, 5) * 0.01).requires_grad_()
            else:
                w = (torch.randn(cout, cin, 5, 5, 5) * 0.01).requires_grad_()
            b = torch.zeros(cout, requires_grad=True)
            dy = torch.randn(batch, cout, res, res, res)

            def fwd():
                if not up:
                    return F.conv3d(x, w, b, padding=2)
                if form == "zero":
                    return F.conv3d(flow_models.unpool(x), w, b, padding=2)
                return F.conv_transpose3d(x, w, b, stride=2, padding=2, output_padding=1)

            for pas in ("fwd", "fwd+bwd"):
                ts = []
                for r in range(repeat + 1):
                    t0 = time.perf_counter()
                    if pas == "fwd":
                        with torch.no_grad():
                            fwd()
                    else:
                        for p in (x, w, b):
                            p.grad = None
                        fwd().backward(dy)
                    if r:
                        ts.append(time.perf_counter() - t0)
                med = median(ts)
                peers = ["torch-zero", "torch-transpose"] if up else ["torch"]
                for peer in (peers if not up else ["torch-" + form]):
                    print(json.dumps({"bench": "conv3d", "peer": peer, "case": "%d-%d@%d" % (cin, cout, res),
                                      "kind": "upconv" if up else "conv", "pass": pas, "batch": batch, "threads": threads,
                                      "median_ms": round(med * 1e3, 4),
                                      "gflops": round(2.0 * macs * (3 if pas != "fwd" else 1) / med * 1e-9, 2)}, separators=(",", ":")), flush=True)


def vm_kb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


def bench_net(arch, train, batch, form, threads, repeat):
    import torch
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import flow_models
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    torch.zeros(1).add_(1)   # the runtime itself is not counted: memory from here on
    base = vm_kb("VmRSS")
    net = flow_models.FlowNet(arch, upconv=form)
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d, torch.nn.Linear)):
            torch.nn.init.normal_(m.weight, 0.0, 0.015 ** 0.5)
            torch.nn.init.zeros_(m.bias)
    r = net.res
    vox = (torch.rand(batch, 1, r, r, r) < 0.2).float()
    intent = torch.randint(0, 3, (batch, 5)).float() * 0.5
    out_ch = 1 if arch[0] == "S" else 3
    target = (torch.rand(batch, out_ch, r, r, r) - 0.5) * 0.1
    opt = torch.optim.Adam(net.parameters(), lr=2e-4, betas=(0.5, 0.999))
    net.train(bool(train))
    if train and batch == 1:
        for bn in net.fc_batchnorms():   # a batch of one has no variance: as shapeflow, running statistics
            bn.eval()
    ts = []
    reps = min(repeat, 5) if batch > 1 else repeat
    for i in range(reps + 1):
        t0 = time.perf_counter()
        if train:
            opt.zero_grad(set_to_none=True)
            loss = flow_models.loss(net, net(vox, intent), target)
            loss.backward()
            opt.step()
        else:
            with torch.no_grad():
                net(vox, intent)
        if i:
            ts.append(time.perf_counter() - t0)
    peak = (vm_kb("VmHWM") - base) / 1024.0
    print(json.dumps({"bench": "conv3d", "peer": "torch-" + form, "case": "%s/%s" % (arch, "train" if train else "infer"),
                      "batch": batch, "threads": threads, "median_ms": round(median(ts) * 1e3, 4),
                      "peak_mb": round(peak, 1)}, separators=(",", ":")), flush=True)


def main():
    args = sys.argv[1:]
    threads = int(args[args.index("--threads") + 1]) if "--threads" in args else 1
    batch = int(args[args.index("--batch") + 1]) if "--batch" in args else 1
    repeat = int(args[args.index("--repeat") + 1]) if "--repeat" in args else 7
    if "--one-net" in args:
        i = args.index("--one-net")
        bench_net(args[i + 1], int(args[i + 2]), int(args[i + 3]), args[i + 4], threads, repeat)
        return
    if "--nets" not in args:
        bench_layers(threads, batch, repeat)
    if "--layers" not in args:
        for arch, train, b in NETS:
            for form in ("zero", "transpose"):
                subprocess.run([sys.executable, os.path.abspath(__file__), "--one-net", arch, str(train), str(b), form,
                                "--threads", str(threads), "--repeat", str(repeat)], check=True,
                               env=dict(os.environ, OMP_NUM_THREADS=str(threads)))


if __name__ == "__main__":
    main()
