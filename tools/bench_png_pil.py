#!/usr/bin/env python3
"""Peer for `shapeflow bench render`'s PNG case: Pillow's PNG encoder (libpng's filters through
zlib) on the same picture, at zlib levels 1 and 6 (Pillow's default). Usage:
    shapeflow bench render --dump DIR && python3 tools/bench_png_pil.py DIR/render.png"""
import io, statistics, sys, time
from PIL import Image

img = Image.open(sys.argv[1]).convert('RGB')
img.load()
raw = img.width * img.height * 3
for level in (1, 6):
    times, size = [], 0
    for r in range(8):
        buf = io.BytesIO()
        t0 = time.perf_counter()
        img.save(buf, format='PNG', compress_level=level)
        t = time.perf_counter() - t0
        if r: times.append(t)
        size = buf.tell()
    print('{"bench":"png_peer","peer":"Pillow %s zlib level %d","width":%d,"height":%d,"bytes":%d,"ratio":%.2f,"median_ms":%.2f}'
          % (Image.__version__, level, img.width, img.height, size, raw / size, 1e3 * statistics.median(times)))
