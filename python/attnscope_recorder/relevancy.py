"""Chefer, Gur & Wolf (2021) relevancy for single-stream self-attention, in NumPy (float64).

The reference the Rust core is checked against (python/tests/test_rust_cli.py), and a quick way to
look at a recorded file from Python:

    per layer  Ā = mean_h max(0, ∇A_h ⊙ A_h)
    R = I;  R ← R + Ā · R   for layers first to last
    readout row = R[readout], with the readout's own entry set to 0 by `readout_row`.
"""

from __future__ import annotations

import numpy as np


def chefer(attn: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """[L, H, N, N] attention and gradient of one step -> R [N, N]."""
    a = np.asarray(attn, dtype=np.float64)
    g = np.asarray(grad, dtype=np.float64)
    if a.ndim != 4 or a.shape != g.shape or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"expected attn and grad [L, H, N, N] of one shape, got {a.shape} and {g.shape}")
    n = a.shape[-1]
    r = np.eye(n)
    for layer in range(a.shape[0]):
        abar = np.maximum(0.0, g[layer] * a[layer]).mean(axis=0)
        r = r + abar @ r
    return r


def readout_row(attn: np.ndarray, grad: np.ndarray, readout: int) -> np.ndarray:
    """The readout's row of the Chefer relevancy, its own entry set to 0."""
    row = chefer(attn, grad)[readout].copy()
    row[readout] = 0.0
    return row


def rollout(attn: np.ndarray) -> np.ndarray:
    """Abnar & Zuidema's attention rollout (head mean, residual 0.5 I + 0.5 A), for comparison."""
    a = np.asarray(attn, dtype=np.float64).mean(axis=1)
    n = a.shape[-1]
    r = np.eye(n)
    for layer in range(a.shape[0]):
        r = (0.5 * np.eye(n) + 0.5 * a[layer]) @ r
    return r


def episode_rows(path: str, target: str = "action", readout=None) -> np.ndarray:
    """[T, N] Chefer readout rows of an HDF5 episode file, read one step at a time."""
    import h5py

    with h5py.File(path, "r") as f:
        a = f["steps/attn/self"]
        g = f[f"steps/grad/{target}/self"]
        if readout is None:
            readout = int(f["tokens"].attrs.get("readout", a.shape[-1] - 1))
        return np.stack([readout_row(a[t], g[t], readout) for t in range(a.shape[0])])
