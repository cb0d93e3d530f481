#!/usr/bin/env python3
"""The NumPy reference for attnscope's relevancy core, as a script for the Rust tests.

The rules are in one place, `python/attnscope_recorder/relevancy.py` (written from the papers,
NumPy only); this script loads that file by path (no package import: the Python that runs it
has NumPy and h5py, not torch or the recorder installed) and exposes it as `ref`.

As a script: `relevancy_ref.py INPUTS.h5 OUT.json` reads the fixture cases written by
`tests/fixtures/make_relevancy_fixtures.py`, computes every method x heads x fusion x
start-layer x layer combination, and writes them as JSON for `tests/relevancy_numpy.rs`.
"""
import importlib.util
import json
import os
import sys

import numpy as np

MODULE = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                      "python", "attnscope_recorder", "relevancy.py")


def load():
    """python/attnscope_recorder/relevancy.py as a module of its own."""
    spec = importlib.util.spec_from_file_location("attnscope_relevancy", MODULE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref = load()


# ---------------------------------------------------------------- fixtures -> JSON

def combos():
    for method in ref.METHODS:
        for heads in ref.HEADS:
            for fusion in ref.FUSIONS:
                for start in (0, 1, -1):
                    for layer in (0, -1):
                        yield method, heads, fusion, start, layer


def main(inp, out):
    import h5py

    results = []
    with h5py.File(inp, "r") as f:
        for name, g in f["self"].items():
            A, G = g["attn"][()], g["grad"][()]
            for method, heads, fusion, start, layer in combos():
                M = ref.self_attn(method, A, G, heads, fusion, start, layer)
                if method == "chefer":  # the reference's own row form agrees with its full form
                    for i in range(A.shape[2]):
                        r = ref.chefer_row(A, G, i, heads, start)
                        assert np.allclose(r, M[i], rtol=1e-12, atol=1e-14), (name, i)
                results.append(dict(kind="self", case=name, method=method, heads=heads,
                                    fusion=fusion, start_layer=start, layer=layer,
                                    matrix=M.tolist()))
        for name, g in f["encdec"].items():
            t = {k: g["attn"][k][()] for k in ("encoder", "decoder", "cross")}
            gt = {k: g["grad"][k][()] for k in ("encoder", "decoder", "cross")}
            for method, heads, fusion, start, layer in combos():
                M = ref.encdec(method, t["encoder"], t["decoder"], t["cross"], gt["encoder"],
                           gt["decoder"], gt["cross"], heads, fusion, start, layer)
                results.append(dict(kind="encdec", case=name, method=method, heads=heads,
                                    fusion=fusion, start_layer=start, layer=layer,
                                    matrix=M.tolist()))
        for name, g in f["bimodal"].items():
            n_t, n_i = int(g.attrs["n_t"]), int(g.attrs["n_i"])
            blocks = []
            for b in range(int(g.attrs["blocks"])):
                bg = g[f"block{b}"]
                kind = bg.attrs["kind"]
                if isinstance(kind, bytes):
                    kind = kind.decode()
                if kind == "co":
                    pair = lambda k: (bg[k]["attn"][()], bg[k]["grad"][()]) if k in bg else None
                    blocks.append(("co", pair("ti"), pair("it")))
                else:
                    blocks.append((kind, bg["attn"][()], bg["grad"][()]))
            for heads in ref.HEADS:
                tt, ti, it, ii = ref.bimodal(blocks, n_t, n_i, heads)
                results.append(dict(kind="bimodal", case=name, heads=heads, tt=tt.tolist(),
                                    ti=ti.tolist(), it=it.tolist(), ii=ii.tolist()))
    with open(out, "w") as fh:
        json.dump({"numpy": np.__version__, "results": results}, fh)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: relevancy_ref.py INPUTS.h5 OUT.json")
    main(sys.argv[1], sys.argv[2])
