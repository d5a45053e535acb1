#!/usr/bin/env python3
"""Writes tests/fixtures/independent.safetensors: several dtypes, metadata with escapes and
non-ASCII text, tensors laid out in an order other than the header's. Values follow formulas
that tests/test_optim.c recomputes. Run from the repository root."""
import os
import sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import st_writer

def vals(n, f):
    return [f(i) for i in range(n)]

tensors = {
    "weight": ("F32", (2, 3, 4), vals(24, lambda i: i * 0.25 - 3.0)),
    "bias": ("F64", (5,), vals(5, lambda i: 1.0 / (i + 1))),
    "half": ("F16", (4,), [0.5, -2.0, 65504.0, 0.000061035156]),  # last: smallest normal, 2^-14
    "brain": ("BF16", (3,), [1.0, -0.5, 3.0]),
    "steps": ("I64", (2, 2), [1, -2, 3, 1 << 40]),
    "mask": ("U8", (3,), [0, 1, 255]),
    "scalar": ("F32", (), [7.5]),
    "empty": ("F32", (0, 3), []),
    "caf\u00e9/\u03b8": ("F32", (1,), [42.0]),
}
meta = {"format": "pt", "note": "quote \" backslash \\ tab \t snowman \u2603", "epoch": "12"}
order = ["mask", "steps", "half", "weight", "scalar", "empty", "caf\u00e9/\u03b8", "bias", "brain"]
st_writer.write("tests/fixtures/independent.safetensors", tensors, meta, order)
print("wrote tests/fixtures/independent.safetensors")
