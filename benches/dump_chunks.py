#!/usr/bin/env python3
"""Dumps the stored (still compressed) chunks of a dataset, as h5py's read_direct_chunk
gives them, for benches/inflate.rs: `u32 length, bytes` per chunk, little-endian.

    dump_chunks.py FILE DATASET OUT [--max N]
"""
import argparse
import struct

import h5py

ap = argparse.ArgumentParser()
ap.add_argument("file")
ap.add_argument("dataset")
ap.add_argument("out")
ap.add_argument("--max", type=int, default=1 << 30)
a = ap.parse_args()
with h5py.File(a.file, "r") as f, open(a.out, "wb") as out:
    ds = f[a.dataset]
    n = 0
    for i in range(min(ds.shape[0], a.max)):
        off = (i,) + (0,) * (ds.ndim - 1)
        mask, data = ds.id.read_direct_chunk(off)
        assert mask == 0, "a chunk whose filters were skipped"
        out.write(struct.pack("<I", len(data)))
        out.write(data)
        n += 1
    print(f"{n} chunks of {a.dataset}, pipeline {ds.compression} shuffle={ds.shuffle}, "
          f"{ds.chunks} x {ds.dtype}")
