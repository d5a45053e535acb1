#!/usr/bin/env python3
"""Independent PNG reader for the tests: decodes every NAME.png in DIR with Python's zlib (no
shapeflow code), undoes the row filters, and compares with NAME.raw pixel for pixel. Prints
PASS/FAIL lines like the C tests."""
import os, struct, sys, zlib

def decode(path):
    data = open(path, 'rb').read()
    assert data[:8] == b'\x89PNG\r\n\x1a\n', 'bad signature'
    pos, idat, ihdr = 8, b'', None
    while pos < len(data):
        n, kind = struct.unpack('>I4s', data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        crc, = struct.unpack('>I', data[pos + 8 + n:pos + 12 + n])
        assert zlib.crc32(kind + body) & 0xffffffff == crc, 'bad CRC in ' + kind.decode()
        if kind == b'IHDR': ihdr = struct.unpack('>IIBBBBB', body)
        elif kind == b'IDAT': idat += body
        elif kind == b'IEND': break
        pos += 12 + n
    w, h, depth, ctype, _, _, _ = ihdr
    ch = {0: 1, 2: 3, 6: 4}[ctype]
    raw = zlib.decompress(idat)      # checks the zlib stream and its Adler-32
    stride = w * ch
    assert len(raw) == h * (stride + 1), 'size'
    out, prev = bytearray(), bytearray(stride)
    for y in range(h):
        f, row = raw[y * (stride + 1)], bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for x in range(stride):
            a = row[x - ch] if x >= ch else 0
            b = prev[x]
            c = prev[x - ch] if x >= ch else 0
            if f == 1: row[x] = (row[x] + a) & 255
            elif f == 2: row[x] = (row[x] + b) & 255
            elif f == 3: row[x] = (row[x] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                row[x] = (row[x] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
            elif f != 0: raise ValueError('filter %d' % f)
        out += row
        prev = row
    return w, h, ch, bytes(out)

failed = 0
d = sys.argv[1]
for name in sorted(os.listdir(d)):
    if not name.endswith('.png'): continue
    base = name[:-4]
    try:
        w, h, ch, px = decode(os.path.join(d, name))
        want = open(os.path.join(d, base + '.raw'), 'rb').read()
        dims = tuple(int(t) for t in open(os.path.join(d, base + '.txt')).read().split())
        ok = (w, h, ch) == dims and px == want
    except Exception as e:
        print('  %s: %s' % (name, e)); ok = False
    print('%s png_python_zlib_%s' % ('PASS' if ok else 'FAIL', base))
    failed += not ok
sys.exit(1 if failed else 0)
