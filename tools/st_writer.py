"""A safetensors writer written from the format description alone (json + struct, no
safetensors or torch package), so the C reader is checked against someone else's writer."""
import json
import struct

_FMT = {"F64": "d", "F32": "f", "F16": "e", "I64": "q", "I32": "i", "I16": "h", "I8": "b",
        "U8": "B", "U16": "H", "U32": "I", "U64": "Q", "BOOL": "?"}


def _pack(dtype, values):
    if dtype == "BF16":
        out = b""
        for v in values:
            bits = struct.unpack("<I", struct.pack("<f", v))[0]
            out += struct.pack("<H", bits >> 16)  # truncation: values chosen exactly representable
        return out
    return struct.pack("<%d%s" % (len(values), _FMT[dtype]), *values)


def write(path, tensors, metadata=None, order=None):
    """tensors: {name: (dtype, shape, flat list of values)}; data laid out in `order`."""
    names = order if order is not None else list(tensors)
    spans, blobs, offset = {}, [], 0
    for name in names:
        dtype, shape, values = tensors[name]
        blob = _pack(dtype, values)
        spans[name] = [offset, offset + len(blob)]
        blobs.append(blob)
        offset += len(blob)
    header = {}  # header in the dict's own order, data in `order`: the two need not agree
    for name, (dtype, shape, _) in tensors.items():
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": spans[name]}
    if metadata:
        header["__metadata__"] = dict(metadata)
    text = json.dumps(header, ensure_ascii=True).encode("utf-8")
    text += b" " * ((8 - len(text) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for blob in blobs:
            f.write(blob)
