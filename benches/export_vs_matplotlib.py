#!/usr/bin/env python3
"""Exports one step of an episode with `attnscope export` and with a Python script that draws
the same figures with matplotlib from the same file (h5py + NumPy for the numbers), in one run,
and prints both wall times and the ratio.

Figures on both sides: the relevancy heatmaps of the two main targets (Chefer, head mean, over
every step), the modality-share plot, the proprio and action plots, each camera's frame
(upright, scaled up nearest-neighbour, patch overlay), the attention matrix of the last layer
(head mean) and the text file with the metadata and the readout rows. The Python side computes
Chefer and rollout rows only (attnscope: all five methods), so it does less work.

    .venv/bin/python benches/export_vs_matplotlib.py [--bin target/release/attnscope]
        [--file EPISODE] [--steps 200] [--repeat 3]

Without --file, a synthetic BAKU-like episode is written once under the temp directory: T steps,
4 layers x 8 heads, lang + 4x4 patches of two 128x128 cameras + proprio + action (35 tokens).
matplotlib is installed into the running interpreter's environment on demand.
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

MPL_SIDE = r'''
import os, sys
import h5py
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

path, step, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
os.makedirs(out, exist_ok=True)

def strs(x):
    return [s.decode() if isinstance(s, bytes) else str(s) for s in x]

def chefer_row(a, g, r):
    n = a.shape[-1]
    R = np.eye(n)
    for l in range(a.shape[0]):
        R = R + np.maximum(0.0, g[l] * a[l]).mean(axis=0) @ R
    row = R[r].copy(); row[r] = 0.0
    return row

def rollout_row(a, r):
    a = a.mean(axis=1); n = a.shape[-1]; R = np.eye(n)
    for l in range(a.shape[0]):
        R = (0.5 * np.eye(n) + 0.5 * a[l]) @ R
    row = R[r].copy(); row[r] = 0.0
    return row

with h5py.File(path, "r") as f:
    tok = f["tokens"]
    labels = strs(tok["label"][()])
    modality = strs(tok["modality"][()]) if "modality" in tok else ["other"] * len(labels)
    camera = strs(tok["camera"][()]) if "camera" in tok else [""] * len(labels)
    patch = tok["patch"][()] if "patch" in tok else None
    grid = tok.attrs.get("patch_grid")
    n = len(labels); readout = int(tok.attrs.get("readout", n - 1))
    st = f["steps"]; A = st["attn/self"]; T = A.shape[0]
    gg = st["grad"]
    targets = strs(gg.attrs["targets"]) if "targets" in gg.attrs else sorted(gg.keys())
    rows = {}
    for t in targets[:2]:
        G = gg[t]["self"]
        rows[t] = np.stack([chefer_row(A[s].astype(np.float64), G[s].astype(np.float64), readout)
                            for s in range(T)])
    for t, R in rows.items():
        norm = R / np.maximum(R.max(axis=1, keepdims=True), 1e-300)
        fig, ax = plt.subplots(figsize=(9.6, 2.5))
        im = ax.imshow(norm.T, aspect="auto", cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        ax.set_yticks(range(n)); ax.set_yticklabels(labels, fontsize=7)
        ax.set_xlabel("step"); ax.axvline(step, color="#d55e00", lw=2)
        ax.set_title(f"relevancy of {labels[readout]} - target {t} - chefer - heads mean")
        fig.colorbar(im, ax=ax)
        fig.savefig(os.path.join(out, f"heatmap_{t}_chefer_mean_step{step:04d}.png"), dpi=100)
        plt.close(fig)
    R = rows[targets[0]]
    groups, of = [], []
    for i in range(n):
        name = camera[i] if camera[i] else (labels[i] if modality[i] != "image" else modality[i])
        if name not in groups:
            groups.append(name)
        of.append(groups.index(name))
    shares = np.zeros((T, len(groups)))
    for i in range(n):
        if i != readout:
            shares[:, of[i]] += R[:, i]
    shares /= np.maximum(shares.sum(axis=1, keepdims=True), 1e-300)
    fig, ax = plt.subplots(figsize=(9.6, 4.2))
    for k, gname in enumerate(groups):
        if gname != labels[readout]:
            ax.plot(shares[:, k], label=gname)
    ax.axvline(step, color="#d55e00"); ax.set_ylim(0, 1); ax.legend(loc="center left", bbox_to_anchor=(1, 0.5))
    ax.set_xlabel("step"); ax.set_title("share of relevancy per input")
    fig.savefig(os.path.join(out, f"modality_{targets[0]}_chefer_mean_step{step:04d}.png"), dpi=100, bbox_inches="tight")
    plt.close(fig)
    for name in ["proprio", "action"]:
        if name in st:
            d = st[name][()]
            cols = strs(st[name].attrs["names"]) if "names" in st[name].attrs else [f"{name}[{i}]" for i in range(d.shape[1])]
            fig, ax = plt.subplots(figsize=(9.6, 4.2))
            for k in range(d.shape[1]):
                ax.plot(d[:, k], label=cols[k])
            ax.axvline(step, color="#d55e00"); ax.legend(loc="center left", bbox_to_anchor=(1, 0.5))
            ax.set_xlabel("step"); ax.set_title(name)
            fig.savefig(os.path.join(out, f"{name}_step{step:04d}.png"), dpi=100, bbox_inches="tight")
            plt.close(fig)
    cmap = matplotlib.colormaps["viridis"]
    for cam, ds in f["frames"].items():
        img = ds[step]
        if ds.attrs.get("origin", "upper") in ("lower", b"lower"):
            img = img[::-1]
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = img.astype(np.float64)
        if patch is not None and grid is not None:
            gr, gc = int(grid[0]), int(grid[1])
            pv = np.full((gr, gc), np.nan)
            for i in range(n):
                if camera[i] == cam and patch[i][0] >= 0:
                    pv[patch[i][0], patch[i][1]] = R[step, i]
            if np.isfinite(pv).any():
                pv = pv / max(np.nanmax(pv), 1e-300)
                h, w = img.shape[:2]
                ov = pv[(np.arange(h) * gr // h)[:, None], (np.arange(w) * gc // w)[None, :]]
                col = cmap(np.nan_to_num(ov))[..., :3] * 255
                m = np.isfinite(ov)[..., None]
                img = np.where(m, 0.5 * img + 0.5 * col, img)
        s = max(1, 384 // max(img.shape[:2]))
        big = np.repeat(np.repeat(img, s, axis=0), s, axis=1).astype(np.uint8)
        plt.imsave(os.path.join(out, f"frame_{cam}_step{step:04d}.png"), big)
    a = A[step][-1].astype(np.float64).mean(axis=0)
    fig, ax = plt.subplots(figsize=(5, 5))
    im = ax.imshow(a / a.max(), cmap="viridis", interpolation="nearest")
    ax.set_xticks(range(n)); ax.set_xticklabels(labels, rotation=90, fontsize=6)
    ax.set_yticks(range(n)); ax.set_yticklabels(labels, fontsize=6)
    ax.set_title(f"attention - layer {A.shape[1] - 1} - head mean - step {step}")
    fig.colorbar(im, ax=ax)
    fig.savefig(os.path.join(out, f"attention_layer{A.shape[1] - 1}_headmean_step{step:04d}.png"), dpi=100, bbox_inches="tight")
    plt.close(fig)
    with open(os.path.join(out, f"step{step:04d}.txt"), "w") as fh:
        for k, v in f["meta"].attrs.items():
            fh.write(f"{k:<22} {v}\n")
        if "success" in st:
            s = st["success"][()]
            fh.write(f"achieved after step    {bool(s[step])}\n")
            fh.write(f"first success step     {int(np.argmax(s)) if s.any() else 'never'}\n")
        for t in targets:
            G = gg[t]["self"]
            r = chefer_row(A[step].astype(np.float64), G[step].astype(np.float64), readout)
            fh.write(f"{t:<18} chefer  " + " ".join(repr(float(x)) for x in r) + "\n")
        r = rollout_row(A[step].astype(np.float64), readout)
        fh.write(f"{'-':<18} rollout " + " ".join(repr(float(x)) for x in r) + "\n")
'''


def ensure_matplotlib():
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("installing matplotlib into", sys.prefix, file=sys.stderr)
        subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "matplotlib"], check=True)


def write_episode(path, t, seed=0, layers=4, heads=8, side=128, grid=4):
    import h5py
    import numpy as np

    rng = np.random.default_rng(seed)
    cams = ["agentview", "eye_in_hand"]
    labels, modality, camera, patch = ["lang"], ["lang"], [""], [[-1, -1]]
    for c in cams:
        for r in range(grid):
            for k in range(grid):
                labels.append(f"{c}_{r}{k}")
                modality.append("image")
                camera.append(c)
                patch.append([r, k])
    labels += ["proprio", "action"]
    modality += ["proprio", "action"]
    camera += ["", ""]
    patch += [[-1, -1], [-1, -1]]
    n = len(labels)
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "attnscope.episode"
        f.attrs["format_version"] = 1
        m = f.create_group("meta")
        m.attrs["task_name"] = "bench"
        m.attrs["agent"] = "BAKU-like (synthetic)"
        tok = f.create_group("tokens")
        s = h5py.string_dtype()
        tok.create_dataset("label", data=labels, dtype=s)
        tok.create_dataset("modality", data=modality, dtype=s)
        tok.create_dataset("camera", data=camera, dtype=s)
        tok.create_dataset("patch", data=np.array(patch, dtype=np.int32))
        tok.attrs["patch_grid"] = np.array([grid, grid], dtype=np.int32)
        tok.attrs["readout"] = n - 1
        st = f.create_group("steps")
        kw = dict(chunks=(1, layers, heads, n, n), compression="gzip", shuffle=True)
        a = st.create_dataset("attn/self", (t, layers, heads, n, n), dtype=np.float32, **kw)
        g1 = st.create_dataset("grad/action/self", (t, layers, heads, n, n), dtype=np.float32, **kw)
        g2 = st.create_dataset("grad/action_features/self", (t, layers, heads, n, n), dtype=np.float32, **kw)
        st["grad"].attrs["targets"] = ["action", "action_features"]
        mask = np.triu(np.ones((n, n), dtype=bool), k=1)
        for k in range(t):
            lg = rng.normal(size=(layers, heads, n, n)) * 1.5
            lg[..., mask] = -np.inf
            e = np.exp(lg - lg.max(axis=-1, keepdims=True))
            a[k] = e / e.sum(axis=-1, keepdims=True)
            g1[k] = rng.normal(size=(layers, heads, n, n))
            g2[k] = rng.normal(size=(layers, heads, n, n))
        p = st.create_dataset("proprio", data=rng.normal(size=(t, 9)).astype(np.float32))
        p.attrs["names"] = [f"joint_{i}" for i in range(7)] + ["gripper_0", "gripper_1"]
        ac = st.create_dataset("action", data=rng.uniform(-1, 1, size=(t, 7)).astype(np.float32))
        ac.attrs["names"] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
        st.create_dataset("success", data=np.arange(t) >= t * 3 // 4)
        fr = f.create_group("frames")
        for c in cams:
            d = fr.create_dataset(c, data=rng.integers(0, 256, size=(t, side, side, 3), dtype=np.uint8),
                                  chunks=(1, side, side, 3), compression="gzip")
            d.attrs["origin"] = "lower"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "attnscope"))
    ap.add_argument("--file", help="an episode file (default: a synthetic one)")
    ap.add_argument("--steps", type=int, default=200, help="steps of the synthetic episode")
    ap.add_argument("--step", type=int, default=None, help="the step exported (default: T/2)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    ensure_matplotlib()
    path = args.file
    if path is None:
        d = os.path.join(tempfile.gettempdir(), "attnscope-bench")
        os.makedirs(d, exist_ok=True)
        path = os.path.join(d, f"export-{args.steps}.h5")
        if not os.path.exists(path):
            write_episode(path + ".tmp", args.steps)
            os.replace(path + ".tmp", path)
    import h5py

    with h5py.File(path, "r") as f:
        t = f["steps/attn/self"].shape[0]
        shape = f["steps/attn/self"].shape
    step = args.step if args.step is not None else t // 2
    out = tempfile.mkdtemp(prefix="attnscope-export-bench-")
    rust, py = [], []
    try:
        for _ in range(args.repeat):
            for sub in ("rust", "mpl"):
                shutil.rmtree(os.path.join(out, sub), ignore_errors=True)
            t0 = time.perf_counter()
            r = subprocess.run([args.bin, "export", path, "--step", str(step), "--out",
                                os.path.join(out, "rust")], stdout=subprocess.PIPE, check=True)
            rust.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", MPL_SIDE, path, str(step), os.path.join(out, "mpl")],
                           check=True)
            py.append(time.perf_counter() - t0)
        n_rust = len(r.stdout.splitlines())
        n_py = len(os.listdir(os.path.join(out, "mpl")))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    print(f"{path}: attn {list(shape)}, step {step}; best of {args.repeat}")
    print(f"attnscope export:  {min(rust):.3f} s ({n_rust} files)")
    print(f"matplotlib script: {min(py):.3f} s ({n_py} files)")
    print(f"ratio matplotlib/attnscope: {min(py) / min(rust):.1f}x")


if __name__ == "__main__":
    main()
