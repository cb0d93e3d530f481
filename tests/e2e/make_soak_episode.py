"""Writes a large episode for the soak test (tests/e2e_soak.rs), with h5py:

    python make_soak_episode.py OUT.h5 [STEPS]

STEPS (default 1000) steps of a BAKU-like model with N = 41 tokens (seven language tokens,
two cameras of 4 x 4 image patches each, proprio, action), L = 8 layers, H = 4 heads, two
gradient targets, proprio/action series and two 64 x 64 cameras; float16 attention, one step
per chunk, gzip. Deterministic (a fixed seed). Takes a few seconds.
"""
import sys

import h5py
import numpy as np

L, H = 8, 4
GRID = (4, 4)
CAMERAS = ["agentview", "eye_in_hand"]


def tokens():
    label, modality, camera, patch = [], [], [], []
    for i in range(7):
        label.append(f"lang_{i}")
        modality.append("lang")
        camera.append("")
        patch.append((-1, -1))
    for cam in CAMERAS:
        for r in range(GRID[0]):
            for c in range(GRID[1]):
                label.append(f"{cam}_{r}{c}")
                modality.append("image")
                camera.append(cam)
                patch.append((r, c))
    for name in ["proprio", "action"]:
        label.append(name)
        modality.append(name)
        camera.append("")
        patch.append((-1, -1))
    return label, modality, camera, patch


def chunked(shape):
    return (1,) + tuple(shape[1:])


def dset(g, name, data):
    return g.create_dataset(
        name, data=data, chunks=chunked(data.shape), compression="gzip",
        compression_opts=1, shuffle=True)


def main():
    out = sys.argv[1]
    t = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
    rng = np.random.default_rng(1234)
    label, modality, camera, patch = tokens()
    n = len(label)
    # Causal softmax attention whose focus drifts with the step: [t, L, H, n, n], built a
    # hundred steps at a time to keep the peak memory small.
    mask = np.triu(np.ones((n, n), dtype=bool), k=1)
    key_bias = rng.normal(size=(L, H, 1, n))
    query_bias = rng.normal(size=(L, H, n, 1))
    grad_bias = [rng.normal(size=(L, H, 1, n)) for _ in range(2)]
    with h5py.File(out, "w") as f:
        f.attrs["format"] = "attnscope.episode"
        f.attrs["format_version"] = 1
        m = f.create_group("meta")
        m.attrs["env_name"] = "KITCHEN_SCENE3_turn_on_the_stove"
        m.attrs["task_name"] = "KITCHEN_SCENE3_turn_on_the_stove"
        m.attrs["suite"] = "libero_90"
        m.attrs["agent"] = "BAKU"
        m.attrs["language_instruction"] = "turn on the stove"
        m.attrs["recorder"] = "make_soak_episode.py (synthetic, for the soak test)"
        tok = f.create_group("tokens")
        tok.create_dataset("label", data=label, dtype=h5py.string_dtype())
        tok.create_dataset("modality", data=modality, dtype=h5py.string_dtype())
        tok.create_dataset("camera", data=camera, dtype=h5py.string_dtype())
        tok.create_dataset("patch", data=np.array(patch, dtype=np.int32))
        tok.attrs["patch_grid"] = np.array(GRID, dtype=np.int32)
        tok.create_dataset("step_offset", data=np.zeros(n, dtype=np.int64))
        tok.attrs["readout"] = n - 1
        tok.attrs["mask"] = "causal"
        st = f.create_group("steps")
        shape = (t, L, H, n, n)
        kw = dict(chunks=chunked(shape), compression="gzip", compression_opts=1, shuffle=True)
        attn = st.create_dataset("attn/self", shape=shape, dtype=np.float16, **kw)
        gg = st.create_group("grad")
        gg.attrs["targets"] = ["action", "action_features"]
        grads = {
            name: gg.create_dataset(f"{name}/self", shape=shape, dtype=np.float16, **kw)
            for name in ["action", "action_features"]
        }
        gg["action"].attrs["description"] = "0.5*||a_t||^2 of the predicted action at step t"
        gg["action_features"].attrs["description"] = "0.5*||f_t||^2 of the trunk's output"
        for s0 in range(0, t, 100):
            s1 = min(t, s0 + 100)
            k = s1 - s0
            phase = np.arange(s0, s1).reshape(k, 1, 1, 1, 1) / 50.0
            cols = np.arange(n).reshape(1, 1, 1, 1, n)
            rows = np.arange(n).reshape(1, 1, 1, n, 1)
            logits = key_bias[None] + query_bias[None] + 2.0 * np.sin(phase + cols / 5.0)
            logits[..., mask] = -np.inf
            e = np.exp(logits - logits.max(axis=-1, keepdims=True))
            # Quantised (to 1/1024, then renormalised) so that gzip keeps the file small.
            p = np.round(e / e.sum(axis=-1, keepdims=True) * 1024) / 1024
            p[..., 0] += 1.0 - p.sum(axis=-1)
            attn[s0:s1] = p.astype(np.float16)
            for gi, g in enumerate(grads.values()):
                wave = np.sin(phase * (gi + 1) + cols / 3.0 + rows / 7.0 + grad_bias[gi][None])
                g[s0:s1] = (np.round(wave * 8) / 8).astype(np.float16)
        p = dset(st, "proprio", rng.normal(size=(t, 9)).astype(np.float32))
        p.attrs["names"] = [f"joint_{i}" for i in range(7)] + ["gripper_0", "gripper_1"]
        a = dset(st, "action", rng.uniform(-1, 1, size=(t, 7)).astype(np.float32))
        a.attrs["names"] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
        dset(st, "action_features", rng.normal(size=(t, 16)).astype(np.float32))
        dset(st, "reward", (np.arange(t) >= t - 50).astype(np.float64))
        dset(st, "success", np.arange(t) >= t - 50)
        fr = f.create_group("frames")
        yy, xx = np.mgrid[0:64, 0:64]
        for ci, cam in enumerate(CAMERAS):
            d = fr.create_dataset(
                cam, shape=(t, 64, 64, 3), dtype=np.uint8, chunks=(1, 64, 64, 3),
                compression="gzip", compression_opts=1)
            for s0 in range(0, t, 100):
                s1 = min(t, s0 + 100)
                s = np.arange(s0, s1).reshape(-1, 1, 1)
                # 8 x 8 blocks whose colours move with the step.
                r = ((xx[None] // 8) * 32 + s * 3) % 256
                g = ((yy[None] // 8) * 32 + s * (ci + 1)) % 256
                b = ((xx[None] // 8 + yy[None] // 8) * 16) % 256 + np.zeros_like(s)
                d[s0:s1] = np.stack([r, g, b], axis=-1).astype(np.uint8)
            d.attrs["origin"] = "upper"


if __name__ == "__main__":
    main()
